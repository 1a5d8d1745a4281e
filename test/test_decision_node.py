"""decision_node spun for real: follows the plan, detours round a blocked edge, bad input."""

import json
import math
import time

import numpy as np
import pytest
from conftest import spin_until, wait_for_subscribers
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry, Path
from rclpy.parameter import Parameter
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String
from test_decider import EDGES, INC, N_BEAMS, NODES, PLAN, blocker_scan, border_scan
from test_frames import pose_message
from visualization_msgs.msg import MarkerArray

from mdp_planner.nodes.conversions import msg_to_points, path_to_msg, roadmap_to_markers
from mdp_planner.nodes.decision_node import MARKER_PERIOD, MARKER_TOLERANCE
from mdp_planner.nodes.qos import LATCHED, RELIABLE, SENSOR


class Harness:
    """A stand-in for map_node, planner_node and sim_node, plus inboxes for the outputs."""

    def __init__(self, executor):
        import rclpy
        self.executor = executor
        self.node = rclpy.create_node('decision_tester')
        executor.add_node(self.node)
        n = self.node
        self.roadmap_pub = n.create_publisher(MarkerArray, 'roadmap', LATCHED)
        self.plan_pub = n.create_publisher(Path, 'plan', LATCHED)
        self.odom_pub = n.create_publisher(Odometry, 'odom', RELIABLE)
        self.amcl_pub = n.create_publisher(PoseWithCovarianceStamped, 'amcl_pose', LATCHED)
        self.scan_pub = n.create_publisher(LaserScan, 'scan', SENSOR)
        self.routes, self.status, self.beliefs = [], [], []
        n.create_subscription(Path, 'route', self.routes.append, RELIABLE)
        n.create_subscription(MarkerArray, 'edge_beliefs', self.beliefs.append, LATCHED)
        n.create_subscription(String, 'decision_status',
                              lambda m: self.status.append(json.loads(m.data)), RELIABLE)

    def stamp(self):
        return self.node.get_clock().now().to_msg()

    def publish_world(self, plan=PLAN):
        self.roadmap_pub.publish(roadmap_to_markers(NODES, EDGES, 'map', self.stamp()))
        self.plan_pub.publish(path_to_msg(plan, 'map', self.stamp()))

    def publish_odom(self, x=0.0, y=0.0, yaw=0.0):
        """The robot at (x, y, yaw) in the map: amcl_pose, then odometry of the same stamp.

        The first time, the fix is waited for: the node takes the pose on each odometry.
        """
        stamp = self.stamp()
        if all(math.isfinite(v) and abs(v) < 1e6 for v in (x, y, yaw)):
            self.amcl_pub.publish(pose_message(PoseWithCovarianceStamped, 'map', x, y, yaw,
                                               stamp))
            if self.decision.localization.pose() is None:
                assert self.spin_until(lambda: self.decision.localization.pose() is not None)
        self.odom_pub.publish(pose_message(Odometry, 'odom', x, y, yaw, stamp))

    def publish_scan(self, ranges, angle_max=INC * (N_BEAMS - 1)):
        msg = LaserScan()
        msg.header.frame_id = 'base_scan'
        msg.header.stamp = self.stamp()
        msg.angle_min, msg.angle_max, msg.angle_increment = 0.0, float(angle_max), INC
        msg.range_min, msg.range_max = 0.12, 3.5
        msg.ranges = [float(r) for r in ranges]
        self.scan_pub.publish(msg)

    def spin_until(self, predicate, timeout=10.0):
        return spin_until(self.executor, predicate, timeout)


def start_world(executor, **params):
    """A decision_node with ``params``, the roadmap and plan published, inputs connected."""
    from mdp_planner.nodes.decision_node import DecisionNode
    params = dict(pose_source='topic', **params)  # the map pose from amcl_pose, distro or not
    node = DecisionNode(parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    executor.add_node(node)
    h = Harness(executor)
    h.decision = node
    h.publish_world()
    assert wait_for_subscribers(executor, h.odom_pub)
    assert wait_for_subscribers(executor, h.amcl_pub)
    assert wait_for_subscribers(executor, h.scan_pub)
    return h


@pytest.fixture(params=['value_iteration'])
def world(executor, request):
    return start_world(executor, scan_evidence=2.0, solver=request.param,
                       q_learning_steps=5000)


def route_points(h):
    return msg_to_points(h.routes[-1]) if h.routes else None


@pytest.mark.parametrize('world', ['value_iteration', 'policy_iteration', 'q_learning'],
                         indirect=True)
def test_route_follows_the_plan_then_detours_round_a_blocked_edge(world):
    h = world
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.routes and len(h.routes[-1].poses) == len(PLAN))
    np.testing.assert_allclose(route_points(h), PLAN, atol=1e-9)
    assert h.routes[-1].header.frame_id == 'map'
    assert h.spin_until(lambda: h.status and h.status[-1].get('next_edge') == [0, 1])
    assert h.status[-1]['blocked_edges'] == [] and h.status[-1]['following'] == 'plan'
    first = len(h.routes)

    detour = np.array([[0.0, 0.0], [1.0, 0.8], [2.0, 0.8], [3.0, 0.0]])

    def switched():
        pts = route_points(h)
        return len(h.routes) > first and pts.shape == detour.shape and \
            np.allclose(pts, detour)

    def named():
        return h.status and [0, 1] in h.status[-1]['blocked_edges']

    # The robot keeps seeing the box: every scan is more evidence against edge 0-1.
    for _ in range(100):
        h.publish_scan(blocker_scan())
        h.spin_until(lambda: False, timeout=0.05)
        if switched() and named():
            break
    assert h.spin_until(switched, timeout=5.0)
    assert h.spin_until(named, timeout=5.0)
    status = h.status[-1]
    assert status['following'] == 'roadmap'
    assert status['next_edge'] == [0, 4]
    assert status['route_nodes'] == [0, 4, 5, 3]
    assert status['solver'] == h.decision.params['solver'] and status['iterations'] >= 1
    # Three edges at the prior 0.95, each retried at 10 s a failure (blocked_cost).
    assert status['mdp_expected_time'] > 0.0
    assert status['expected_time_to_goal'] == pytest.approx(
        (2 * math.hypot(1.0, 0.8) + 1.0) / 0.22 + 3 * 0.05 / 0.95 * 10.0, rel=1e-6)
    # The obstacle is on edge 0-1 only; the detour's edges keep their prior.
    mean = h.decision.decider.beliefs.mean
    assert mean[0] < 0.5 and np.all(mean[1:] == pytest.approx(0.95))


def block_edge_0_1(h, scans):
    """Publish ``scans`` blocker scans at a sensor's pace."""
    for _ in range(scans):
        h.publish_scan(blocker_scan())
        h.spin_until(lambda: False, timeout=0.05)


STATUS_KEYS = {'current_node', 'goal_node', 'following', 'route_nodes', 'next_edge',
               'expected_time_to_goal', 'mdp_expected_time', 'blocked_edges',
               'blocked_beliefs', 'solver', 'iterations', 'solve_time', 'rejected_scans'}


def test_status_fields_with_every_edge_open(world):
    h = world
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.status and h.status[-1].get('next_edge') == [0, 1])
    status = h.status[-1]
    assert set(status) == STATUS_KEYS
    assert status['current_node'] == 0 and status['goal_node'] == 3
    assert status['route_nodes'] == [0, 1, 2, 3] and status['following'] == 'plan'
    assert status['blocked_edges'] == [] and status['blocked_beliefs'] == []
    assert status['solver'] == 'value_iteration' and status['iterations'] >= 1
    # Wall seconds of the last solve: a real measurement, not a placeholder.
    assert isinstance(status['solve_time'], float) and status['solve_time'] > 0.0
    assert math.isfinite(status['solve_time'])
    assert status['rejected_scans'] == 0
    # 3 m at 0.22 m/s, each edge at the prior 0.95 retried at blocked_cost = 10 s; the
    # MDP's own optimum is that very route, within value iteration's guaranteed tolerance.
    straight = 3.0 / 0.22 + 3 * 0.05 / 0.95 * 10.0
    assert status['expected_time_to_goal'] == pytest.approx(straight, rel=1e-9)
    tolerance = h.decision.params['tolerance']
    assert status['mdp_expected_time'] == pytest.approx(straight, abs=tolerance + 1e-12)


def edge_colours(msg):
    """{(u, v): (r, g)} from an edge_beliefs MarkerArray (one LINE_LIST, 2 points an edge)."""
    (marker,) = msg.markers
    assert marker.ns == 'edge_beliefs' and marker.type == marker.LINE_LIST
    assert len(marker.points) == len(marker.colors) == 2 * len(EDGES)
    index = {(float(x), float(y)): i for i, (x, y) in enumerate(NODES)}
    out = {}
    for k in range(0, len(marker.points), 2):
        a, b = marker.points[k], marker.points[k + 1]
        edge = tuple(sorted((index[(a.x, a.y)], index[(b.x, b.y)])))
        c0, c1 = marker.colors[k], marker.colors[k + 1]
        assert (c0.r, c0.g) == (c1.r, c1.g)           # both ends of an edge alike
        out[edge] = (c0.r, c0.g)
    return out


def test_edge_beliefs_mark_every_edge_and_redden_the_blocked_one(world):
    h = world
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.beliefs)
    colours = edge_colours(h.beliefs[-1])
    assert set(colours) == {tuple(e) for e in EDGES.tolist()}
    for r, g in colours.values():                       # every edge at the prior 0.95
        assert g == pytest.approx(0.95, abs=1e-6) and r == pytest.approx(0.05, abs=1e-6)
    block_edge_0_1(h, 10)

    def reddened():
        c = edge_colours(h.beliefs[-1])
        return c[(0, 1)][0] > c[(0, 1)][1]

    # Marker arrays are rate-limited (one a second): wait for the next one.
    assert h.spin_until(reddened, timeout=5.0)
    colours = edge_colours(h.beliefs[-1])
    belief = h.decision.decider.beliefs.mean[h.decision.decider.edge_index(0, 1)]
    assert colours[(0, 1)][1] == pytest.approx(belief, abs=MARKER_TOLERANCE + 1e-3)
    assert colours[(0, 1)][1] < 0.5
    for edge, (r, g) in colours.items():
        if edge != (0, 1):
            assert g == pytest.approx(0.95, abs=1e-3)
    assert h.spin_until(lambda: h.status[-1]['blocked_edges'] == [[0, 1]])
    # The sighting's scans fade (sighting_half_life 30 s) while the status is awaited.
    assert h.status[-1]['blocked_beliefs'] == [pytest.approx(belief, abs=0.01)]


def test_unchanged_beliefs_are_not_sent_again(world):
    # 80k points a message on warehouse: a latched listener already has the last one.
    h = world
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.beliefs)
    count = len(h.beliefs)
    end = time.monotonic() + 3.0 * MARKER_PERIOD
    while time.monotonic() < end:                       # the robot stands, nothing seen
        h.publish_odom(0.0, 0.0, 0.0)
        h.spin_until(lambda: False, timeout=0.1)
    assert len(h.beliefs) == count
    block_edge_0_1(h, 10)                               # a change is sent
    assert h.spin_until(lambda: len(h.beliefs) > count, timeout=5.0)


def test_a_switch_margin_set_at_run_time_takes_effect(world):
    # The hysteresis itself is test_decider's; here the parameter reaches the decider.
    h = world
    node = h.decision
    assert node.set_parameters([Parameter('switch_margin', value=10.0)])[0].successful
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.routes and len(h.routes[-1].poses) == len(PLAN))
    block_edge_0_1(h, 20)
    assert h.spin_until(lambda: h.status and h.status[-1]['blocked_edges'] == [[0, 1]])
    # Believed blocked, and the detour is faster, but not 10 times: the plan is kept.
    assert node.decider.settings.switch_margin == 10.0
    assert h.status[-1]['following'] == 'plan'
    np.testing.assert_allclose(route_points(h), PLAN, atol=1e-9)
    assert node.set_parameters([Parameter('switch_margin', value=0.0)])[0].successful
    assert h.spin_until(lambda: h.status[-1]['following'] == 'roadmap', timeout=5.0)
    assert h.status[-1]['route_nodes'] == [0, 4, 5, 3]
    assert h.spin_until(lambda: len(h.routes[-1].poses) == 4)
    np.testing.assert_allclose(route_points(h), NODES[[0, 4, 5, 3]], atol=1e-9)


def test_empty_plan_empties_the_route(world):
    h = world
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.routes and len(h.routes[-1].poses) == len(PLAN))
    # The 'none' status is sent once: hear the status stream before emptying the plan.
    assert h.spin_until(lambda: h.status)
    h.plan_pub.publish(path_to_msg(np.zeros((0, 2)), 'map', h.stamp()))
    assert h.spin_until(lambda: len(h.routes[-1].poses) == 0)
    assert h.spin_until(lambda: h.status[-1]['following'] == 'none')
    # A new plan brings the route back.
    h.plan_pub.publish(path_to_msg(PLAN, 'map', h.stamp()))
    assert h.spin_until(lambda: len(h.routes[-1].poses) == len(PLAN))


def test_garbage_scans_are_ignored_with_a_warning(world, capfd):
    h = world
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.routes and len(h.routes[-1].poses) == len(PLAN))
    garbage = [np.full(N_BEAMS, np.nan), blocker_scan()[:200], np.full(N_BEAMS, -np.inf)]
    # Scans are best effort with a short queue: publish at a sensor's pace.
    for _ in range(3):
        for ranges in garbage:
            h.publish_scan(ranges)
            h.spin_until(lambda: False, timeout=0.02)
    # A blocker scan whose angle fields disagree with its length is garbage too.
    h.publish_scan(blocker_scan(), angle_max=math.pi)
    assert h.spin_until(lambda: h.status and h.status[-1]['rejected_scans'] >= 10)
    h.spin_until(lambda: False, timeout=0.5)
    np.testing.assert_allclose(h.decision.decider.beliefs.mean, 0.95)
    np.testing.assert_allclose(route_points(h), PLAN, atol=1e-9)
    err = capfd.readouterr().err
    # One line per cause, not one per scan (each cause came 3 times within the period).
    assert err.count('dropped scan: beam count mismatch') == 1, err
    assert err.count('dropped scan: no beam measured') == 1, err
    # Legal scans with a few inf / NaN beams and nothing near an edge change nothing either,
    # nor does a scan of +inf alone (REP 117: no return within range, open space).
    ranges = np.full(N_BEAMS, 3.3)                   # 0.3 m beyond the farthest node
    ranges[::3], ranges[1::7] = np.inf, np.nan
    before = h.status[-1]['rejected_scans']
    h.publish_scan(ranges)
    h.spin_until(lambda: False, timeout=0.2)
    h.publish_scan(np.full(N_BEAMS, np.inf))
    h.spin_until(lambda: False, timeout=1.2)         # past a status heartbeat
    assert h.status[-1]['rejected_scans'] == before
    np.testing.assert_allclose(h.decision.decider.beliefs.mean, 0.95)
    assert 'dropped scan' not in capfd.readouterr().err


def test_traversing_an_edge_raises_its_belief(world):
    h = world
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.decision.decider.reached_node == 0)
    h.publish_odom(1.0, 0.05, 0.0)
    assert h.spin_until(lambda: h.decision.decider.reached_node == 1)
    assert h.decision.decider.beliefs.mean[0] > 0.95
    assert h.spin_until(lambda: h.status and h.status[-1]['current_node'] == 1)


def test_parameters_are_validated(world):
    node = world.decision
    ok = node.set_parameters([Parameter('solver', value='policy_iteration')])
    assert ok[0].successful and node.params['solver'] == 'policy_iteration'
    bad = node.set_parameters([Parameter('solver', value='guessing')])
    assert not bad[0].successful and node.params['solver'] == 'policy_iteration'
    bad = node.set_parameters([Parameter('prior_success', value=1.5)])
    assert not bad[0].successful
    desc = node.describe_parameter('belief_half_life')
    assert 'half' in desc.description and desc.floating_point_range[0].from_value > 0


def test_parameter_file_section_loads(ros):
    import yaml
    from conftest import PARAMS

    from mdp_planner.nodes.decision_node import DecisionNode
    node = DecisionNode(cli_args=['--ros-args', '--params-file', str(PARAMS)])
    try:
        section = yaml.safe_load(PARAMS.read_text())['/**/decision_node']['ros__parameters']
        for name, value in section.items():
            assert node.params[name] == pytest.approx(value), name
        assert node.params['robot_radius'] == 0.2     # from the shared /** section
    finally:
        node.destroy_node()


def test_map_walls_are_not_blockers(world):
    from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg

    from mdp_planner.core.occupancy import OccupancyGrid
    from mdp_planner.nodes.conversions import grid_to_msg
    h = world
    # A free map whose lower border runs 0.1 m below the corridor (closer than the robot
    # radius: a PRM may do that, and the simulator walls the border off).
    grid = OccupancyGrid(np.zeros((28, 80), dtype=np.int8), 0.05, (-0.5, -0.1, 0.0))
    map_pub = h.node.create_publisher(OccupancyGridMsg, 'map', LATCHED)
    map_pub.publish(grid_to_msg(grid, 'map', h.stamp()))
    assert h.spin_until(lambda: h.decision.decider.mapped is not None)
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.routes and len(h.routes[-1].poses) == len(PLAN))
    for _ in range(15):
        h.publish_scan(border_scan())
        h.spin_until(lambda: False, timeout=0.05)
    h.spin_until(lambda: False, timeout=0.3)
    np.testing.assert_allclose(h.decision.decider.beliefs.mean, 0.95)
    np.testing.assert_allclose(route_points(h), PLAN, atol=1e-9)
    # A real blocker on the corridor is still seen (its returns off the border count).
    for _ in range(100):
        h.publish_scan(np.minimum(border_scan(), blocker_scan()))
        h.spin_until(lambda: False, timeout=0.05)
        if h.status and h.status[-1]['following'] == 'roadmap':
            break
    assert h.spin_until(lambda: h.status[-1]['following'] == 'roadmap', timeout=5.0)
    assert h.decision.decider.beliefs.mean[0] < 0.95


def publish_roadmap(h, nodes, edges=EDGES):
    h.roadmap_pub.publish(roadmap_to_markers(nodes, edges, 'map', h.stamp()))


def test_a_roadmap_with_inf_nodes_is_dropped_and_the_old_one_kept(world, capfd):
    h = world
    node = h.decision
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.routes and len(h.routes[-1].poses) == len(PLAN))
    roadmap, tree = node.decider.roadmap, node.decider.tree
    bad = NODES.copy()
    bad[2, 0] = np.inf
    publish_roadmap(h, bad)
    h.spin_until(lambda: False, timeout=1.0)
    err = capfd.readouterr().err
    assert 'dropped roadmap: non-finite roadmap node' in err and 'failed' not in err
    assert node.decider.roadmap is roadmap and node.decider.tree is tree
    # Still deciding on the roadmap in use.
    block_edge_0_1(h, 20)
    assert h.spin_until(lambda: h.status[-1]['following'] == 'roadmap', timeout=5.0)


def test_a_roadmap_without_nodes_logs_once_and_the_worker_stays_quiet(world, capfd):
    h = world
    h.publish_odom(0.0, 0.0, 0.0)
    assert h.spin_until(lambda: h.routes)
    publish_roadmap(h, np.zeros((0, 2)), np.zeros((0, 2), np.int64))
    assert h.spin_until(lambda: h.decision.decider.roadmap is None)
    # Two seconds of odom at 50 Hz and scans at 10 Hz: the worker steps many times.
    for k in range(100):
        h.publish_odom(0.001 * k, 0.0, 0.0)
        if k % 5 == 0:
            h.publish_scan(blocker_scan())
        h.spin_until(lambda: False, timeout=0.02)
    err = capfd.readouterr().err
    assert err.count('roadmap without edges (0 nodes)') == 1, err
    assert 'failed' not in err and 'Error' not in err, err
    # A roadmap with nodes brings the decisions back.
    publish_roadmap(h, NODES)
    assert h.spin_until(lambda: h.status and h.status[-1].get('goal_node') == 3)


@pytest.mark.parametrize('x', [1e308, math.nan, 2e7])
def test_odom_out_of_range_is_dropped_and_the_last_pose_kept(world, capfd, x):
    h = world
    node = h.decision
    h.publish_odom(1.0, 0.05, 0.0)
    assert h.spin_until(lambda: h.status and h.status[-1]['current_node'] == 1)
    for _ in range(20):
        h.publish_odom(x, x, 0.0)
        h.spin_until(lambda: False, timeout=0.02)
    h.spin_until(lambda: False, timeout=1.2)
    err = capfd.readouterr().err
    assert err.count('dropped odom') == 1 and 'failed' not in err, err
    np.testing.assert_allclose(node.decider.pose, (1.0, 0.05, 0.0), atol=1e-12)
    assert h.status[-1]['current_node'] == 1
