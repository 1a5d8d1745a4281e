"""Path post-processing: greedy shortcutting, then PSO over the interior waypoints.

Both take the collision test ``segments_free(p, q) -> (N,) bool`` on batches of segments
and an optional segment cost ``cost(p, q) -> (N,)`` [m] (default: the length). From a path
that passes the test, neither returns one with a failing segment or a higher summed cost
(up to ``COST_TOL`` per shortcut); the cost, not the length: under a graded keepout cost
PSO may return a longer path that costs less.
"""

from __future__ import annotations

import numpy as np

from mdp_planner.core import pso
from mdp_planner.core.polyline import path_length, segment_lengths

METHODS = ('none', 'shortcut', 'pso')
COST_TOL = 1e-9  # [m] a shortcut may not cost more than the sub-path it replaces
CHUNK = 8         # first look-ahead of the shortcut pass [points]
euclidean = segment_lengths  # the default segment cost (name still used by global_planner)


def path_cost(points, cost=None) -> float:
    """Summed segment cost of a polyline (N, 2) [m]; its length by default."""
    if cost is None:
        return path_length(points)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return 0.0
    return float(np.sum(cost(pts[:-1], pts[1:])))


def drop_collinear(points, tol: float = 1e-9) -> np.ndarray:
    """Remove interior points lying on the straight line through their neighbours.

    The path covers the same ground, so it stays exactly as free and as long; grid paths
    shrink from one point per cell to one per turn.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 3:
        return pts.copy()
    a, b, c = pts[:-2], pts[1:-1], pts[2:]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ahead = np.einsum('ij,ij->i', b - a, c - b) > 0  # no U-turn
    keep = np.ones(len(pts), bool)
    keep[1:-1] = ~((np.abs(cross) <= tol * (1.0 + segment_lengths(a, c) ** 2)) & ahead)
    return pts[keep]


def shortcut(points, segments_free, cost=None) -> np.ndarray:
    """Greedy shortcutting: from each kept point jump to the farthest later point it sees.

    "Sees" means the straight segment passes ``segments_free`` and costs no more than
    the part of the path it replaces. Candidates are tested in batched calls over
    doubling chunks of the points ahead (8, 16, 32, ...), stopping after a chunk with
    no visible point, so far-away points behind walls are rarely traced.
    """
    # Merging collinear segments keeps a length, not necessarily a custom cost.
    pts = drop_collinear(points) if cost is None else np.array(points, np.float64).reshape(-1, 2)
    n = len(pts)
    if n < 3:
        return pts
    cost = cost or segment_lengths
    cum = np.concatenate([[0.0], np.cumsum(cost(pts[:-1], pts[1:]))])
    keep = [0]
    i = 0
    while i < n - 1:
        j = i + 1  # the path's own segment is always allowed
        lo, size = i + 2, CHUNK
        # Look ahead in doubling chunks; a chunk with nothing visible ends the look.
        while lo < n:
            js = np.arange(lo, min(lo + size, n))
            src = np.repeat(pts[i:i + 1], len(js), axis=0)
            ok = segments_free(src, pts[js])
            ok &= cost(src, pts[js]) <= cum[js] - cum[i] + COST_TOL
            if not ok.any():
                break
            j = int(js[np.flatnonzero(ok)[-1]])
            lo, size = lo + size, 2 * size
        keep.append(j)
        i = j
    return pts[keep]


def optimize(points, segments_free, cost=None, n_particles: int = 24, iters: int = 60,
             seed: int = 0, radius: float = 0.5, w: float = pso.W, c1: float = pso.C1,
             c2: float = pso.C2) -> np.ndarray:
    """Shortcut, then move the interior waypoints with PSO to lower the path cost.

    A particle is the flattened (x, y) of every interior waypoint, each kept within
    ``radius`` [m] of its shortcut position; fitness is the path cost plus a penalty
    that outweighs any free path for every segment failing ``segments_free``. The
    shortcut path is particle 0, so the swarm's best is never worse; the winner is
    re-checked and shortcut once more. The result never costs more than the shortcut
    path, but with a graded keepout ``cost`` it may be longer (it trades length for cost).
    """
    cost = cost or segment_lengths
    base = shortcut(points, segments_free, cost)
    m = len(base) - 2
    if m <= 0 or iters <= 0 or radius <= 0:
        return base
    base_cost = path_cost(base, cost)
    penalty = 10.0 * base_cost + 1.0
    start, goal = base[0], base[-1]
    x0 = base[1:-1].ravel()

    def fitness(x):
        p = len(x)
        full = np.concatenate([np.broadcast_to(start, (p, 1, 2)), x.reshape(p, m, 2),
                               np.broadcast_to(goal, (p, 1, 2))], axis=1)
        a = full[:, :-1].reshape(-1, 2)
        b = full[:, 1:].reshape(-1, 2)
        c = cost(a, b)
        bad = ~segments_free(a, b) | ~np.isfinite(c)
        c = np.where(bad, 0.0, c).reshape(p, m + 1)
        return c.sum(axis=1) + penalty * bad.reshape(p, m + 1).sum(axis=1)

    x_best, f_best, _ = pso.minimize(fitness, (x0 - radius, x0 + radius), n_particles,
                                     iters, seed, w=w, c1=c1, c2=c2, x0=x0)
    cand = np.vstack([start, x_best.reshape(m, 2), goal])
    ok = segments_free(cand[:-1], cand[1:]).all()
    if not ok or path_cost(cand, cost) > base_cost:
        return base
    return shortcut(cand, segments_free, cost)


def smooth(points, segments_free, method: str = 'shortcut', cost=None, **pso_options):
    """Apply ``method`` in :data:`METHODS` ('none' returns the points unchanged)."""
    if method not in METHODS:
        raise ValueError(f'smoothing must be one of {METHODS}, got {method!r}')
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if method == 'none' or len(pts) < 3:
        return pts.copy()
    if method == 'shortcut':
        return shortcut(pts, segments_free, cost)
    return optimize(pts, segments_free, cost, **pso_options)
