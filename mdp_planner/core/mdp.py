"""Finite Markov decision processes: value iteration, policy iteration, policy evaluation.

The convention is pymdptoolbox's (Chades et al. 2014): ``P`` is a sequence of ``A``
sparse (S, S) row-stochastic matrices, ``P[a][s, t] = Pr(t | s, a)``; ``R`` is the (S, A)
expected immediate reward; ``gamma`` the discount. Rewards are *maximised*: a cost
problem (expected time to a goal) passes ``R = -cost`` and reads the cost as ``-V``. An
optional (S, A) boolean ``mask`` marks the actions that exist in each state. Value
iteration stops on guaranteed error bounds (:func:`value_iteration`).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy import sparse
from scipy.sparse import linalg as sla
from scipy.special import expit

STOPPING = ('bounds', 'residual')


def logistic_prior(d, mean_d=None) -> np.ndarray:
    """The seed's logistic transition prior ``p = 1 / (1 + exp(d - mean_d))``.

    ``d`` is any per-edge quantity (a length [m], a travel time [s]); ``mean_d`` defaults
    to the mean of ``d``. An edge of average ``d`` gets 0.5, shorter ones more.
    """
    d = np.asarray(d, dtype=np.float64)
    if mean_d is None:
        mean_d = float(d.mean()) if d.size else 0.0
    return expit(mean_d - d)


class MDP:
    """A finite MDP ``(P, R, gamma)`` in the pymdptoolbox convention, plus an action mask.

    Parameters
    ----------
    P : sequence of A sparse or dense (S, S) arrays
        Row-stochastic transition matrices, one per action.
    R : (S, A) array_like
        Expected immediate reward of each action in each state.
    gamma : float
        Discount in (0, 1]. With ``gamma == 1`` the MDP must be a stochastic shortest path
        problem: every state reaches a zero-reward absorbing state under some policy.
    mask : (S, A) bool array_like, optional
        Available actions (default all). Every state needs at least one.
    validate : bool
        Check shapes, non-negativity and row sums (vectorised, O(nnz)).

    """

    def __init__(self, P: Sequence, R, gamma: float, mask=None, validate: bool = True):
        self.P = [sparse.csr_matrix(p, dtype=np.float64) for p in P]
        self.R = np.ascontiguousarray(R, dtype=np.float64)
        self.gamma = float(gamma)
        self.A = len(self.P)
        self.S = self.P[0].shape[0] if self.A else 0
        if self.R.ndim == 1 and self.A == 1:
            self.R = self.R.reshape(-1, 1)
        self.mask = (np.ones((self.S, self.A), dtype=bool) if mask is None
                     else np.ascontiguousarray(mask, dtype=bool))
        self._stacked = None
        self._absorbing = None
        if validate:
            self._validate()

    def _validate(self):
        if self.A == 0:
            raise ValueError('an MDP needs at least one action')
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f'gamma must be in (0, 1], got {self.gamma}')
        for a, p in enumerate(self.P):
            if p.shape != (self.S, self.S):
                raise ValueError(f'P[{a}] has shape {p.shape}, expected {(self.S, self.S)}')
            if p.nnz and (p.data.min() < 0.0 or not np.isfinite(p.data).all()):
                raise ValueError(f'P[{a}] has a negative or non-finite probability')
            rows = np.asarray(p.sum(axis=1)).ravel()
            bad = np.flatnonzero(np.abs(rows - 1.0) > 1e-9)
            if len(bad):
                raise ValueError(f'P[{a}] row {bad[0]} sums to {rows[bad[0]]}, not 1')
        if self.R.shape != (self.S, self.A):
            raise ValueError(f'R has shape {self.R.shape}, expected {(self.S, self.A)}')
        if not np.isfinite(self.R[self.mask]).all():
            raise ValueError('R has a non-finite reward for an available action')
        if self.mask.shape != (self.S, self.A):
            raise ValueError(f'mask has shape {self.mask.shape}, expected {(self.S, self.A)}')
        if not self.mask.any(axis=1).all():
            s = int(np.flatnonzero(~self.mask.any(axis=1))[0])
            raise ValueError(f'state {s} has no available action')

    def stacked(self) -> sparse.csr_matrix:
        """``gamma * [P[0]; P[1]; ...]`` as one (A*S, S) CSR matrix (row ``a*S + s``); cached."""
        if self._stacked is None:
            stacked = sparse.vstack(self.P, format='csr')
            stacked.data *= self.gamma
            self._stacked = stacked
        return self._stacked

    def flat_reward(self) -> np.ndarray:
        """(A*S,) rewards in stacked order, ``-inf`` for unavailable actions."""
        return np.where(self.mask, self.R, -np.inf).T.ravel()

    def absorbing(self) -> np.ndarray:
        """(S,) bool: every available action is a zero-reward self loop (a terminal state)."""
        if self._absorbing is None:
            stays = np.stack([p.diagonal() >= 1.0 - 1e-12 for p in self.P], axis=1)
            self._absorbing = np.all(~self.mask | (stays & (self.R == 0.0)), axis=1)
        return self._absorbing

    def cost_range(self) -> tuple:
        """``(c_min, c_max)`` of the costs ``-R`` of available actions in non-terminal states.

        ``(inf, -inf)`` when every state is terminal.
        """
        live = self.mask & ~self.absorbing()[:, None]
        if not live.any():
            return np.inf, -np.inf
        cost = -self.R[live]
        return float(cost.min()), float(cost.max())


@dataclass
class Solution:
    """What a solver returns.

    ``V`` (S,) values, ``policy`` (S,) greedy action per state, ``iterations`` sweeps (value
    iteration) or improvement steps (policy iteration), ``residuals`` the sup-norm Bellman
    residual ``max |TV - V|`` of every iteration, ``bound`` a guaranteed bound on
    ``max |V - V*|`` (``inf`` when none is known: ``gamma == 1`` with an action of cost
    ``<= 0`` outside the terminal states), ``time`` [s].
    """

    V: np.ndarray
    policy: np.ndarray
    iterations: int
    residuals: np.ndarray
    converged: bool
    bound: float = np.inf
    time: float = 0.0
    extra: dict = field(default_factory=dict)


def q_from_v(mdp: MDP, V) -> np.ndarray:
    """(S, A) action values ``Q = R + gamma P V`` (``-inf`` for unavailable actions)."""
    V = np.asarray(V, dtype=np.float64)
    q = mdp.stacked() @ V
    q += mdp.flat_reward()
    return q.reshape(mdp.A, mdp.S).T.copy()


def value_iteration(mdp: MDP, tol: float = 1e-6, V0=None, max_iter: int = 100_000,
                    stopping: str = 'bounds') -> Solution:
    """Value iteration with vectorised sparse Bellman backups and a guaranteed stop.

    Parameters
    ----------
    mdp : MDP
    tol : float
        Accuracy of the returned values: stops once ``max |V - V*| <= tol`` is guaranteed
        (``bound``); the greedy policy returned is then ``2 tol``-optimal. For ``gamma ==
        1`` the guarantee needs every non-terminal action to cost ``> 0`` (Notes);
        otherwise it stops when ``max |TV - V| <= tol``, which promises nothing
        about V* (``bound = inf``).
    V0 : (S,) array_like, optional
        Warm start (default zeros); any finite vector converges. With ``gamma == 1`` its
        entries at terminal states are ignored (pinned to 0).
    max_iter : int
        Sweep limit; ``converged`` is False if it is reached.
    stopping : {'bounds', 'residual'}
        ``'bounds'``: MacQueen-Porteus bounds (SSP bounds for ``gamma == 1``), return their
        mid-point. ``'residual'``: the same bounds from the sup-norm residual ``r = max |TV
        - V|`` alone (``min(d), max(d)`` replaced by ``-r, r``; for ``gamma < 1`` the
        textbook rule ``r <= tol (1 - gamma) / gamma``), return ``TV``.

    Notes
    -----
    All actions are stacked into one (A*S, S) CSR matrix, so one sweep is a single sparse
    mat-vec. For ``gamma < 1`` the stop is the MacQueen (1966) / Porteus (1971) bound:
    with ``d = TV - V``,

        TV + g/(1-g) * min(d)  <=  V*  <=  TV + g/(1-g) * max(d),

    whose mid-point is within ``g/(1-g) * span(d) / 2`` of V*; ``span(d)`` shrinks much
    faster than its sup-norm on well-mixing MDPs. For ``gamma == 1`` (a stochastic
    shortest path problem such as the route MDP), in costs ``J = -V`` with ``mu`` greedy,
    ``d = TJ - J`` on the non-terminal states (terminal: every available action a
    zero-reward self loop, value pinned to 0) and ``N_pi`` the expected number of steps
    to termination under ``pi``,

        TJ + (N* - 1) min(d)  <=  J*  <=  J_mu  <=  TJ + (N_mu - 1) max(d)

    (Bertsekas, *Dynamic Programming and Optimal Control* II, SSP error bounds). When
    every non-terminal action costs between ``c_min > 0`` and ``c_max``, ``J_pi / c_max
    <= N_pi <= J_pi / c_min`` makes both sides bounds on ``J*`` that need no ``N``
    (Hansen, UAI 2011, "Suboptimality bounds for stochastic shortest path problems");
    ``max(d) < c_min`` also proves ``mu`` proper.

    """
    if stopping not in STOPPING:
        raise ValueError(f'stopping must be one of {STOPPING}, got {stopping!r}')
    t0 = time.perf_counter()
    S, A, g = mdp.S, mdp.A, mdp.gamma
    V = np.zeros(S) if V0 is None else np.array(V0, dtype=np.float64).reshape(S)
    if not np.isfinite(V).all():
        raise ValueError('V0 must be finite')
    Pg, r = mdp.stacked(), mdp.flat_reward()
    k = g / (1.0 - g) if g < 1.0 else np.inf
    ssp = None
    if g == 1.0:
        terminal = mdp.absorbing()
        V[terminal] = 0.0               # the SSP's values; any other offset is not V*
        c_min, c_max = mdp.cost_range()
        live = ~terminal
        if c_min > 0.0 or not live.any():
            ssp = (live, c_min, c_max)
    residuals = []
    converged, bound = False, np.inf
    for it in range(1, max_iter + 1):
        q = Pg @ V
        q += r
        Q = q.reshape(A, S)
        TV = Q.max(axis=0)
        d = TV - V
        lo, hi = float(d.min()), float(d.max())
        residuals.append(max(abs(lo), abs(hi)))
        if g < 1.0 and stopping == 'bounds':
            bound = k * (hi - lo) / 2.0
            if bound <= tol:
                V = TV + k * (hi + lo) / 2.0
                converged = True
                break
        elif g < 1.0:
            bound = k * residuals[-1]
            if bound <= tol:
                V, converged = TV, True
                break
        elif ssp is not None:
            V_new, bound = _ssp_stop(TV, d, ssp, stopping == 'residual')
            if bound <= tol:
                V, converged = V_new, True
                break
        elif residuals[-1] <= tol:
            V, converged = TV, True
            break
        V = TV
    # Greedy w.r.t. the last swept V: its suboptimality is at most twice the value bound.
    policy = Q.argmax(axis=0)
    return Solution(V=V, policy=policy, iterations=it, residuals=np.array(residuals),
                    converged=converged, bound=bound if converged else np.inf,
                    time=time.perf_counter() - t0)


def _ssp_stop(TV, d, ssp, residual_only: bool) -> tuple:
    """``(V, bound)`` of the SSP error bounds (:func:`value_iteration`) after one sweep.

    In costs ``J1 = TJ``: ``J_mu <= U`` and ``J* >= L``, each the fixed point of the
    bound with ``N`` replaced by ``J / c_min`` or ``J / c_max`` (whichever side is valid
    for the sign of ``max(d)`` / ``min(d)``), or by ``N >= 1`` where that is tighter.
    ``V`` is the mid-point ``-(L + U) / 2`` (``-TJ`` when ``residual_only``), ``bound`` the
    largest distance from it to either bound; ``inf`` while ``max(d) >= c_min``.
    """
    live, c_min, c_max = ssp
    if not live.any():
        return TV, 0.0
    J1 = -TV[live]
    dj = -d[live]                     # TJ - J in costs
    if residual_only:
        hi = float(np.abs(dj).max())
        lo = -hi
    else:
        lo, hi = float(dj.min()), float(dj.max())
    if hi >= c_min:
        return TV, np.inf
    if hi <= 0.0:
        U = np.minimum(J1, (J1 - hi) / (1.0 - hi / c_max))
    else:
        U = (J1 - hi) / (1.0 - hi / c_min)
    if lo < 0.0:
        L = (J1 - lo) / (1.0 - lo / c_min)
    elif lo < c_max:
        L = np.maximum(J1, (J1 - lo) / (1.0 - lo / c_max))
    else:
        L = J1
    V = TV.copy()
    if residual_only:
        bound = float(max((U - J1).max(), (J1 - L).max()))
    else:
        V[live] = -(L + U) / 2.0
        bound = float((U - L).max()) / 2.0
    return V, bound


def policy_matrix(mdp: MDP, policy) -> tuple:
    """``(P_pi (S, S) CSR, R_pi (S,))`` of a deterministic policy (S,) of action indices."""
    policy = np.asarray(policy, dtype=np.int64).reshape(mdp.S)
    s = np.arange(mdp.S)
    if not mdp.mask[s, policy].all():
        bad = int(np.flatnonzero(~mdp.mask[s, policy])[0])
        raise ValueError(f'policy picks unavailable action {policy[bad]} in state {bad}')
    rows = sum(sparse.diags((policy == a).astype(np.float64)) @ p
               for a, p in enumerate(mdp.P) if np.any(policy == a))
    return sparse.csr_matrix(rows), mdp.R[s, policy]


def policy_evaluation(mdp: MDP, policy, method: str = 'auto', rtol: float = 1e-12) -> np.ndarray:
    """Exact value of a deterministic policy: solve ``(I - gamma P_pi) V = R_pi``.

    ``method``: ``'direct'`` (SuperLU; best on planar route graphs, hopeless on large
    random graphs whose factor fills in), ``'iterative'`` (BiCGSTAB to ``rtol``; the
    system is well conditioned for ``gamma < 1``) or ``'auto'`` (iterative, falling back
    to direct when it does not converge). With ``gamma == 1`` absorbing zero-reward
    states are pinned to 0; a policy that never reaches one raises ValueError.
    """
    P_pi, R_pi = policy_matrix(mdp, policy)
    S = mdp.S
    M = (sparse.identity(S, format='csr') - mdp.gamma * P_pi).tocsr()
    b = R_pi.copy()
    if mdp.gamma == 1.0:
        # A row of I - P that is all zero is an absorbing state; V there is 0 (reward 0).
        absorbing = np.flatnonzero(P_pi.diagonal() >= 1.0 - 1e-15)
        if np.any(R_pi[absorbing] != 0.0):
            raise ValueError('an absorbing state has a non-zero reward: values diverge')
        fix = sparse.csr_matrix((np.ones(len(absorbing)), (absorbing, absorbing)),
                                shape=(S, S))
        keep = sparse.diags(np.where(np.isin(np.arange(S), absorbing), 0.0, 1.0))
        M = (keep @ M + fix).tocsr()
        b[absorbing] = 0.0
    V = None
    if method in ('auto', 'iterative'):
        V, info = sla.bicgstab(M, b, rtol=rtol, atol=0.0, maxiter=10 * S + 1000)
        scale = max(1.0, float(np.abs(b).max(initial=0.0)))
        if info != 0 or not np.isfinite(V).all() or np.abs(M @ V - b).max() > 1e3 * rtol * scale:
            if method == 'iterative':
                raise ValueError(f'BiCGSTAB did not converge (info={info})')
            V = None
    if V is None:
        with warnings.catch_warnings():
            warnings.simplefilter('error', sla.MatrixRankWarning)
            try:
                V = sla.spsolve(M.tocsc(), b)
            except sla.MatrixRankWarning as exc:
                raise ValueError('singular policy system: the policy never reaches an '
                                 'absorbing state (improper)') from exc
        if not np.isfinite(V).all():
            raise ValueError('policy evaluation diverged (improper policy?)')
    return np.asarray(V, dtype=np.float64)


def policy_iteration(mdp: MDP, policy0=None, V0=None, max_iter: int = 1000,
                     method: str = 'auto') -> Solution:
    """Howard's policy iteration with exact sparse policy evaluation.

    Starts from ``policy0`` (default: greedy w.r.t. ``V0``, itself default zeros), and
    stops when the greedy policy no longer changes; an action within ``1e-12`` (relative)
    of the best keeps its place so ties cannot cycle. With ``gamma == 1`` the start policy
    must be proper (reach an absorbing state from everywhere). ``residuals`` holds the
    Bellman residual of each evaluated policy; ``bound`` is 0 on convergence (exact up to
    the linear solve).
    """
    t0 = time.perf_counter()
    if policy0 is None:
        V = np.zeros(mdp.S) if V0 is None else np.asarray(V0, dtype=np.float64)
        policy = q_from_v(mdp, V).argmax(axis=1)
    else:
        policy = np.asarray(policy0, dtype=np.int64).reshape(mdp.S).copy()
    residuals = []
    converged = False
    s = np.arange(mdp.S)
    for it in range(1, max_iter + 1):
        V = policy_evaluation(mdp, policy, method=method)
        Q = q_from_v(mdp, V)
        best = Q.max(axis=1)
        residuals.append(float(np.abs(best - V).max()))
        current = Q[s, policy]
        keep = current >= best - 1e-12 * np.maximum(1.0, np.abs(best))
        new = np.where(keep, policy, Q.argmax(axis=1))
        if np.array_equal(new, policy):
            converged = True
            break
        policy = new
    return Solution(V=V, policy=policy, iterations=it, residuals=np.array(residuals),
                    converged=converged, bound=0.0 if converged else np.inf,
                    time=time.perf_counter() - t0)


def greedy_policy(mdp: MDP, V) -> np.ndarray:
    """(S,) action maximising ``R + gamma P V`` in each state."""
    return q_from_v(mdp, V).argmax(axis=1)
