"""The decision layer without ROS: sightings, traversals, the chooser, solving, the route."""

import math

import numpy as np
import pytest

from mdp_planner.core.decider import Decider, DeciderSettings, Scan
from mdp_planner.core.occupancy import OccupancyGrid

# Start 0 and goal 3 on a straight corridor 0-1-2-3; a detour 0-4-5-3 about 19 % longer.
NODES = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [1.0, 0.8], [2.0, 0.8]])
EDGES = np.array([[0, 1], [1, 2], [2, 3], [0, 4], [4, 5], [3, 5]])
# The planner's smoothed plan: its interior point is not a roadmap node.
PLAN = np.array([[0.0, 0.0], [1.5, 0.0], [3.0, 0.0]])
DETOUR = np.array([[0.0, 0.0], [1.0, 0.8], [2.0, 0.8], [3.0, 0.0]])
N_BEAMS = 360
INC = 2 * math.pi / N_BEAMS
SCAN_PERIOD = 0.1   # [s]
START = (0.0, 0.0, 0.0)
# Three edges at the prior 0.95, each retried at blocked_cost = 10 s a failure.
RETRIES = 3 * 0.05 / 0.95 * 10.0


def blocker_scan(x=0.5, half_width=0.1):
    """Ranges seen from (0, 0) facing +x with a thin box across y in [-w, w] at ``x``."""
    angles = np.arange(N_BEAMS) * INC
    ranges = np.full(N_BEAMS, np.inf)
    ahead = np.cos(angles) > 0
    hit = ahead & (np.abs(x * np.tan(angles)) <= half_width)
    ranges[hit] = x / np.cos(angles[hit])
    return ranges


def far_scan():
    """One return 0.2 m ahead, nothing else: a legal scan that shows no edge blocked."""
    ranges = np.full(N_BEAMS, np.inf)
    ranges[0] = 0.2
    return ranges


def scan(ranges, pose=START, angle_max=INC * (N_BEAMS - 1)):
    """A LaserScan's fields, placed at ``pose``."""
    pose = None if pose is None else np.array(pose, dtype=np.float64)
    return Scan(pose, np.asarray(ranges, dtype=np.float64), 0.0, INC, 0.12, 3.5, angle_max)


class Run:
    """A decider on the corridor world, stepped at the scan rate on a clock of its own."""

    def __init__(self, **settings):
        self.decider = Decider(DeciderSettings(**settings))
        self.now = 0.0
        self.last = self.step(roadmap=(NODES, EDGES), plan=PLAN, pose=START)

    def step(self, **inputs):
        self.now += SCAN_PERIOD
        self.last = self.decider.step(self.now, **inputs)
        return self.last

    def scans(self, ranges, n, pose=START):
        """``n`` scans, one a step; returns the last decision that had a route."""
        route = None
        for _ in range(n):
            out = self.step(scans=[scan(ranges, pose)])
            route = out.route if out.route is not None else route
        return route

    @property
    def status(self):
        return self.last.status


E01 = 0   # the edges in the decider's roadmap are sorted: (0, 1) comes first


def test_the_route_follows_the_plan_with_every_edge_open():
    run = Run()
    out = run.last
    np.testing.assert_allclose(out.route, PLAN, atol=1e-12)
    status = out.status
    assert status['current_node'] == 0 and status['goal_node'] == 3
    assert status['following'] == 'plan' and status['next_edge'] == [0, 1]
    assert status['route_nodes'] == [0, 1, 2, 3]
    assert status['blocked_edges'] == [] and status['blocked_beliefs'] == []
    assert status['solver'] == 'value_iteration' and status['iterations'] >= 1
    assert status['solve_time'] > 0.0 and status['rejected_scans'] == 0
    straight = 3.0 / 0.22 + RETRIES
    assert status['expected_time_to_goal'] == pytest.approx(straight, rel=1e-9)
    assert status['mdp_expected_time'] == pytest.approx(straight, abs=1e-6 + 1e-12)
    # Nothing new: no route to publish, the status is still there.
    out = run.step(pose=START)
    assert out.route is None and out.status == status
    # Along the plan the route starts at the robot and keeps the rest of the plan.
    out = run.step(pose=(0.7, 0.02, 0.0))
    np.testing.assert_allclose(out.route, [[0.7, 0.02], PLAN[1], PLAN[2]], atol=1e-12)


@pytest.mark.parametrize('solver', ['value_iteration', 'policy_iteration', 'q_learning'])
def test_a_blocked_edge_turns_the_route_onto_the_detour(solver):
    run = Run(scan_evidence=2.0, solver=solver, q_learning_steps=5000)
    route = run.scans(blocker_scan(), 10)
    np.testing.assert_allclose(route, DETOUR, atol=1e-12)
    status = run.status
    assert status['following'] == 'roadmap' and status['route_nodes'] == [0, 4, 5, 3]
    assert status['next_edge'] == [0, 4] and [0, 1] in status['blocked_edges']
    assert status['solver'] == solver and status['iterations'] >= 1
    assert status['expected_time_to_goal'] == pytest.approx(
        (2 * math.hypot(1.0, 0.8) + 1.0) / 0.22 + RETRIES, rel=1e-6)
    mean = run.decider.beliefs.mean
    assert mean[E01] < 0.5 and np.all(mean[1:] == pytest.approx(0.95))
    # On the way to node 4 the route starts at the robot and heads for node 4.
    out = run.step(pose=(0.7, 0.56, 0.6))
    np.testing.assert_allclose(out.route, [[0.7, 0.56], NODES[4], NODES[5], NODES[3]])
    assert out.status['current_node'] == 4


def test_twenty_scans_are_one_sighting_and_leaving_makes_it_lasting():
    run = Run()
    d = run.decider
    beta0 = d.beliefs.beta0[E01]
    run.scans(blocker_scan(), 20)
    b = d.beliefs
    assert b.sighting[E01] and b.current[E01] >= 10.0
    assert b.beta[E01] == pytest.approx(beta0 + 1.0, abs=1e-3)      # one failed approach
    assert b.mean[E01] < 0.5 < b.rate[E01]
    np.testing.assert_allclose(np.delete(b.mean, E01), 0.95)
    assert run.status['following'] == 'roadmap'
    assert d.route_mdp.n_states == len(NODES)
    # Out of scan range of the edge (3.5 m + 0.12 m): the next scan ends the sighting.
    run.step(pose=(5.0, 0.0, 0.0))
    assert b.sighting[E01]
    run.scans(far_scan(), 1, pose=(5.0, 0.0, 0.0))
    assert not b.sighting[E01] and b.persistent[E01] and b.current[E01] == 0.0
    assert b.beta[E01] == pytest.approx(beta0 + 1.0, abs=1e-3)
    assert b.mean[E01] == pytest.approx(9.5 / 11.0, abs=1e-3)
    # The route MDP now plans a failure there as lasting the visit: extra states.
    assert d.route_mdp.persistent[E01] and d.route_mdp.n_states > len(NODES)
    # Back in front of it, seen shut again: a second failed approach.
    run.step(pose=START)
    run.scans(blocker_scan(), 20)
    assert b.sighting[E01] and b.current[E01] >= 10.0
    # (the first failure has decayed for a few seconds of a 3600 s half-life)
    assert b.beta[E01] == pytest.approx(beta0 + 2.0, abs=5e-3)
    assert run.status['following'] == 'roadmap' and [0, 1] in run.status['blocked_edges']


def test_driving_an_edge_raises_its_belief_and_ends_its_sighting():
    run = Run()
    d = run.decider
    assert d.reached_node == 0
    run.scans(blocker_scan(), 3)
    assert d.beliefs.sighting[E01]
    run.step(pose=(1.0, 0.05, 0.0))
    assert d.reached_node == 1 and run.status['current_node'] == 1
    b = d.beliefs
    assert b.alpha[E01] == pytest.approx(b.alpha0[E01] + 1.0, abs=1e-3)
    # Whatever blocked it went away while the robot was there: not a lasting blockage.
    assert not b.sighting[E01] and not b.persistent[E01]
    assert b.mean[E01] > b.rate[E01] - 1e-12 and b.current[E01] == 0.0


def test_switch_margin_holds_the_plan_until_the_detour_is_that_much_faster():
    run = Run(scan_evidence=2.0, switch_margin=10.0)
    d = run.decider
    run.scans(blocker_scan(), 20)
    assert run.status['blocked_edges'] == [[0, 1]] and run.status['following'] == 'plan'
    # A settings change re-solves, so the MDP holds every scan's evidence (small belief
    # moves alone wait for resolve_belief_change).
    run.step(settings=DeciderSettings(scan_evidence=2.0, switch_margin=9.0))
    assert d.chooser.margin == 9.0 and run.status['following'] == 'plan'
    mdp = d.route_mdp
    ratio = mdp.route_time([0, 1, 2, 3]) / mdp.route_time([0, 4, 5, 3])
    assert 1.5 < ratio < 10.0
    assert run.status['expected_time_to_goal'] == pytest.approx(mdp.route_time([0, 1, 2, 3]))
    # Just above the ratio the plan stays, just below it the detour is taken.
    high = DeciderSettings(scan_evidence=2.0, switch_margin=ratio - 1.0 + 0.05)
    run.step(settings=high)
    assert d.chooser.margin == high.switch_margin and run.status['following'] == 'plan'
    low = DeciderSettings(scan_evidence=2.0, switch_margin=ratio - 1.0 - 0.05)
    out = run.step(settings=low)
    assert out.status['following'] == 'roadmap' and out.status['route_nodes'] == [0, 4, 5, 3]
    np.testing.assert_allclose(out.route, NODES[[0, 4, 5, 3]], atol=1e-12)


def test_a_fresh_plan_across_a_doubted_edge_takes_the_faster_route_at_once():
    run = Run(scan_evidence=2.0, switch_margin=10.0)
    run.scans(blocker_scan(), 20)
    assert run.status['following'] == 'plan'          # held by the hysteresis
    # A new plan has no route yet to flip-flop from: the margin does not apply.
    out = run.step(plan=PLAN)
    assert out.status['following'] == 'roadmap' and out.status['route_nodes'] == [0, 4, 5, 3]
    np.testing.assert_allclose(out.route, DETOUR, atol=1e-12)
    # With every edge open a fresh plan is simply followed.
    run = Run(switch_margin=10.0)
    out = run.step(plan=PLAN)
    assert out.status['following'] == 'plan'
    np.testing.assert_allclose(out.route, PLAN, atol=1e-12)


def test_q_learning_relearns_when_the_mdp_states_change():
    run = Run(solver='q_learning', q_learning_steps=2000)
    d, b = run.decider, run.decider.beliefs
    agent = d.agent
    assert agent is not None and agent.q_table.shape == d.route_mdp.action_mask.shape
    # Same states: the table learns on.
    q = agent.q_table.copy()
    run.step(settings=DeciderSettings(solver='q_learning', q_learning_steps=2001))
    # Whole batches of q_learning_envs robots: 8 x 256 transitions.
    assert d.agent is agent and agent.num_timesteps == 2048
    assert not np.array_equal(agent.q_table, q)
    # Edge 0-1 lasting: two 'just found blocked' states, a new table.
    b.see_blocked([E01], 1.0, run.now)
    b.end_sighting([E01])
    run.step(pose=START)
    assert d.route_mdp.n_states == len(NODES) + 2
    assert d.agent is not agent and d.agent.q_table.shape == d.route_mdp.action_mask.shape
    agent, layout = d.agent, d.route_mdp.state_node.copy()
    # Edge 1-2 lasting instead (0-1 in view again): as many states, other ones.
    e12 = d.edge_index(1, 2)
    b.see_blocked([E01, e12], 1.0, run.now)
    b.end_sighting([e12])
    run.step(pose=START)
    assert d.route_mdp.n_states == len(NODES) + 2
    assert not np.array_equal(d.route_mdp.state_node, layout)
    assert d.agent is not agent


def test_an_empty_plan_empties_the_route_until_a_new_plan():
    run = Run()
    out = run.step(plan=np.zeros((0, 2)), pose=START)
    assert out.stopped and out.route.shape == (0, 2)
    assert out.status == {'goal_node': None, 'following': 'none',
                          'reason': 'empty plan: route stopped'}
    out = run.step(pose=(0.1, 0.0, 0.0), scans=[scan(blocker_scan())])
    assert out.route is None and out.status is None and not out.stopped
    out = run.step(plan=PLAN)
    assert not out.stopped and len(out.route) == len(PLAN)
    # Without a roadmap an empty plan still stops the route.
    out = Decider().step(0.0, plan=np.zeros((0, 2)))
    assert out.stopped and out.route.shape == (0, 2)


def test_garbage_scans_are_counted_and_ignored():
    run = Run()
    d = run.decider
    garbage = [np.full(N_BEAMS, np.nan), blocker_scan()[:200], np.full(N_BEAMS, -np.inf)]
    out = run.step(scans=[scan(r) for r in garbage * 3])
    assert len(out.rejected) == 9 and d.rejected_scans == 9
    # A blocker scan whose angle fields disagree with its length is garbage too.
    out = run.step(scans=[scan(blocker_scan(), angle_max=math.pi)])
    assert out.rejected == [d.last_scan_problem] and out.status['rejected_scans'] == 10
    np.testing.assert_allclose(d.beliefs.mean, 0.95)
    np.testing.assert_allclose(out.status['route_nodes'], [0, 1, 2, 3])
    # Legal scans with a few inf / NaN beams and nothing near an edge change nothing.
    ranges = np.full(N_BEAMS, 3.3)                   # 0.3 m beyond the farthest node
    ranges[::3], ranges[1::7] = np.inf, np.nan
    out = run.step(scans=[scan(ranges)])
    assert out.rejected == [] and d.rejected_scans == 10
    np.testing.assert_allclose(d.beliefs.mean, 0.95)
    # Garbage is counted before there is a roadmap; a scan without a pose is not placed.
    fresh = Decider()
    assert fresh.step(0.0, scans=[scan(garbage[0])]).rejected and fresh.rejected_scans == 1
    out = run.step(scans=[scan(blocker_scan(), pose=None)] * 20)
    assert out.rejected == [] and np.allclose(d.beliefs.mean, 0.95)


def border_scan():
    """From (0, 0) facing +x: returns on the line y = -0.1 (the map's lower border)."""
    angles = np.arange(N_BEAMS) * INC
    ranges = np.full(N_BEAMS, np.inf)
    down = (np.sin(angles) < -0.09) & (np.cos(angles) > 0.09)
    ranges[down] = 0.1 / -np.sin(angles[down])
    return ranges


def test_returns_on_the_map_walls_are_not_blockers():
    # A free map whose lower border runs 0.1 m below the corridor.
    grid = OccupancyGrid(np.zeros((28, 80), dtype=np.int8), 0.05, (-0.5, -0.1, 0.0))
    run = Run()
    d = run.decider
    run.step(grid=grid)
    assert d.mapped is not None
    run.scans(border_scan(), 15)
    np.testing.assert_allclose(d.beliefs.mean, 0.95)
    assert run.status['following'] == 'plan'
    # A real blocker on the corridor is still seen (its returns off the border count).
    run.scans(np.minimum(border_scan(), blocker_scan()), 20)
    assert d.beliefs.mean[E01] < 0.5 and run.status['following'] == 'roadmap'


def test_belief_settings_rebuild_the_beliefs_and_others_keep_them():
    run = Run()
    d = run.decider
    run.scans(blocker_scan(), 5)
    assert d.beliefs.mean[E01] < 0.95
    run.step(settings=DeciderSettings(blocked_belief=0.9))
    assert d.beliefs.mean[E01] < 0.95                  # evidence kept
    assert run.status['blocked_edges'] == [[0, 1]]
    run.step(settings=DeciderSettings(blocked_belief=0.9, prior_success=0.9))
    np.testing.assert_allclose(d.beliefs.mean, 0.9)   # rebuilt from the new prior


def test_settings_from_a_parameter_dict_ignore_other_names():
    s = DeciderSettings.from_dict({'frame_id': 'map', 'solver': 'policy_iteration',
                                   'q_learning_rate': 0.5})
    assert s.solver == 'policy_iteration' and s.q_learning_rate == 0.5
    assert s.belief_half_life == DeciderSettings().belief_half_life


def test_a_scan_of_inf_alone_is_open_space_not_garbage():
    # REP 117: +inf is "no return within range", what a lidar sees in open space.
    run = Run()
    d = run.decider
    run.scans(blocker_scan(), 3)
    assert d.beliefs.sighting[E01]
    out = run.step(scans=[scan(np.full(N_BEAMS, np.inf))] * 3)
    assert out.rejected == [] and d.rejected_scans == 0
    # Placed and observed: from out of range of edge 0-1 it ends the sighting.
    out = run.step(pose=(5.0, 0.0, 0.0), scans=[scan(np.full(N_BEAMS, np.inf), (5.0, 0.0, 0.0))])
    assert out.rejected == [] and not d.beliefs.sighting[E01] and d.beliefs.persistent[E01]


@pytest.mark.parametrize('bad', ['inf', 'nan', 'far', 'edge'])
def test_a_bad_roadmap_is_ignored_whole(bad):
    run = Run()
    d = run.decider
    roadmap, tree, beliefs = d.roadmap, d.tree, d.beliefs
    nodes, edges = NODES.copy(), EDGES.copy()
    if bad == 'edge':
        edges[2, 1] = 99                         # not a node
    else:
        nodes[2, 0] = {'inf': np.inf, 'nan': np.nan, 'far': 1e308}[bad]
    nodes = np.vstack([nodes, [[9.0, 9.0]]])     # would change the node count
    out = run.step(roadmap=(nodes, edges), pose=(0.7, 0.02, 0.0))
    assert [what for what, _ in out.ignored] == ['roadmap']
    assert 'keeping the roadmap in use' in out.ignored[0][1]
    # Nothing of it was applied: roadmap, tree and beliefs are the ones in use.
    assert d.roadmap is roadmap and d.tree is tree and d.beliefs is beliefs
    assert d.tree.n == d.roadmap.n_nodes == len(NODES)
    assert out.status['route_nodes'] == [1, 2, 3] and out.notes == []


def test_a_roadmap_without_nodes_is_no_roadmap_with_one_note():
    run = Run()
    d = run.decider
    out = run.step(roadmap=(np.zeros((0, 2)), np.zeros((0, 2), np.int64)))
    assert out.notes == [('warning', 'roadmap without edges (0 nodes): no route decisions '
                                     'until a roadmap with edges arrives')]
    assert d.roadmap is None and d.tree is None and out.status is None
    # Steps go on quietly (once a worker logged an AttributeError on every one).
    for k in range(20):
        out = run.step(pose=(0.1 * k, 0.0, 0.0), scans=[scan(blocker_scan())],
                       plan=PLAN if k == 5 else None)
        assert out.notes == [] and out.ignored == [] and out.status is None
    # A roadmap brings the decisions back, for the plan already held.
    out = run.step(roadmap=(NODES, EDGES), pose=START)
    assert out.status['route_nodes'] == [0, 1, 2, 3] and out.status['goal_node'] == 3
    # Nodes but no edges: no roadmap either.
    out = run.step(roadmap=(NODES, np.zeros((0, 2), np.int64)), pose=START)
    assert out.notes[0][1].startswith('roadmap without edges (6 nodes)')
    assert d.roadmap is None and out.status is None


@pytest.mark.parametrize('pose', [(1e308, 1e308, 0.0), (np.nan, 0.0, 0.0),
                                  (0.0, 0.0, np.inf), (2e7, 0.0, 0.0)])
def test_a_pose_out_of_range_is_ignored_and_the_last_good_one_kept(pose):
    run = Run()
    run.step(pose=(0.7, 0.02, 0.0))
    out = run.step(pose=pose, scans=[scan(blocker_scan(), pose)])
    assert [what for what, _ in out.ignored] == ['pose'] and out.rejected == []
    np.testing.assert_allclose(run.decider.pose, (0.7, 0.02, 0.0))
    assert run.status['current_node'] == 1
    np.testing.assert_allclose(run.decider.beliefs.mean, 0.95)    # the scan was not placed


def test_a_plan_out_of_range_is_ignored_and_the_plan_kept():
    run = Run()
    for bad in (PLAN + 1e308, np.where(PLAN == 1.5, np.nan, PLAN)):
        out = run.step(plan=bad, pose=START)
        assert [what for what, _ in out.ignored] == ['plan']
        np.testing.assert_allclose(run.decider.plan, PLAN)
        assert out.status['goal_node'] == 3 and out.route is None


DETOUR_NODES, PLAN_NODES = [0, 4, 5, 3], [0, 1, 2, 3]


@pytest.mark.parametrize('edge, weight, lasting, warm', [
    ((1, 2), 5.0, False, DETOUR_NODES), ((1, 2), 5.0, True, DETOUR_NODES),
    ((2, 3), 20.0, False, DETOUR_NODES), ((2, 3), 2.0, True, PLAN_NODES)])
def test_q_learning_picks_the_route_value_iteration_picks(edge, weight, lasting, warm):
    # An edge doubted one or two hops ahead: from node 0 the detour 0-4-5-3 is the better
    # way. The warm start, the retry model's values on these beliefs, knows it unless a
    # failure lasts: 2-3 lasting sends a robot that fails there round from node 2, which
    # the retry model (try again at once, 10 s) underrates; learning finds the detour.
    def decide(**settings):
        d = Decider(DeciderSettings(**settings))
        d.step(0.0, roadmap=(NODES, EDGES), plan=PLAN, pose=START)
        e = d.edge_index(*edge)
        d.beliefs.see_blocked([e], weight, 0.1)
        if lasting:
            d.beliefs.end_sighting([e])      # it outlasted a visit: a failure means going round
        return d, d.step(0.2, pose=START).status

    _, vi = decide()
    d, ql = decide(solver='q_learning')
    assert vi['route_nodes'] == DETOUR_NODES and ql['route_nodes'] == vi['route_nodes']
    assert ql['expected_time_to_goal'] == pytest.approx(vi['expected_time_to_goal'], rel=1e-9)
    assert ql['solver'] == 'q_learning' and ql['iterations'] == d.agent.num_timesteps
    # The values acted on are the learned table's, near value iteration's.
    mdp = d.route_mdp
    q = np.where(mdp.action_mask, d.agent.q_table, -np.inf)
    np.testing.assert_array_equal(mdp.V, q.max(axis=1)[:len(NODES)])
    assert ql['mdp_expected_time'] == pytest.approx(vi['mdp_expected_time'], rel=0.01)
    _, untrained = decide(solver='q_learning', q_learning_steps=1)
    assert untrained['route_nodes'] == warm
