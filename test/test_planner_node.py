"""planner_node end to end: real maps, bad input, latching, replanning, start fallbacks."""

import math

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.msg import Odometry, Path
from rclpy.parameter import Parameter
from visualization_msgs.msg import MarkerArray

from conftest import MAPS, PARAMS, REAL_MAPS, spin_until, wait_for_subscribers
from mdp_planner.core.keepout import segment_keepout
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.roadmap import build_prm
from mdp_planner.nodes.conversions import (grid_to_msg, msg_to_points, quaternion_to_yaw,
                                           roadmap_to_markers, yaw_to_quaternion)
from mdp_planner.nodes.planner_node import PlannerNode
from mdp_planner.nodes.qos import LATCHED, RELIABLE

RADIUS = 0.2
# depot_keepout is a keepout-filter mask for depot, not a map: it gets its own test below.
MAP_NAMES = [name for name in REAL_MAPS if not name.endswith('_keepout')]
SAMPLES = {'tb3_sandbox': 1500, 'depot': 3000, 'warehouse': 8000}


class Recorder:
    """Stands in for the node's logger: keeps every message, forwards to the real one.

    One method per level: rclpy fixes a call site's severity on its first call.
    """

    def __init__(self, logger):
        self.logger = logger
        self.records = []

    def debug(self, msg, **kwargs):
        self.records.append(('debug', msg))
        return self.logger.debug(msg, **kwargs)

    def info(self, msg, **kwargs):
        self.records.append(('info', msg))
        return self.logger.info(msg, **kwargs)

    def warning(self, msg, **kwargs):
        self.records.append(('warning', msg))
        return self.logger.warning(msg, **kwargs)

    def error(self, msg, **kwargs):
        self.records.append(('error', msg))
        return self.logger.error(msg, **kwargs)

    def errors(self):
        return [m for level, m in self.records if level == 'error']


class Harness:
    """A planner_node and an independent node that feeds it and listens to ``plan``."""

    count = 0

    def __init__(self, ros, executor, **params):
        Harness.count += 1
        self.executor = executor
        self.planner = PlannerNode(parameter_overrides=[Parameter(k, value=v)
                                                        for k, v in params.items()])
        self.log = Recorder(self.planner.get_logger())
        self.planner.get_logger = lambda: self.log
        self.io = ros.create_node(f'planner_test_io_{Harness.count}')
        self.map_pub = self.io.create_publisher(OccupancyGridMsg, 'map', LATCHED)
        self.roadmap_pub = self.io.create_publisher(MarkerArray, 'roadmap', LATCHED)
        self.keepout_pub = self.io.create_publisher(OccupancyGridMsg, 'keepout_mask', LATCHED)
        self.odom_pub = self.io.create_publisher(Odometry, 'odom', RELIABLE)
        self.initial_pub = self.io.create_publisher(PoseWithCovarianceStamped, 'initialpose',
                                                    RELIABLE)
        self.goal_pub = self.io.create_publisher(PoseStamped, 'goal_pose', RELIABLE)
        self.plans = []
        self.io.create_subscription(Path, 'plan', self.plans.append, LATCHED)
        executor.add_node(self.planner)
        executor.add_node(self.io)
        for pub in (self.odom_pub, self.goal_pub, self.initial_pub):
            assert wait_for_subscribers(executor, pub)

    def stamp(self):
        return self.io.get_clock().now().to_msg()

    def publish_world(self, grid, roadmap=None):
        gen = self.planner.planner._gen
        before = dict(gen)
        self.map_pub.publish(grid_to_msg(grid, 'map', self.stamp()))
        if roadmap is not None:
            self.roadmap_pub.publish(roadmap_to_markers(roadmap.nodes, roadmap.edges, 'map',
                                                        self.stamp()))
        assert spin_until(self.executor, lambda: gen['map'] > before['map'] and (
            roadmap is None or gen['roadmap'] > before['roadmap']), timeout=20)

    def set_odom(self, x, y, yaw=0.0):
        msg = Odometry()
        msg.header.frame_id = 'odom'
        msg.header.stamp = self.stamp()
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
        msg.pose.pose.orientation = yaw_to_quaternion(yaw)
        self.odom_pub.publish(msg)
        assert spin_until(self.executor, lambda: self.planner._odom is not None
                          and np.allclose(self.planner._odom[:2], (x, y), equal_nan=True))

    def send_goal(self, x, y, yaw=0.0, frame='map'):
        msg = PoseStamped()
        msg.header.frame_id = frame
        msg.header.stamp = self.stamp()
        msg.pose.position.x, msg.pose.position.y = float(x), float(y)
        msg.pose.orientation = yaw_to_quaternion(yaw)
        self.goal_pub.publish(msg)

    def wait_plan(self, predicate, timeout=20.0):
        """Spin until a plan received after now satisfies ``predicate``; return it."""
        seen = len(self.plans)
        found = []

        def check():
            for p in self.plans[seen:]:
                if predicate(p):
                    found.append(p)
                    return True
            return False
        assert spin_until(self.executor, check, timeout=timeout), 'no such plan arrived'
        return found[0]

    def quiet_for(self, seconds):
        """True when no plan arrives within ``seconds``."""
        seen = len(self.plans)
        return not spin_until(self.executor, lambda: len(self.plans) > seen, timeout=seconds)


def ends_at(x, y):
    def pred(msg):
        pts = msg_to_points(msg)
        return len(pts) > 0 and np.allclose(pts[-1], (x, y), atol=1e-9)
    return pred


def is_empty(msg):
    return len(msg.poses) == 0


def check_plan(msg, inflated, start, goal, goal_yaw):
    """The contract, checked without the planner's code: frame, stamp, ends, headings,
    every segment free on the inflated map."""
    assert msg.header.frame_id == 'map'
    assert msg.header.stamp.sec > 0 or msg.header.stamp.nanosec > 0
    pts = msg_to_points(msg)
    assert len(pts) >= 2
    assert np.allclose(pts[0], start, atol=1e-9) and np.allclose(pts[-1], goal, atol=1e-9)
    assert inflated.segments_free(pts[:-1], pts[1:]).all()
    yaws = [quaternion_to_yaw(p.pose.orientation) for p in msg.poses]
    assert yaws[-1] == pytest.approx(goal_yaw, abs=1e-9)
    heading = np.arctan2(*np.diff(pts, axis=0)[:, ::-1].T)
    assert np.allclose(np.cos(np.array(yaws[:-1]) - heading), 1.0, atol=1e-9)
    assert all(p.header.frame_id == 'map' for p in msg.poses)


def room_map():
    """6 m x 4 m: a wall with a 1 m door, and a sealed closet top-right (x > 5, y > 3)."""
    data = np.zeros((80, 120), np.int8)
    data[[0, -1], :] = 100
    data[:, [0, -1]] = 100
    data[:, 60] = 100
    data[30:50, 60] = 0
    data[60:79, 100] = 100
    data[60, 100:] = 100
    return OccupancyGrid(data, 0.05, (0.0, 0.0, 0.0))


@pytest.fixture
def room(ros, executor):
    h = Harness(ros, executor, goal_tolerance=0.1)
    grid = room_map()
    h.publish_world(grid, build_prm(grid, 600, k=10, robot_radius=RADIUS, seed=1))
    h.set_odom(1.0, 1.0)
    return h, grid.inflate(RADIUS)


# ---------------------------------------------------------------------- real maps
def test_a_goal_on_each_real_map_gives_a_valid_plan(ros, executor):
    h = Harness(ros, executor)
    rng = np.random.default_rng(0)
    for name in MAP_NAMES:
        grid = OccupancyGrid.from_yaml(str(MAPS / f'{name}.yaml'))
        roadmap = build_prm(grid, SAMPLES[name], k=10, robot_radius=RADIUS, seed=0)
        h.publish_world(grid, roadmap)
        inflated = grid.inflate(RADIUS)  # the map as loaded from its YAML file
        # Start and goal: two far-apart milestones of the largest component, nudged off
        # the milestones to a free point nearby.
        labels = roadmap.components()
        ids = np.flatnonzero(labels == np.bincount(labels).argmax())
        a = roadmap.nodes[rng.choice(ids)]
        far = ids[np.argsort(np.linalg.norm(roadmap.nodes[ids] - a, axis=1))[-10:]]
        b = roadmap.nodes[rng.choice(far)]
        start, goal = a + 0.01, b - 0.01
        assert inflated.is_free(np.stack([start, goal])).all()
        h.set_odom(*start)
        goal_yaw = float(rng.uniform(-math.pi, math.pi))
        h.send_goal(*goal, goal_yaw)
        msg = h.wait_plan(ends_at(*goal))
        check_plan(msg, inflated, start, goal, goal_yaw)
        assert np.linalg.norm(np.diff(msg_to_points(msg), axis=0), axis=1).sum() >= \
            np.linalg.norm(goal - start) - 1e-9
    # Errors come only from replanning the previous map's goal on the next map.
    assert not any('planning failed' in e for e in h.log.errors())


def lethal_mask_crossings(mask, pts, step=0.1):
    """Plan segments that touch a lethal mask cell, found by dense sampling.

    Independent of the planner's cell traversal: points every ``step`` cells along each
    segment, looked up by plain floor division (the masks here have no rotation).
    """
    bad = []
    for i, (p, q) in enumerate(zip(pts[:-1], pts[1:])):
        n = max(2, int(np.ceil(np.linalg.norm(q - p) / (step * mask.resolution))) + 1)
        xy = p + np.linspace(0.0, 1.0, n)[:, None] * (q - p)
        col, row = np.floor((xy - np.array(mask.origin[:2])) / mask.resolution).astype(int).T
        inside = (col >= 0) & (col < mask.width) & (row >= 0) & (row < mask.height)
        if (mask.data[row[inside], col[inside]] >= 100).any():
            bad.append(i)
    return bad


def test_depot_keepout_mask_keeps_every_plan_segment_out(ros, executor):
    h = Harness(ros, executor)
    grid = OccupancyGrid.from_yaml(str(MAPS / 'depot.yaml'))
    mask = OccupancyGrid.from_yaml(str(MAPS / 'depot_keepout.yaml'))
    inflated = grid.inflate(RADIUS)
    h.publish_world(grid, build_prm(grid, 4000, k=10, robot_radius=RADIUS, seed=0))
    # Across the large keepout block (x 17.6-27.3 m, y 2.4-6.3 m) and between the three
    # keepout columns (y 7.75-13.1 m): the straight routes are free on the map itself.
    queries = [((15.0, 4.5), (28.5, 4.4)), ((15.0, 10.0), (28.0, 10.1))]
    for start, goal in queries:
        h.set_odom(*start)
        h.send_goal(*goal)
        msg = h.wait_plan(ends_at(*goal))
        check_plan(msg, inflated, start, goal, 0.0)
        assert lethal_mask_crossings(mask, msg_to_points(msg)), 'no keepout in the way'
    gen = h.planner.planner._gen['keepout']
    h.keepout_pub.publish(grid_to_msg(mask, 'map', h.stamp()))
    assert spin_until(executor, lambda: h.planner.planner._gen['keepout'] > gen)
    for smoothing in ('shortcut', 'pso'):
        h.planner.set_parameters([Parameter('smoothing', value=smoothing)])
        for start, goal in queries:
            h.set_odom(*start)
            h.send_goal(*goal)
            msg = h.wait_plan(ends_at(*goal))
            check_plan(msg, inflated, start, goal, 0.0)
            pts = msg_to_points(msg)
            assert lethal_mask_crossings(mask, pts) == [], (smoothing, start, goal)
            forbidden, _ = segment_keepout(mask, pts[:-1], pts[1:])
            assert not forbidden.any(), (smoothing, start, goal)


# ---------------------------------------------------------------------- bad input
def test_each_bad_input_gives_an_empty_plan_and_an_error(room):
    h, inflated = room
    bad_goals = [
        ('outside', dict(x=100.0, y=100.0), 'outside the map'),
        ('obstacle', dict(x=3.02, y=0.6), 'in an obstacle'),   # 0.25 m from free space
        ('unreachable', dict(x=5.5, y=3.5), 'unreachable'),     # inside the closet
        ('nan', dict(x=math.nan, y=1.0), 'not finite'),
        ('inf', dict(x=1.0, y=math.inf), 'not finite'),
        ('frame', dict(x=5.0, y=1.0, frame='odom'), 'frame'),
    ]
    for i, (name, goal, reason) in enumerate(bad_goals):
        good = (4.0 + 0.1 * i, 1.5)
        h.send_goal(*good)
        check_plan(h.wait_plan(ends_at(*good)), inflated, (1.0, 1.0), good, 0.0)
        errors = len(h.log.errors())
        h.send_goal(**goal)
        h.wait_plan(is_empty)
        new = h.log.errors()[errors:]
        assert new and reason in new[0], (name, new)
    # Bad start (robot outside the map), then the node still plans once it is back.
    h.send_goal(4.2, 1.2)
    h.wait_plan(ends_at(4.2, 1.2))
    h.set_odom(-3.0, 1.0)
    h.send_goal(4.0, 1.5)
    h.wait_plan(is_empty)
    assert 'start' in h.log.errors()[-1] and 'outside the map' in h.log.errors()[-1]
    h.set_odom(1.0, 1.0)
    h.send_goal(4.0, 1.0)
    check_plan(h.wait_plan(ends_at(4.0, 1.0)), inflated, (1.0, 1.0), (4.0, 1.0), 0.0)


def test_each_bad_start_gives_an_empty_plan_and_an_error(room):
    h, inflated = room
    bad_starts = [
        ('obstacle', (3.02, 0.6), 'in an obstacle'),   # in the wall, 0.25 m from free space
        ('nan', (math.nan, 1.0), 'not finite'),
        ('inf', (1.0, math.inf), 'not finite'),
        ('-inf', (-math.inf, -math.inf), 'not finite'),
    ]
    assert not inflated.is_free(np.array([[3.02, 0.6]]))[0]
    for i, (name, start, reason) in enumerate(bad_starts):
        # A good plan first, so that the empty one is a change the node must publish.
        h.set_odom(1.0, 1.0)
        good = (4.0 + 0.1 * i, 1.5)
        h.send_goal(*good)
        check_plan(h.wait_plan(ends_at(*good)), inflated, (1.0, 1.0), good, 0.0)
        errors = len(h.log.errors())
        h.set_odom(*start)
        h.send_goal(4.5, 1.0)
        h.wait_plan(is_empty)
        new = h.log.errors()[errors:]
        assert new and 'start' in new[0] and reason in new[0], (name, new)
    # The node keeps running: a finite odometry pose plans again.
    h.set_odom(1.0, 1.0)
    h.send_goal(4.5, 1.0)
    check_plan(h.wait_plan(ends_at(4.5, 1.0)), inflated, (1.0, 1.0), (4.5, 1.0), 0.0)


def test_goal_in_an_obstacle_within_tolerance_snaps_to_the_nearest_free_cell(room):
    h, inflated = room
    goal = np.array([2.83, 1.01])                      # in the wall's inflation, y off a cell edge
    assert not inflated.is_free(goal[None])[0]
    # The nearest free cell centre, by brute force over the whole inflated map.
    rows, cols = np.nonzero(inflated.free_mask(False))
    centres = inflated.cell_to_world(np.stack([cols, rows], axis=1))
    d = np.hypot(*(centres - goal).T)
    snapped = centres[np.argmin(d)]
    assert d.min() < 0.1 and np.sum(d < d.min() + 1e-6) == 1   # within goal_tolerance, unique
    warnings = sum(level == 'warning' for level, _ in h.log.records)
    h.send_goal(*goal, 0.5)
    msg = h.wait_plan(ends_at(*snapped))
    check_plan(msg, inflated, (1.0, 1.0), snapped, 0.5)
    new = [m for level, m in h.log.records if level == 'warning'][warnings:]
    assert any('goal' in m and 'in an obstacle' in m and 'moved' in m for m in new), new
    assert not any('goal' in e for e in h.log.errors())


def test_malformed_map_is_logged_and_ignored(room):
    h, inflated = room
    bad = grid_to_msg(room_map(), 'map', h.stamp())
    bad.info.width = 7  # data no longer matches the header
    h.map_pub.publish(bad)
    assert spin_until(h.executor, lambda: any('malformed map' in e for e in h.log.errors()))
    h.send_goal(4.5, 1.0)
    check_plan(h.wait_plan(ends_at(4.5, 1.0)), inflated, (1.0, 1.0), (4.5, 1.0), 0.0)


# ---------------------------------------------------------------------- latching, replanning
def test_late_subscriber_gets_the_latched_plan(room, ros):
    h, inflated = room
    h.send_goal(5.0, 1.5, 1.0)
    first = h.wait_plan(ends_at(5.0, 1.5))
    late = ros.create_node('planner_test_late')
    got = []
    late.create_subscription(Path, 'plan', got.append, LATCHED)
    h.executor.add_node(late)
    assert spin_until(h.executor, lambda: len(got) > 0)
    assert np.array_equal(msg_to_points(got[-1]), msg_to_points(first))
    assert got[-1].header.stamp == first.header.stamp


def test_identical_plans_are_not_republished_and_changes_replan(room):
    h, inflated = room
    h.send_goal(5.0, 1.0)
    first = h.wait_plan(ends_at(5.0, 1.0))
    count = h.planner.plans_published
    h.send_goal(5.0, 1.0)                                   # same goal again
    h.planner.set_parameters([Parameter('pso_c1', value=1.2)])  # no effect on a shortcut plan
    assert h.quiet_for(1.0)
    assert h.planner.plans_published == count
    # A parameter that changes the result replans.
    h.planner.set_parameters([Parameter('smoothing', value='none')])
    raw = h.wait_plan(ends_at(5.0, 1.0))
    assert len(raw.poses) > len(first.poses)
    check_plan(raw, inflated, (1.0, 1.0), (5.0, 1.0), 0.0)
    # A new map (the door moved up) replans around the change.
    grid = room_map()
    grid.data[30:50, 60] = 100
    grid.data[55:75, 60] = 0
    h.map_pub.publish(grid_to_msg(grid, 'map', h.stamp()))
    rm = build_prm(grid, 600, k=10, robot_radius=RADIUS, seed=1)
    h.roadmap_pub.publish(roadmap_to_markers(rm.nodes, rm.edges, 'map', h.stamp()))
    moved = h.wait_plan(ends_at(5.0, 1.0))
    check_plan(moved, grid.inflate(RADIUS), (1.0, 1.0), (5.0, 1.0), 0.0)
    assert msg_to_points(moved)[:, 1].max() > 2.7


def test_invalid_parameter_is_rejected(room):
    h, _ = room
    for name, value in (('algorithm', 'greedy'), ('robot_radius', -1.0),
                        ('connect_k', 0), ('start', [1.0]), ('frame_id', ' ')):
        result = h.planner.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and result.reason
    assert h.planner.params['algorithm'] == 'dijkstra'


# ---------------------------------------------------------------------- start, modes
def test_start_fallbacks_and_grid_mode_without_roadmap(ros, executor):
    h = Harness(ros, executor, start=[1.0, 3.0, 0.0], algorithm='astar')
    grid = room_map()
    inflated = grid.inflate(RADIUS)
    h.publish_world(grid)                      # no roadmap: plans on the grid
    h.send_goal(2.0, 1.0)
    msg = h.wait_plan(ends_at(2.0, 1.0))
    check_plan(msg, inflated, (1.0, 3.0), (2.0, 1.0), 0.0)   # from the start parameter
    assert h.planner.last_plan.graph == 'grid'
    initial = PoseWithCovarianceStamped()
    initial.header.frame_id = 'map'
    initial.pose.pose.position.x, initial.pose.pose.position.y = 0.6, 0.6
    h.initial_pub.publish(initial)
    assert spin_until(executor, lambda: h.planner._initial is not None)
    h.send_goal(2.5, 1.0)
    check_plan(h.wait_plan(ends_at(2.5, 1.0)), inflated, (0.6, 0.6), (2.5, 1.0), 0.0)
    h.set_odom(1.5, 2.0)                       # odom wins over initialpose
    h.send_goal(2.5, 1.2)
    check_plan(h.wait_plan(ends_at(2.5, 1.2)), inflated, (1.5, 2.0), (2.5, 1.2), 0.0)
    # graph: grid explicitly, with PSO smoothing, through the door.
    h.planner.set_parameters([Parameter('graph', value='grid'),
                              Parameter('smoothing', value='pso')])
    h.send_goal(4.5, 1.0)
    msg = h.wait_plan(ends_at(4.5, 1.0))
    check_plan(msg, inflated, (1.5, 2.0), (4.5, 1.0), 0.0)


def test_keepout_mask_topic(ros, executor):
    h = Harness(ros, executor, graph='grid', smoothing='none')
    grid = room_map()
    h.publish_world(grid)
    h.set_odom(1.0, 1.0)
    h.send_goal(2.5, 1.0)
    straight = h.wait_plan(ends_at(2.5, 1.0))
    assert np.allclose(msg_to_points(straight)[:, 1], 1.0, atol=0.03)
    mask = np.zeros_like(grid.data)
    mask[0:30, 30:35] = 100                # a keepout wall across the straight line
    h.keepout_pub.publish(grid_to_msg(OccupancyGrid(mask, 0.05), 'map', h.stamp()))
    around = h.wait_plan(ends_at(2.5, 1.0))
    pts = msg_to_points(around)
    cells = OccupancyGrid(mask, 0.05).world_to_cell(pts)
    assert (mask[cells[:, 1], cells[:, 0]] == 0).all()
    assert pts[:, 1].max() > 1.45


def test_parameter_file_section_loads(ros, executor):
    node = PlannerNode(cli_args=['--ros-args', '--params-file', str(PARAMS)])
    executor.add_node(node)
    want = yaml.safe_load(PARAMS.read_text())['/**/planner_node']['ros__parameters']
    for name, value in want.items():
        assert node.params[name] == pytest.approx(value), name
    assert node.params['robot_radius'] == 0.2 and node.params['frame_id'] == 'map'
