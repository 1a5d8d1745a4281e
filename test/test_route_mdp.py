"""RouteMDP: Dijkstra exactly when every edge is open, detours when one is not."""

import networkx as nx
import numpy as np
import pytest
from scipy.spatial import cKDTree

from mdp_planner.core.mdp import q_from_v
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


def short_edge(rm):
    return int(np.flatnonzero((rm.edges == [1, 3]).all(axis=1))[0])


def test_persistent_failures_charge_the_detour_not_a_retry():
    rm, p = corridors(0.75)
    long_ = 2 * np.hypot(5.0, 5.0)
    retry = RouteMDP(rm, 3, success=p, nominal_speed=1.0, failure_cost=10.0)
    retry.solve(tol=1e-10)
    assert retry.n_states == rm.n_nodes
    # Retrying at once: 5 + 5 + 0.25 / 0.75 * 10 = 13.3 s beats the 14.1 s detour.
    np.testing.assert_array_equal(retry.most_likely_route(0), [0, 1, 3])
    persistent = np.zeros(rm.n_edges)
    persistent[short_edge(rm)] = 1.0
    route = RouteMDP(rm, 3, success=p, nominal_speed=1.0, failure_cost=10.0,
                     persistent=persistent)
    sol = route.solve(tol=1e-10)
    assert sol.converged
    # One extra state per direction the edge can fail in: from 1 toward the goal only
    # (the goal has no actions).
    assert route.n_states == rm.n_nodes + 1
    assert route.state_node[-1] == 1 and route.neighbors[1, route.blocked_slot[-1]] == 3
    # Found shut at node 1, the robot goes back and round: 5 + 14.1 s, plus the 10 s lost.
    after = 5.0 + long_
    at_1 = 0.75 * 5.0 + 0.25 * (10.0 + after)
    assert route.expected_time(1) == pytest.approx(at_1, abs=1e-8)
    assert -route.state_V[-1] == pytest.approx(after, abs=1e-8)
    # From the start the short corridor is now worth 5 + 11.0 = 16.0 s: the detour wins.
    np.testing.assert_array_equal(route.most_likely_route(0), [0, 2, 3])
    assert route.expected_time(0) == pytest.approx(long_, abs=1e-8)
    assert route.route_time([0, 1, 3]) == pytest.approx(5.0 + at_1, abs=1e-8)
    assert route.route_time([0, 2, 3]) == pytest.approx(long_, abs=1e-12)
    pi = route.solve('policy_iteration')
    assert pi.converged and route.expected_time(0) == pytest.approx(long_, abs=1e-8)


def test_persistent_failures_policy_iteration_and_the_env_agree():
    rm = geometric_roadmap(n=120, seed=4)
    rng = np.random.default_rng(4)
    p = rng.uniform(0.3, 1.0, rm.n_edges)
    w = np.where(rng.random(rm.n_edges) < 0.3, rng.uniform(0.5, 1.0, rm.n_edges), 0.0)
    route = RouteMDP(rm, 7, success=p, failure_cost=4.0, persistent=w)
    assert route.n_states > rm.n_nodes
    vi = route.solve('value_iteration', tol=1e-9)
    V_vi = route.state_V.copy()
    pi = route.solve('policy_iteration')
    ok = route.state_reachable
    assert vi.converged and pi.converged
    np.testing.assert_allclose(V_vi[ok], route.state_V[ok], atol=1e-6)
    # The route the policy most likely drives costs what the MDP says it does.
    start = int(np.flatnonzero(route.reachable)[5])
    assert route.route_time(route.most_likely_route(start)) == pytest.approx(
        route.expected_time(start), rel=1e-9)
    # Persistent failures only add time: above the model that retries at once.
    retry = RouteMDP(rm, 7, success=p, failure_cost=4.0)
    retry.solve(tol=1e-9)
    reach = route.reachable
    assert np.all(route.expected_time()[reach] >= retry.expected_time()[reach] - 1e-6)
    assert np.any(route.expected_time()[reach] > retry.expected_time()[reach] + 1e-3)


def test_env_with_persistent_failures_matches_the_expected_time():
    rm, p = corridors(0.75)
    persistent = np.zeros(rm.n_edges)
    persistent[short_edge(rm)] = 0.5            # half the failures last the visit
    route = RouteMDP(rm, 3, success=p, nominal_speed=1.0, failure_cost=3.0,
                     persistent=persistent)
    route.solve(tol=1e-10)
    env = RouteEnv(route, start=1)
    assert env.observation_space.n == route.n_states == rm.n_nodes + 1
    env.reset(seed=0)
    times, extra = [], 0
    for _ in range(4000):
        s, _ = env.reset()
        total, done = 0.0, False
        while not done:
            s, r, terminated, truncated, _ = env.step(int(route.state_policy[s]))
            extra += s >= rm.n_nodes
            total -= r
            done = terminated or truncated
        times.append(total)
    times = np.array(times)
    sem = times.std() / np.sqrt(len(times))
    assert extra > 0
    assert abs(times.mean() - route.expected_time(1)) < 4 * sem + 1e-9


def test_a_dead_end_keeps_the_retry_after_a_persistent_failure():
    nodes = np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
    rm = Roadmap.from_graph(nodes, [(0, 1), (1, 2)])
    route = RouteMDP(rm, 2, success=0.5, nominal_speed=1.0, failure_cost=1.0,
                     persistent=[1.0, 0.0])
    route.solve(tol=1e-10)
    # Node 0 has one edge: found shut there, the robot can only wait for it.
    extra0 = route.extra_state[0, 0]
    assert extra0 >= rm.n_nodes and route.action_mask[extra0].sum() == 1
    # Each hop: 2 s on success, 1 s per failed try, two tries on average.
    assert route.expected_time(0) == pytest.approx(2 * (0.5 * 2 + 0.5 * 1) / 0.5, abs=1e-8)
    # Where there is another way, a persistent failure rules out the retry: from node 1,
    # edge 1-2 found shut means back to 0 and a try at 0-1 again, a dance that costs.
    both = RouteMDP(rm, 2, success=0.5, nominal_speed=1.0, failure_cost=1.0,
                    persistent=1.0)
    both.solve(tol=1e-10)
    assert not both.action_mask[both.extra_state[1, 1], 1]
    assert both.expected_time(0) > route.expected_time(0) + 1.0
    with pytest.raises(ValueError, match='persistent'):
        RouteMDP(rm, 2, persistent=1.5)


def test_a_new_plan_crossing_a_doubted_edge_takes_the_faster_route_outright():
    rm, p = corridors(0.38)
    mdp = RouteMDP(rm, 3, success=p, nominal_speed=1.0, failure_cost=3.0)
    mdp.solve(tol=1e-10)
    plan, detour = mdp.route_time([0, 1, 3]), mdp.route_time([0, 2, 3])
    assert detour < plan < 1.1 * detour                 # inside the switch margin
    doubted = np.zeros(rm.n_edges, dtype=bool)
    doubted[short_edge(rm)] = True
    chooser = RouteChooser(margin=0.1)
    np.testing.assert_array_equal(chooser.update(mdp, 0, doubted=doubted), [0, 2, 3])
    assert chooser.mode == 'roadmap'
    # Once the plan is being followed, the margin holds it.
    chooser.reset()
    chooser.update(mdp, 0, doubted=np.zeros(rm.n_edges, dtype=bool))
    np.testing.assert_array_equal(chooser.update(mdp, 0, doubted=doubted), [0, 1, 3])
    assert chooser.mode == 'plan'
    # A doubted edge off the plan's route leaves the margin in place from the start.
    elsewhere = np.zeros(rm.n_edges, dtype=bool)
    elsewhere[(rm.edges == [0, 2]).all(axis=1)] = True
    chooser.reset()
    np.testing.assert_array_equal(chooser.update(mdp, 0, doubted=elsewhere), [0, 1, 3])


def test_retry_q_is_the_exact_q_when_no_failure_lasts():
    rm = geometric_roadmap(n=120, seed=2)
    rng = np.random.default_rng(2)
    p = rng.uniform(0.3, 1.0, rm.n_edges)
    route = RouteMDP(rm, 7, success=p, failure_cost=4.0)
    route.solve(tol=1e-10)
    q = route.retry_q(p)
    q_star = np.where(route.action_mask, q_from_v(route.mdp, route.state_V), -np.inf)
    ok = route.reachable
    np.testing.assert_allclose(q[ok], q_star[ok], atol=1e-6)
    # With persistent failures its rows go to the extra states, from their nodes.
    lasting = RouteMDP(rm, 7, success=p, failure_cost=4.0, persistent=0.5)
    q = lasting.retry_q(p)
    assert q.shape == lasting.action_mask.shape
    extra = lasting.state_node[rm.n_nodes:]
    mask = lasting.action_mask[rm.n_nodes:]
    np.testing.assert_array_equal(q[rm.n_nodes:][mask], route.retry_q(p)[extra][mask])


def test_a_batch_of_env_steps_matches_step():
    rm = geometric_roadmap(n=60, seed=3)
    route = RouteMDP(rm, 0, success=0.6, failure_cost=3.0, persistent=0.5)
    env = RouteEnv(route, start=5)
    rng = np.random.default_rng(0)
    s = env.reset_batch(4000, rng)
    assert (s == 5).all()
    a = np.argmax(route.action_mask[s], axis=1)
    nxt, reward, terminated = env.step_batch(s, a, rng)
    v, e = route.neighbors[5, a[0]], route.neighbor_edge[5, a[0]]
    through = nxt == v
    lasting = nxt == route.extra_state[5, a[0]]
    assert (through | lasting | (nxt == 5)).all()
    # Through with p, a failure that lasts with (1 - p) w, a retry otherwise.
    assert through.mean() == pytest.approx(0.6, abs=0.03)
    assert lasting.mean() == pytest.approx(0.2, abs=0.03)
    np.testing.assert_allclose(reward[through], -route.edge_time[e])
    np.testing.assert_allclose(reward[~through], -3.0)
    assert (terminated == (nxt == 0)).all()
    # One robot through step(): the same dynamics.
    env.reset(seed=1)
    state, r, term, trunc, _ = env.step(a[0])
    assert state in (v, 5, route.extra_state[5, a[0]]) and r in (-route.edge_time[e], -3.0)
