"""Per-edge beliefs that a roadmap edge is open, and the scan test that lowers them.

Each edge ``e`` keeps a Beta(alpha_e, beta_e) posterior over the probability that an
approach along it gets through. The prior is Beta(s p0, s (1 - p0)): mean ``p0`` (a
constant, or the seed's logistic model of :func:`mdp_planner.core.mdp.logistic_prior`),
strength ``s`` pseudo-observations. Both evidence counts decay back toward the prior with a
half-life, because a closed door or a parked cart does not stay forever:

    alpha(t) = alpha_0 + (alpha(t0) - alpha_0) 2^(-(t - t0) / half_life)       (same for beta)

Evidence is counted per approach, not per scan. The scans of one blockage, taken at 10 Hz
while it is in view, are not independent observations of the blocking rate: a shut door
seen for two seconds is one shut door, not twenty. So a *sighting* (an edge seen blocked,
until the robot has left the area or has driven along the edge) adds one failure to beta,
and a traversal adds one success to alpha; the long-run mean ``alpha / (alpha + beta)`` is
:attr:`EdgeBeliefs.rate`. Within a sighting every scan does say that the blockage is still
there now, so the sighting's scans are kept apart, in ``current``, for the belief that the
edge opens at the next try, :attr:`EdgeBeliefs.mean` ``= alpha / (alpha + beta + current)``,
and are dropped when the sighting ends. An edge whose last sighting ended with the robot
leaving it still blocked is marked :attr:`EdgeBeliefs.persistent`: its blockages outlast a
visit, so a failed try there means a detour, not a wait (the route MDP plans it so).

The scan test is plain geometry in the map frame: beams with a return (finite, within
``[range_min, range_max]``; ``inf`` means no return and is legal, REP 117) become points,
and an edge counts as blocked when at least ``min_hits`` of them lie within ``distance`` of
the segment. Roadmap edges keep the robot radius from every wall of the map, so a return
that close to an edge is something the map does not have.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from mdp_planner.core.polyline import point_segment_distance


class EdgeBeliefs:
    """Beta beliefs over the success probability of every roadmap edge.

    Parameters
    ----------
    prior : float or (E,) array_like
        Prior mean success probability per edge, in (0, 1).
    n_edges : int, optional
        Number of edges when ``prior`` is a scalar.
    strength : float
        Prior pseudo-observations ``alpha_0 + beta_0``.
    half_life : float
        [s] time for evidence to decay half way back to the prior.
    max_evidence : float
        Cap on the evidence (pseudo-observations) beyond the prior, per count and for a
        sighting's scans, so a robot parked in front of a blocker for an hour does not need
        days to forget it.
    now : float
        [s] clock of the prior (any monotonic clock; sim time works).

    """

    def __init__(self, prior, n_edges: Optional[int] = None, strength: float = 10.0,
                 half_life: float = 300.0, max_evidence: float = 50.0, now: float = 0.0,
                 sighting_half_life: float = 30.0):
        prior = np.asarray(prior, dtype=np.float64)
        if prior.ndim == 0:
            if n_edges is None:
                raise ValueError('a scalar prior needs n_edges')
            prior = np.full(int(n_edges), float(prior))
        if np.any(~(prior > 0.0)) or np.any(~(prior < 1.0)):
            raise ValueError('prior success probabilities must lie strictly in (0, 1)')
        if not strength > 0.0 or not half_life > 0.0 or not max_evidence >= 0.0 \
                or not sighting_half_life > 0.0:
            raise ValueError('strength and the half-lives must be > 0, max_evidence >= 0')
        self.prior = prior.copy()
        self.strength = float(strength)
        self.half_life = float(half_life)
        self.max_evidence = float(max_evidence)
        self.sighting_half_life = float(sighting_half_life)
        self.alpha0 = self.strength * prior
        self.beta0 = self.strength * (1.0 - prior)
        self.alpha = self.alpha0.copy()
        self.beta = self.beta0.copy()
        #: (E,) bool: the edge is being seen blocked (a sighting in progress).
        self.sighting = np.zeros(len(prior), dtype=bool)
        #: (E,) blocked pseudo-observations of the sighting in progress (its scans).
        self.current = np.zeros(len(prior))
        #: (E,) bool: the edge's last sighting outlasted the robot's stay.
        self.persistent = np.zeros(len(prior), dtype=bool)
        self.time = float(now)

    @property
    def n_edges(self) -> int:
        """Number of edges."""
        return len(self.prior)

    @property
    def rate(self) -> np.ndarray:
        """(E,) long-run mean probability that an approach along the edge gets through."""
        return self.alpha / (self.alpha + self.beta)

    @property
    def mean(self) -> np.ndarray:
        """(E,) probability that the next try gets through: the rate, and what is in view."""
        return self.alpha / (self.alpha + self.beta + self.current)

    def relax(self, now: float) -> None:
        """Decay the evidence toward the prior up to time ``now`` [s]."""
        dt = float(now) - self.time
        if dt > 0.0:
            f = 2.0 ** (-dt / self.half_life)
            self.alpha = self.alpha0 + (self.alpha - self.alpha0) * f
            self.beta = self.beta0 + (self.beta - self.beta0) * f
            # A sighting ends only when the robot leaves or drives the edge; if the blocker
            # goes away while the robot stays in view, its scans must stop counting.
            self.current *= 2.0 ** (-dt / self.sighting_half_life)
        # A clock that jumps back (a restarted simulation) restarts the decay from here.
        self.time = float(now)

    def observe_blocked(self, edges, weight: float = 1.0, now: Optional[float] = None):
        """Add ``weight`` failed approaches to ``edges`` (indices or bool mask).

        The raw long-run update; a scan that shows an edge blocked goes through
        :meth:`see_blocked`, which calls this once per sighting.
        """
        if now is not None:
            self.relax(now)
        self.beta[edges] = np.minimum(self.beta[edges] + weight,
                                      self.beta0[edges] + self.max_evidence)

    def see_blocked(self, edges, weight: float = 1.0, now: Optional[float] = None):
        """A scan shows ``edges`` blocked; returns the edges whose sighting this starts.

        An edge not already in a sighting gets one failed approach (``weight`` to beta);
        every edge in ``edges`` gets ``weight`` more of the sighting's own evidence, which
        lowers :attr:`mean` until the sighting ends (:meth:`end_sighting`).
        """
        edges = np.unique(np.asarray(edges, dtype=np.int64).reshape(-1))
        new = edges[~self.sighting[edges]]
        self.observe_blocked(new, weight, now)
        self.sighting[edges] = True
        self.current[edges] = np.minimum(self.current[edges] + weight, self.max_evidence)
        return new

    def end_sighting(self, edges, persisted: bool = True) -> None:
        """End the sightings of ``edges``; the sighting's scans are forgotten.

        ``persisted``: the robot left the area with the edge still blocked (its blockages
        outlast a visit), rather than finding it open.
        """
        edges = np.asarray(edges, dtype=np.int64).reshape(-1)
        edges = edges[self.sighting[edges]]
        self.sighting[edges] = False
        self.current[edges] = 0.0
        self.persistent[edges] = bool(persisted)

    def observe_open(self, edges, weight: float = 1.0, now: Optional[float] = None):
        """Add ``weight`` successful traversals to ``edges`` (indices or bool mask).

        A traversal ends a sighting of the edge: whatever blocked it went away while the
        robot was there, so its blockages do not (always) outlast a visit.
        """
        if now is not None:
            self.relax(now)
        self.alpha[edges] = np.minimum(self.alpha[edges] + weight,
                                       self.alpha0[edges] + self.max_evidence)
        self.end_sighting(np.arange(self.n_edges)[edges], persisted=False)

    def lasting(self) -> np.ndarray:
        """(E,) bool: edges planned with failures that last the visit.

        An edge in view is planned from its sighting's scans instead (wait or go round).
        """
        return self.persistent & ~self.sighting

    def sighted(self) -> np.ndarray:
        """Indices of the edges in a sighting."""
        return np.flatnonzero(self.sighting)

    def below_prior(self, tol: float = 1e-3) -> np.ndarray:
        """(E,) bool: the belief is below its prior by more than ``tol`` (blocking evidence)."""
        return self.mean < self.prior - tol

    def doubted(self, tol: float = 1e-3) -> np.ndarray:
        """(E,) bool: blocking evidence, or blockages known to outlast a visit."""
        return self.below_prior(tol) | self.persistent

    def blocked(self, threshold: float = 0.5) -> np.ndarray:
        """Indices of edges whose success belief is below ``threshold``."""
        return np.flatnonzero(self.mean < threshold)


def check_scan(ranges, angle_min: float, angle_max: float, angle_increment: float,
               range_min: float, range_max: float) -> Optional[str]:
    """Why a LaserScan is garbage, or None when it is usable.

    Garbage: non-finite or inconsistent angle/range fields, a beam count that does not
    match ``angle_min .. angle_max`` in steps of ``angle_increment`` (one beam of slack
    for drivers that include or omit the end point), or not one beam measured (every
    range NaN or -inf). NaN / +-inf beams are legal (REP 117: invalid, no return within
    range, too close) and carry no hit; a scan of +inf alone is open space all round.
    The reason reads ``"cause: detail"`` where there is a detail.
    """
    fields = (angle_min, angle_max, angle_increment, range_min, range_max)
    if not all(math.isfinite(float(v)) for v in fields):
        return 'non-finite angle or range limits'
    if angle_increment == 0.0 or (angle_max - angle_min) / angle_increment < 0.0:
        return (f'angle_increment does not step from angle_min to angle_max: '
                f'{angle_increment} from {angle_min} to {angle_max}')
    if not 0.0 <= range_min < range_max:
        return f'range limits not 0 <= min < max: [{range_min}, {range_max}]'
    n = len(ranges)
    expected = int(math.floor((angle_max - angle_min) / angle_increment + 1e-6)) + 1
    if n == 0 or abs(n - expected) > 1:
        return f'beam count mismatch: {n} ranges, the angle fields give {expected}'
    r = np.asarray(ranges, dtype=np.float64)
    if not (np.isfinite(r) | (r == np.inf)).any():
        return 'no beam measured (every range NaN or -inf)'
    return None


def scan_points(pose, ranges, angle_min: float, angle_increment: float, range_min: float,
                range_max: float) -> np.ndarray:
    """(H, 2) map-frame points [m] of the beams that returned.

    ``pose`` is the sensor's ``(x, y, yaw)`` [m, m, rad] in the map frame; a return is a
    finite range inside ``[range_min, range_max]``.
    """
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(r) & (r >= range_min) & (r <= range_max)
    angles = pose[2] + angle_min + angle_increment * np.flatnonzero(ok)
    r = r[ok]
    return np.stack([pose[0] + r * np.cos(angles), pose[1] + r * np.sin(angles)], axis=1)


class MappedObstacles:
    """Tell scan returns on the map's own walls (or outside the map) from new obstacles.

    A return within ``margin_cells`` cells of a blocked cell of ``grid`` (an
    :class:`~mdp_planner.core.occupancy.OccupancyGrid`, not inflated), or outside the
    grid, is something the map already has: roadmap edges were built around it, so it
    is no evidence that an edge is blocked. (A PRM may pass closer than the robot radius
    to the map's outer border, which the simulator walls off.)
    """

    def __init__(self, grid, allow_unknown: bool = False, margin_cells: float = 1.5):
        self.grid = grid
        self.margin = float(margin_cells)
        self.near = grid.clearance(allow_unknown) <= margin_cells * grid.resolution
        self.size = np.array([grid.width, grid.height], dtype=np.float64)

    def __call__(self, points) -> np.ndarray:
        """(H,) bool: the point is on a mapped wall, on the map's border or outside it."""
        c = self.grid.world_to_continuous(points)
        inside = ((c >= self.margin) & (c < self.size - self.margin)).all(axis=1)
        out = np.ones(len(c), dtype=bool)
        cells = np.floor(c[inside]).astype(np.int64)
        out[inside] = self.near[cells[:, 1], cells[:, 0]]
        return out


def blocked_edges(points, nodes, edges, distance: float, min_hits: int = 3,
                  center=None, radius: float = np.inf) -> tuple:
    """Edges with at least ``min_hits`` scan points within ``distance`` [m] of them.

    ``nodes`` (N, 2) [m] and ``edges`` (E, 2) are the roadmap; only edges passing within
    ``radius`` of ``center`` (the sensor, its range plus ``distance``) are tested, so the
    cost is O(E) plus O(H x nearby edges). Returns ``(edge indices, hit counts)``.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(points) == 0 or len(edges) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    a, b = nodes[edges[:, 0]], nodes[edges[:, 1]]
    candidates = np.arange(len(edges))
    if center is not None and np.isfinite(radius):
        near = point_segment_distance(np.asarray(center, np.float64)[:2], a, b)[0]
        candidates = np.flatnonzero(near <= radius + distance)
        if len(candidates) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    # A point within ``distance`` of an edge is within ``distance`` + half the edge's length
    # of its midpoint (triangle inequality): a k-d tree of the points keeps the exact test
    # below to the edges near them (a handful, where the scan has news, of thousands).
    half = 0.5 * np.linalg.norm(b[candidates] - a[candidates], axis=1)
    mid = 0.5 * (a[candidates] + b[candidates])
    near = cKDTree(points).query_ball_point(mid, half + distance, return_length=True)
    candidates = candidates[near > 0]
    if len(candidates) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    # Chunks of edges keep the (H, chunk) distance matrix near a few MB.
    chunk = max(1, 250_000 // len(points))
    hits = np.concatenate([
        (point_segment_distance(points, a[c], b[c]) <= distance).sum(axis=0)
        for c in np.array_split(candidates, max(1, -(-len(candidates) // chunk)))])
    keep = hits >= int(min_hits)
    return candidates[keep], hits[keep]
