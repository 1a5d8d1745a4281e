"""RouteMDP: Dijkstra exactly when every edge is open, detours when one is not."""

import networkx as nx
import numpy as np
import pytest
from scipy.spatial import cKDTree

from mdp_planner.core.roadmap import Roadmap
from mdp_planner.core.route_mdp import RouteChooser, RouteEnv, RouteMDP, should_switch


def geometric_roadmap(n=250, radius=1.3, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0.0, 10.0, (n, 2))
    pairs = cKDTree(pts).query_pairs(radius, output_type='ndarray')
    return Roadmap.from_graph(pts, pairs)


def to_networkx(rm):
    g = nx.Graph()
    g.add_nodes_from(range(rm.n_nodes))
    g.add_weighted_edges_from((int(u), int(v), float(w))
                              for (u, v), w in zip(rm.edges, rm.lengths))
    return g


def test_all_open_reproduces_dijkstra_route_and_cost():
    rm = geometric_roadmap()
    goal = 0
    route = RouteMDP(rm, goal, success=1.0, nominal_speed=0.22)
    sol = route.solve()
    assert sol.iterations == 1 and sol.converged   # the Dijkstra start is already V*
    g = to_networkx(rm)
    lengths, paths = nx.single_source_dijkstra(g, goal)
    reachable = np.flatnonzero(route.reachable)
    assert len(reachable) == len(lengths)
    for start in reachable[::7]:
        expected = paths[int(start)][::-1]
        np.testing.assert_array_equal(route.most_likely_route(start), expected)
        assert route.expected_time(start) == pytest.approx(lengths[int(start)] / 0.22,
                                                           rel=1e-12, abs=1e-12)
        assert route.route_time(expected) == pytest.approx(route.expected_time(start),
                                                           rel=1e-12)
    pi = route.solve('policy_iteration')
    assert pi.iterations == 1
    np.testing.assert_allclose(route.V[reachable], -np.array(
        [lengths[int(s)] for s in reachable]) / 0.22, rtol=1e-12)


def test_value_and_policy_iteration_agree_with_uncertain_edges():
    rm = geometric_roadmap(seed=1)
    rng = np.random.default_rng(1)
    p = rng.uniform(0.2, 1.0, rm.n_edges)
    route = RouteMDP(rm, 5, success=p, failure_cost=4.0)
    vi = route.solve('value_iteration', tol=1e-9)
    V_vi = route.V.copy()
    pi = route.solve('policy_iteration')
    ok = route.reachable
    assert vi.converged and pi.converged
    np.testing.assert_allclose(V_vi[ok], route.V[ok], atol=1e-6)
    # Uncertainty only adds time: the Dijkstra bound stays below the expected time.
    assert np.all(route.expected_time()[ok] >= route.distance[ok] / 0.22 - 1e-9)


def corridors(p_short):
    """S=0 .. G=3: a short corridor 0-1-3 (10 m) and a long one 0-2-3 (~14.1 m)."""
    nodes = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [10.0, 0.0]])
    rm = Roadmap.from_graph(nodes, [(0, 1), (1, 3), (0, 2), (2, 3)])
    p = np.ones(rm.n_edges)
    p[(rm.edges == [1, 3]).all(axis=1)] = p_short
    return rm, p


def test_low_success_edge_makes_the_detour_win():
    rm, p = corridors(0.2)
    route = RouteMDP(rm, 3, success=p, nominal_speed=1.0, failure_cost=10.0)
    route.solve(tol=1e-10)
    np.testing.assert_array_equal(route.most_likely_route(0), [0, 2, 3])
    detour = 2 * np.hypot(5.0, 5.0)
    assert route.expected_time(0) == pytest.approx(detour, abs=1e-6)
    # Trying the short corridor: 5 + 5 + (1 - p) / p * 10 = 50 s with p = 0.2.
    assert route.route_time([0, 1, 3]) == pytest.approx(10.0 + 0.8 / 0.2 * 10.0)
    # From node 1, in front of the blocker, going back round beats waiting.
    assert route.most_likely_route(1).tolist() == [1, 0, 2, 3]
    rm, p = corridors(0.9)
    route = RouteMDP(rm, 3, success=p, nominal_speed=1.0, failure_cost=10.0)
    route.solve(tol=1e-10)
    np.testing.assert_array_equal(route.most_likely_route(0), [0, 1, 3])
    assert route.expected_time(0) == pytest.approx(10.0 + 0.1 / 0.9 * 10.0, abs=1e-6)


def test_expected_time_matches_driving_the_env():
    rm, p = corridors(0.6)
    route = RouteMDP(rm, 3, success=p, nominal_speed=1.0, failure_cost=3.0)
    route.solve(tol=1e-10)
    env = RouteEnv(route, start=0)
    env.reset(seed=0)
    times = []
    for _ in range(4000):
        s, _ = env.reset()
        total, done = 0.0, False
        while not done:
            s, r, terminated, truncated, _ = env.step(int(route.policy[s]))
            total -= r
            done = terminated or truncated
        times.append(total)
    times = np.array(times)
    sem = times.std() / np.sqrt(len(times))
    assert abs(times.mean() - route.expected_time(0)) < 4 * sem + 1e-9


def test_blocked_edges_and_unreachable_nodes():
    rm, p = corridors(0.0)                 # p = 0: the short corridor does not exist
    route = RouteMDP(rm, 3, success=p, nominal_speed=1.0)
    route.solve()
    np.testing.assert_array_equal(route.most_likely_route(0), [0, 2, 3])
    np.testing.assert_array_equal(route.shortest_route(0), [0, 2, 3])
    assert route.route_time([0, 1, 3]) == np.inf
    # A second component cannot reach the goal.
    nodes = np.array([[0, 0], [1, 0], [5, 5], [6, 5]], dtype=float)
    rm = Roadmap.from_graph(nodes, [(0, 1), (2, 3)])
    route = RouteMDP(rm, 0)
    route.solve()
    assert route.expected_time(2) == np.inf and len(route.most_likely_route(2)) == 0
    assert route.expected_time(1) == pytest.approx(1 / 0.22)


def test_actions_are_padded_to_the_max_degree_and_masked():
    rm = geometric_roadmap(n=80, seed=2)
    route = RouteMDP(rm, 0, success=0.9)
    degree = rm.degree()
    assert route.mdp.A == degree.max() == route.max_degree
    moves = route.action_mask.sum(axis=1)
    others = route.reachable & (np.arange(rm.n_nodes) != 0)
    np.testing.assert_array_equal(moves[others], degree[others])
    assert moves[0] == 1                                # the goal only stays
    # Every valid slot points at a real neighbour through the edge it names.
    u, k = np.nonzero(route.action_mask & others[:, None])
    e = route.neighbor_edge[u, k]
    v = route.neighbors[u, k]
    np.testing.assert_array_equal(np.sort(np.stack([u, v], 1), axis=1), rm.edges[e])


def test_hysteresis():
    assert not should_switch(105.0, 100.0, 0.1)
    assert should_switch(111.0, 100.0, 0.1)
    assert not should_switch(np.inf, np.inf, 0.1)
    assert should_switch(np.inf, 100.0, 0.1)


def test_route_chooser_follows_the_plan_until_an_edge_is_doubted():
    chooser = RouteChooser(margin=0.1)
    rm, p = corridors(0.2)
    mdp = RouteMDP(rm, 3, success=p, nominal_speed=1.0, failure_cost=10.0)
    mdp.solve()
    # Not doubted: the plan (Dijkstra) even though the MDP would detour.
    np.testing.assert_array_equal(chooser.update(mdp, 0, doubted=False), [0, 1, 3])
    assert chooser.mode == 'plan'
    np.testing.assert_array_equal(chooser.update(mdp, 0, doubted=True), [0, 2, 3])
    assert chooser.mode == 'roadmap' and chooser.switched[0] > chooser.switched[1]
    # A slightly better plan later is not worth switching back for (hysteresis) ...
    rm, p = corridors(0.5)
    mdp = RouteMDP(rm, 3, success=p, nominal_speed=1.0, failure_cost=3.0)
    mdp.solve()
    assert mdp.route_time([0, 1, 3]) < mdp.route_time([0, 2, 3])
    assert mdp.route_time([0, 2, 3]) < 1.1 * mdp.route_time([0, 1, 3])
    np.testing.assert_array_equal(chooser.update(mdp, 0, doubted=True), [0, 2, 3])
    # ... but the robot moves on along its route.
    np.testing.assert_array_equal(chooser.update(mdp, 2, doubted=True), [2, 3])
    chooser.reset()
    np.testing.assert_array_equal(chooser.update(mdp, 0, doubted=True), [0, 1, 3])
    assert chooser.mode == 'plan'


def test_bad_inputs():
    rm, _ = corridors(1.0)
    with pytest.raises(ValueError, match='goal'):
        RouteMDP(rm, 10)
    with pytest.raises(ValueError, match='success'):
        RouteMDP(rm, 3, success=1.5)
    with pytest.raises(ValueError, match='speed'):
        RouteMDP(rm, 3, nominal_speed=0.0)
