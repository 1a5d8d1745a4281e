"""MDP solvers: the seeds' worked numbers, exact linear solves, the epsilon bound."""

import functools
import itertools

import numpy as np
import pytest
from scipy import sparse

from mdp_planner.core.mdp import (MDP, logistic_prior, policy_evaluation, policy_iteration,
                                  q_from_v, value_iteration)


def random_mdp(S, A, k, gamma, seed, dense=False):
    """Random MDP: k random successors per (s, a), uniform rewards in [0, 1]."""
    rng = np.random.default_rng(seed)
    P = []
    for _ in range(A):
        idx = rng.integers(0, S, (S, k))
        w = rng.random((S, k))
        w /= w.sum(axis=1, keepdims=True)
        p = sparse.csr_matrix((w.ravel(), idx.ravel(), np.arange(0, S * k + 1, k)),
                              shape=(S, S))
        P.append(p.toarray() if dense else p)
    return MDP(P, rng.random((S, A)), gamma)


def exact_optimum(mdp):
    """V* by dense linear solves: policy iteration written out with numpy only."""
    P = np.stack([p.toarray() for p in mdp.P])            # (A, S, S)
    policy = np.zeros(mdp.S, dtype=int)
    s = np.arange(mdp.S)
    for _ in range(200):
        V = np.linalg.solve(np.eye(mdp.S) - mdp.gamma * P[policy, s], mdp.R[s, policy])
        Q = mdp.R + mdp.gamma * np.einsum('ast,t->sa', P, V)
        better = Q.max(axis=1) > Q[s, policy] + 1e-12
        if not better.any():
            return V
        policy = np.where(better, Q.argmax(axis=1), policy)
    raise AssertionError('dense policy iteration did not converge')


# ---------------------------------------------------------------------- the seeds' numbers
def test_logistic_prior_is_the_seeds_0731():
    assert logistic_prior(2.0, 3.0) == pytest.approx(0.7310585786, abs=1e-9)
    p = logistic_prior(np.array([1.0, 3.0, 5.0]))
    np.testing.assert_allclose(p, [1 / (1 + np.exp(-2)), 0.5, 1 / (1 + np.exp(2))])


def test_self_loop_fixed_point_is_3_6_over_0_82():
    # With probability 0.2 earn 18 and come back, else stop: V = 0.2 (18 + 0.9 V).
    P = [np.array([[0.2, 0.8], [0.0, 1.0]])]
    R = np.array([[0.2 * 18.0], [0.0]])
    mdp = MDP(P, R, 0.9)
    vi = value_iteration(mdp, tol=1e-12)
    pi = policy_iteration(mdp)
    assert vi.V[0] == pytest.approx(3.6 / 0.82, abs=1e-11)
    assert pi.V[0] == pytest.approx(4.390243902439, abs=1e-11)
    assert vi.converged and vi.bound <= 1e-12


def inventory_mdp(capacity=3, gamma=0.9):
    """The essay's stock-ordering problem (Puterman 1994, section 3.2 numbers).

    Stock s in 0..M, order a in 0..M-s units, demand D in {0, 1, 2} with probabilities
    1/4, 1/2, 1/4; sell min(D, s + a) at 8 each, pay 4 + 2a for a non-empty order and 1 per
    unit held; next stock max(s + a - D, 0).
    """
    M = capacity
    demand, p_demand = np.array([0, 1, 2]), np.array([0.25, 0.5, 0.25])
    S = A = M + 1
    P = [np.zeros((S, S)) for _ in range(A)]
    R = np.zeros((S, A))
    mask = np.zeros((S, A), dtype=bool)
    for s in range(S):
        for a in range(A):
            if s + a > M:
                P[a][s, s] = 1.0
                continue
            mask[s, a] = True
            stock = s + a
            sold = np.minimum(demand, stock)
            R[s, a] = (p_demand * 8 * sold).sum() - (4 + 2 * a if a else 0) - stock
            for d, pd in zip(demand, p_demand):
                P[a][s, max(stock - d, 0)] += pd
    return MDP(P, R, gamma, mask=mask)


def test_inventory_mdp_matches_brute_force_and_a_linear_solve():
    mdp = inventory_mdp()
    vi = value_iteration(mdp, tol=1e-10)
    pi = policy_iteration(mdp)
    # Brute force over every deterministic stationary policy, each by a dense solve.
    P = np.stack([p.toarray() for p in mdp.P])
    s = np.arange(mdp.S)
    choices = [np.flatnonzero(mdp.mask[i]) for i in s]
    best_V, best_policy = None, None
    for policy in itertools.product(*choices):
        policy = np.array(policy)
        V = np.linalg.solve(np.eye(mdp.S) - mdp.gamma * P[policy, s], mdp.R[s, policy])
        if best_V is None or np.all(V >= best_V - 1e-12) and np.any(V > best_V + 1e-12):
            best_V, best_policy = V, policy
    np.testing.assert_allclose(pi.V, best_V, atol=1e-10)
    np.testing.assert_allclose(vi.V, best_V, atol=1e-10)
    np.testing.assert_array_equal(pi.policy, best_policy)
    np.testing.assert_array_equal(vi.policy, best_policy)
    # Ordering up when empty and not ordering when full are what any stock rule does.
    assert best_policy[0] > 0 and best_policy[3] == 0
    assert mdp.mask[s, vi.policy].all()


def test_main_road_versus_side_road_expected_times():
    # States: start, main road clear, main road congested, goal. Rewards are -time.
    def road_mdp(side_time):
        P_main = np.zeros((4, 4))
        P_main[0, 1], P_main[0, 2] = 0.8, 0.2
        P_main[1, 3] = P_main[2, 3] = P_main[3, 3] = 1.0
        P_side = np.zeros((4, 4))
        P_side[0, 3] = 1.0
        P_side[1, 3] = P_side[2, 3] = P_side[3, 3] = 1.0
        R = np.array([[0.0, -side_time], [-1.0, -1.0], [-1000.0, -1000.0], [0.0, 0.0]])
        return MDP([P_main, P_side], R, 1.0)

    slow_side = road_mdp(300.0)
    sol = value_iteration(slow_side, tol=1e-12)
    assert -sol.V[0] == pytest.approx(0.8 * 1 + 0.2 * 1000)
    assert -sol.V[0] == pytest.approx(200.8)
    assert -sol.V[0] != pytest.approx(800.2)
    assert sol.policy[0] == 0                       # the main road, despite the jams
    fast_side = road_mdp(150.0)
    sol = policy_iteration(fast_side, policy0=np.zeros(4, dtype=int))
    assert sol.policy[0] == 1 and -sol.V[0] == pytest.approx(150.0)


# ---------------------------------------------------------------------- exactness
@pytest.mark.parametrize('seed', range(4))
@pytest.mark.parametrize('gamma', [0.5, 0.9, 0.99])
def test_vi_and_pi_agree_with_an_exact_linear_solve(seed, gamma):
    mdp = random_mdp(60, 3, 4, gamma, seed)
    V_star = exact_optimum(mdp)
    pi = policy_iteration(mdp)
    vi = value_iteration(mdp, tol=1e-9)
    np.testing.assert_allclose(pi.V, V_star, atol=1e-9)
    assert np.abs(vi.V - V_star).max() <= 1e-9
    # Bellman optimality of the exact answer, through q_from_v.
    np.testing.assert_allclose(q_from_v(mdp, V_star).max(axis=1), V_star, atol=1e-9)


@functools.lru_cache(maxsize=None)
def bound_case(seed):
    mdp = random_mdp(200, 4, 3, 0.95, 10 + seed)
    return mdp, exact_optimum(mdp)


@pytest.mark.parametrize('stopping', ['bounds', 'residual'])
@pytest.mark.parametrize('tol', [1e-2, 1e-4, 1e-6])
def test_epsilon_optimality_bound_holds(stopping, tol):
    for seed in range(3):
        mdp, V_star = bound_case(seed)
        vi = value_iteration(mdp, tol=tol, stopping=stopping)
        err = np.abs(vi.V - V_star).max()
        assert vi.converged and err <= vi.bound <= tol
        # The greedy policy is 2 tol-optimal.
        V_pi = policy_evaluation(mdp, vi.policy)
        assert (V_star - V_pi).max() <= 2 * tol + 1e-12
        assert len(vi.residuals) == vi.iterations


def test_bounds_stop_needs_far_fewer_sweeps_than_the_residual_rule():
    mdp = random_mdp(2000, 4, 5, 0.95, 3)
    fast = value_iteration(mdp, tol=1e-6, stopping='bounds')
    slow = value_iteration(mdp, tol=1e-6, stopping='residual')
    assert fast.iterations * 4 < slow.iterations
    assert np.abs(fast.V - slow.V).max() <= 2e-6
    np.testing.assert_array_equal(fast.policy, slow.policy)


def test_warm_start_from_the_optimum_stops_at_once():
    mdp = random_mdp(300, 3, 5, 0.9, 5)
    V_star = policy_iteration(mdp).V
    warm = value_iteration(mdp, tol=1e-8, V0=V_star)
    assert warm.iterations == 1
    cold = value_iteration(mdp, tol=1e-8)
    assert cold.iterations > 5


def test_dense_and_sparse_inputs_agree():
    dense = random_mdp(40, 3, 4, 0.9, 7, dense=True)
    sparse_ = random_mdp(40, 3, 4, 0.9, 7)
    np.testing.assert_allclose(value_iteration(dense, tol=1e-10).V,
                               value_iteration(sparse_, tol=1e-10).V, atol=1e-10)


def test_masked_actions_are_never_chosen():
    mdp = random_mdp(50, 4, 3, 0.9, 8)
    mask = np.ones((50, 4), dtype=bool)
    mask[:, 2] = False                     # a very good action that is not there
    R = mdp.R.copy()
    R[:, 2] = 100.0
    masked = MDP(mdp.P, R, 0.9, mask=mask)
    for sol in (value_iteration(masked, tol=1e-9), policy_iteration(masked)):
        assert not np.any(sol.policy == 2)
    np.testing.assert_allclose(value_iteration(masked, tol=1e-9).V,
                               policy_iteration(masked).V, atol=1e-9)


def test_undiscounted_shortest_path_with_an_absorbing_goal():
    # A chain 0 -> 1 -> 2 (goal) with costs 2 and 3; or a direct jump 0 -> 2 costing 6.
    step = np.array([[0, 1, 0], [0, 0, 1], [0, 0, 1.0]])
    jump = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1.0]])
    R = np.array([[-2.0, -6.0], [-3.0, -3.0], [0.0, 0.0]])
    mdp = MDP([step, jump], R, 1.0)
    vi = value_iteration(mdp, tol=1e-12)
    pi = policy_iteration(mdp, policy0=np.array([1, 1, 0]))
    np.testing.assert_allclose(vi.V, [-5.0, -3.0, 0.0])
    np.testing.assert_allclose(pi.V, [-5.0, -3.0, 0.0])
    assert vi.converged and vi.bound <= 1e-12     # positive costs: the SSP bound holds
    # A zero-cost action outside the goal voids it: the plain residual stop, no claim.
    free = MDP([step, jump], np.array([[0.0, -6.0], [-3.0, -3.0], [0.0, 0.0]]), 1.0)
    loose = value_iteration(free, tol=1e-12)
    assert loose.converged and loose.bound == np.inf
    np.testing.assert_allclose(loose.V, [-3.0, -3.0, 0.0])


def random_ssp(S, A, k, seed, stay=False):
    """Random SSP with S + 1 states, the last one the goal.

    k successors per (s, a), each (s, a) terminating with probability in [0.02, 0.2] (so
    every policy is proper), costs in [0.1, 1]. With ``stay``, action 0 of every state is
    a self loop instead: improper, yet it costs.
    """
    rng = np.random.default_rng(seed)
    n = S + 1
    P = []
    for a in range(A):
        idx = rng.integers(0, S, (S, k))
        w = rng.random((S, k))
        done = rng.uniform(0.02, 0.2, S)
        w *= ((1.0 - done) / w.sum(axis=1))[:, None]
        p = sparse.csr_matrix((np.c_[w, done].ravel(), np.c_[idx, np.full(S, S)].ravel(),
                               np.arange(0, S * (k + 1) + 1, k + 1)), shape=(S, n))
        goal = sparse.csr_matrix(([1.0], ([0], [S])), shape=(1, n))
        P.append(sparse.identity(n, format='csr') if stay and a == 0
                 else sparse.vstack([p, goal], format='csr'))
    R = np.zeros((n, A))
    R[:S] = -rng.uniform(0.1, 1.0, (S, A))
    return MDP(P, R, 1.0)


def exact_ssp_optimum(mdp):
    """V* of an SSP whose last state is the goal, by dense policy iteration on the rest."""
    P = np.stack([p.toarray() for p in mdp.P])[:, :-1, :-1]   # drop the goal
    S = mdp.S - 1
    s = np.arange(S)
    policy = np.ones(S, dtype=int)           # action 1: proper in both kinds of case
    for _ in range(200):
        V = np.linalg.solve(np.eye(S) - P[policy, s], mdp.R[s, policy])
        Q = mdp.R[:-1] + np.einsum('ast,t->sa', P, V)
        better = Q.max(axis=1) > Q[s, policy] + 1e-12
        if not better.any():
            return np.append(V, 0.0)
        policy = np.where(better, Q.argmax(axis=1), policy)
    raise AssertionError('dense policy iteration did not converge')


@pytest.mark.parametrize('stay', [False, True])
@pytest.mark.parametrize('stopping', ['bounds', 'residual'])
@pytest.mark.parametrize('tol', [1e-2, 1e-5, 1e-9])
def test_undiscounted_bound_holds_on_random_ssps(stay, stopping, tol):
    for seed in range(3):
        mdp = random_ssp(150, 3, 4, 20 + seed, stay=stay)
        V_star = exact_ssp_optimum(mdp)
        # From below (V0 = 0: every cost unpaid), far above, and from noise.
        starts = [None, np.full(mdp.S, -100.0),
                  V_star + np.random.default_rng(seed).normal(0.0, 1.0, mdp.S)]
        for V0 in starts:
            vi = value_iteration(mdp, tol=tol, V0=V0, stopping=stopping)
            assert vi.converged and vi.bound <= tol
            assert np.abs(vi.V - V_star).max() <= vi.bound + 1e-12
            assert vi.V[-1] == 0.0
            # The returned policy's exact value (sparse linear solve): 2 tol-optimal.
            V_pi = policy_evaluation(mdp, vi.policy, method='direct')
            assert 0.0 <= (V_star - V_pi).max() <= 2 * vi.bound + 1e-12


def test_undiscounted_stop_is_no_looser_than_needed():
    # The bound is a guarantee, not a licence to stop early: the first sweeps' residuals
    # are far above tol and the values there are far from V*.
    mdp = random_ssp(150, 3, 4, 30)
    V_star = exact_ssp_optimum(mdp)
    vi = value_iteration(mdp, tol=1e-6)
    early = value_iteration(mdp, tol=1e-6, max_iter=vi.iterations // 2)
    assert not early.converged and early.bound == np.inf
    assert np.abs(early.V - V_star).max() > 1e-6
    assert vi.residuals[-1] < 1e-6


def test_improper_policy_is_reported():
    stay = np.eye(2)
    go = np.array([[0.0, 1.0], [0.0, 1.0]])
    mdp = MDP([stay, go], np.array([[-1.0, -1.0], [0.0, 0.0]]), 1.0)
    with pytest.raises(ValueError):
        policy_evaluation(mdp, [0, 0], method='direct')


@pytest.mark.parametrize('P, R, gamma, match', [
    ([np.array([[0.5, 0.4], [0.0, 1.0]])], np.zeros((2, 1)), 0.9, 'sums to'),
    ([np.array([[1.5, -0.5], [0.0, 1.0]])], np.zeros((2, 1)), 0.9, 'negative'),
    ([np.eye(2)], np.zeros((3, 1)), 0.9, 'R has shape'),
    ([np.eye(2)], np.zeros((2, 1)), 1.5, 'gamma'),
])
def test_malformed_mdps_are_rejected(P, R, gamma, match):
    with pytest.raises(ValueError, match=match):
        MDP(P, R, gamma)
