"""Particle swarm optimisation (Kennedy & Eberhart 1995), vectorised over the swarm.

Global-best PSO with Clerc & Kennedy's (2002) constriction weights in inertia form. The
objective gets the whole (P, D) swarm at once, so ``iters`` iterations cost ``iters * P``
evaluations, as pyswarms' ``GlobalBestPSO.optimize(f, iters)``.
"""

from __future__ import annotations

import numpy as np

W = 0.7298        # inertia weight (Clerc-Kennedy constriction chi)
C1 = 1.49618      # cognitive coefficient (chi * 2.05)
C2 = 1.49618      # social coefficient (chi * 2.05)


def minimize(f, bounds, n_particles: int = 30, iters: int = 100, seed: int = 0,
             w: float = W, c1: float = C1, c2: float = C2, x0=None,
             v_max=None):
    """Minimise ``f`` over the box ``bounds`` with a global-best particle swarm.

    Per particle and dimension, with r1, r2 ~ U(0, 1) drawn for each,

        v <- w v + c1 r1 (p_best - x) + c2 r2 (g_best - x),   x <- clip(x + v, low, high);

    velocities start uniform in +-(high - low) / 2.

    Parameters
    ----------
    f : callable
        ``f(X) -> (P,)`` costs of a (P, D) batch of positions.
    bounds : (low, high)
        Two arrays of D values (or scalars with ``x0`` giving D), ``low < high``.
    n_particles, iters : int
        Swarm size P and number of iterations (each evaluates the whole swarm once).
    seed : int
        Seed of ``np.random.default_rng``; same seed, same result.
    w, c1, c2 : float
        Inertia, cognitive and social weights.
    x0 : (D,) array, optional
        A known position placed as particle 0 (the result is then never worse than it).
    v_max : float or None
        Velocity clamp per dimension as a fraction of ``high - low``; None (default)
        relies on the constriction weights alone, as Clerc & Kennedy show suffices.

    Returns
    -------
    (x_best (D,), f_best float, history (iters,))
        The best position, its cost and the best cost after each iteration.

    """
    low, high = (np.asarray(b, dtype=np.float64) for b in bounds)
    if x0 is not None:
        x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
        low = np.broadcast_to(low, x0.shape).copy()
        high = np.broadcast_to(high, x0.shape).copy()
    low, high = np.atleast_1d(low), np.atleast_1d(high)
    if low.shape != high.shape or np.any(~(high > low)):
        raise ValueError('bounds must be (low, high) with low < high in every dimension')
    n_particles, iters = int(n_particles), int(iters)
    if n_particles < 1 or iters < 1:
        raise ValueError('n_particles and iters must be >= 1')
    rng = np.random.default_rng(seed)
    dim = len(low)
    width = high - low
    x = low + rng.random((n_particles, dim)) * width
    if x0 is not None:
        x[0] = np.clip(x0, low, high)
    v = (rng.random((n_particles, dim)) - 0.5) * width
    vlim = None if v_max is None else v_max * width
    p_best = x.copy()
    p_cost = np.full(n_particles, np.inf)
    g_best = x[0].copy()
    g_cost = np.inf
    history = np.empty(iters)
    pull = np.empty_like(x)
    block = max(1, min(iters, (1 << 14) // (2 * n_particles * dim)))  # 128 kB of draws
    for it in range(iters):
        cost = np.asarray(f(x), dtype=np.float64).reshape(n_particles)
        better = cost < p_cost
        np.copyto(p_best, x, where=better[:, None])
        np.minimum(p_cost, cost, out=p_cost)
        j = p_cost.argmin()
        if p_cost[j] < g_cost:
            g_cost = float(p_cost[j])
            g_best = p_best[j].copy()
        history[it] = g_cost
        if it == iters - 1:
            break
        if it % block == 0:
            # r1, r2 ~ U(0, 1) for the next iterations in one draw, pre-scaled by c1, c2.
            draws = rng.random((block, 2, n_particles, dim))
            draws[:, 0] *= c1
            draws[:, 1] *= c2
        r = draws[it % block]
        v *= w
        np.subtract(p_best, x, out=pull)
        pull *= r[0]
        v += pull
        np.subtract(g_best, x, out=pull)
        pull *= r[1]
        v += pull
        if vlim is not None:
            np.minimum(np.maximum(v, -vlim, out=v), vlim, out=v)
        x += v
        # A particle leaving the box stops on its wall ("nearest" boundary handling).
        np.minimum(np.maximum(x, low, out=x), high, out=x)
    return g_best, g_cost, history
