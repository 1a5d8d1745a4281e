"""planner_node end to end: real maps, bad input, latching, replanning, start fallbacks."""

import math
import threading
import time

import numpy as np
import pytest
import yaml
from scipy import ndimage
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.msg import Odometry, Path
from nav_msgs.srv import GetPlan
from rclpy.parameter import Parameter
from visualization_msgs.msg import MarkerArray

from conftest import MAPS, PARAMS, REAL_MAPS, spin_until, wait_for_subscribers
from test_frames import pose_message
from mdp_planner.core.keepout import segment_keepout
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.roadmap import build_prm
from mdp_planner.nodes.conversions import (grid_to_msg, msg_to_points, quaternion_to_yaw,
                                           roadmap_to_markers, yaw_to_quaternion)
from mdp_planner.nodes.planner_node import KEEPOUT_WAIT, ROADMAP_WAIT, PlannerNode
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

    def texts(self, since=0):
        return [m for _, m in self.records[since:]]


class Harness:
    """A planner_node and an independent node that feeds it and listens to ``plan``."""

    count = 0

    def __init__(self, ros, executor, **params):
        Harness.count += 1
        self.executor = executor
        # The robot's map pose from amcl_pose (as in the pip-only set-up), on a distro too.
        params = dict(pose_source='topic', **params)
        self.planner = PlannerNode(parameter_overrides=[Parameter(k, value=v)
                                                        for k, v in params.items()])
        self.log = Recorder(self.planner.get_logger())
        self.planner.get_logger = lambda: self.log
        self.io = ros.create_node(f'planner_test_io_{Harness.count}')
        self.map_pub = self.io.create_publisher(OccupancyGridMsg, 'map', LATCHED)
        self.roadmap_pub = self.io.create_publisher(MarkerArray, 'roadmap', LATCHED)
        self.keepout_pub = self.io.create_publisher(OccupancyGridMsg, 'keepout_mask', LATCHED)
        self.odom_pub = self.io.create_publisher(Odometry, 'odom', RELIABLE)
        self.amcl_pub = self.io.create_publisher(PoseWithCovarianceStamped, 'amcl_pose',
                                                 LATCHED)
        self.initial_pub = self.io.create_publisher(PoseWithCovarianceStamped, 'initialpose',
                                                    RELIABLE)
        self.goal_pub = self.io.create_publisher(PoseStamped, 'goal_pose', RELIABLE)
        self.plan_client = self.io.create_client(GetPlan, 'get_plan')
        self.plans = []
        self.io.create_subscription(Path, 'plan', self.plans.append, LATCHED)
        executor.add_node(self.planner)
        executor.add_node(self.io)
        for pub in (self.odom_pub, self.amcl_pub, self.goal_pub, self.initial_pub):
            assert wait_for_subscribers(executor, pub)

    def stamp(self):
        return self.io.get_clock().now().to_msg()

    def publish_world(self, grid, roadmap=None):
        """Map and roadmap; an empty keepout grid, as map_node's "no mask"."""
        gen = self.planner.planner._gen
        before = dict(gen)
        self.map_pub.publish(grid_to_msg(grid, 'map', self.stamp()))
        empty = OccupancyGridMsg()
        empty.header.frame_id = 'map'
        self.keepout_pub.publish(empty)
        if roadmap is not None:
            self.roadmap_pub.publish(roadmap_to_markers(roadmap.nodes, roadmap.edges, 'map',
                                                        self.stamp()))
        assert spin_until(self.executor, lambda: gen['map'] > before['map'] and (
            roadmap is None or gen['roadmap'] > before['roadmap']), timeout=20)

    def set_odom(self, x, y, yaw=0.0):
        """Put the robot at (x, y, yaw) in the map: amcl_pose, and odometry of the same stamp."""
        stamp = self.stamp()
        self.odom_pub.publish(pose_message(Odometry, 'odom', x, y, yaw, stamp))
        self.amcl_pub.publish(pose_message(PoseWithCovarianceStamped, 'map', x, y, yaw, stamp))
        assert spin_until(self.executor, lambda: self.robot_pose() is not None
                          and np.allclose(self.robot_pose()[:2], (x, y)))

    def robot_pose(self):
        """The planner's map-frame robot pose (x, y, yaw, stamp) or None."""
        return self.planner.robot_pose()

    def pose(self, x, y, yaw=0.0, frame='map', quaternion=None):
        msg = PoseStamped()
        msg.header.frame_id = frame
        msg.header.stamp = self.stamp()
        msg.pose.position.x, msg.pose.position.y = float(x), float(y)
        if quaternion is None:
            msg.pose.orientation = yaw_to_quaternion(yaw)
        else:
            o = msg.pose.orientation
            o.x, o.y, o.z, o.w = map(float, quaternion)
        return msg

    def send_goal(self, x, y, yaw=0.0, frame='map', quaternion=None):
        self.goal_pub.publish(self.pose(x, y, yaw, frame, quaternion))

    def publish_odom(self, x, y, quaternion=(0.0, 0.0, 0.0, 1.0)):
        """Publish an odometry pose as is (no wait: it may be one the node must drop)."""
        msg = Odometry()
        msg.header.frame_id = 'odom'
        msg.header.stamp = self.stamp()
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
        o = msg.pose.pose.orientation
        o.x, o.y, o.z, o.w = map(float, quaternion)
        self.odom_pub.publish(msg)

    def wait_log(self, predicate, timeout=10.0):
        """Spin until a log record from now on satisfies ``predicate(level, text)``."""
        seen = len(self.log.records)
        assert spin_until(self.executor, lambda: any(
            predicate(*r) for r in self.log.records[seen:]), timeout=timeout), \
            self.log.records[seen:]

    def get_plan(self, start, goal, tolerance=0.0, timeout=20.0):
        """Call get_plan from the independent node with PoseStamped ``start``, ``goal``."""
        assert spin_until(self.executor, self.plan_client.service_is_ready)
        request = GetPlan.Request(start=start, goal=goal, tolerance=float(tolerance))
        future = self.plan_client.call_async(request)
        assert spin_until(self.executor, future.done, timeout=timeout), 'no answer'
        return future.result().plan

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


def slow_down(planner_node, seconds):
    """Make every plan of ``planner_node`` take ``seconds`` longer (a busy worker)."""
    core = planner_node.planner
    plan = core.plan

    def slow_plan(*args, **kwargs):
        time.sleep(seconds)
        return plan(*args, **kwargs)
    core.plan = slow_plan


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
    bad_goals = [   # the reason logged; None: the cause was logged just before (throttled)
        ('outside', dict(x=100.0, y=100.0), 'outside the map'),
        ('obstacle', dict(x=3.02, y=0.6), 'in an obstacle'),   # 0.25 m from free space
        ('unreachable', dict(x=5.5, y=3.5), 'unreachable'),     # inside the closet
        ('nan', dict(x=math.nan, y=1.0), 'non-finite'),
        ('inf', dict(x=1.0, y=math.inf), None),
        ('frame', dict(x=5.0, y=1.0, frame='odom'), 'frame'),
    ]
    for i, (name, goal, reason) in enumerate(bad_goals):
        good = (4.0 + 0.1 * i, 1.5)
        h.send_goal(*good)
        check_plan(h.wait_plan(ends_at(*good)), inflated, (1.0, 1.0), good, 0.0)
        seen = len(h.log.records)
        h.send_goal(**goal)
        h.wait_plan(is_empty)
        new = h.log.texts(seen)
        assert reason is None or any(reason in m for m in new), (name, new)
    assert h.planner.dropped['goal_pose'] == 3   # nan, inf, frame: dropped at the boundary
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


def test_start_in_an_obstacle_gives_an_empty_plan_and_an_error(room):
    h, inflated = room
    assert not inflated.is_free(np.array([[3.02, 0.6]]))[0]
    h.send_goal(4.0, 1.5)
    check_plan(h.wait_plan(ends_at(4.0, 1.5)), inflated, (1.0, 1.0), (4.0, 1.5), 0.0)
    errors = len(h.log.errors())
    h.set_odom(3.02, 0.6)   # in the wall, 0.25 m from free space
    h.send_goal(4.5, 1.0)
    h.wait_plan(is_empty)
    new = h.log.errors()[errors:]
    assert new and 'start' in new[0] and 'in an obstacle' in new[0], new
    # The node keeps running: a good odometry pose plans again.
    h.set_odom(1.0, 1.0)
    h.send_goal(4.5, 1.0)
    check_plan(h.wait_plan(ends_at(4.5, 1.0)), inflated, (1.0, 1.0), (4.5, 1.0), 0.0)


def test_non_finite_odom_and_initialpose_are_dropped_and_the_last_good_pose_kept(ros, executor):
    # Issue 16 #9: a NaN/inf pose used to become the start, and every goal failed after it.
    h = Harness(ros, executor, goal_tolerance=0.1)
    grid = room_map()
    inflated = grid.inflate(RADIUS)
    h.publish_world(grid, build_prm(grid, 600, k=10, robot_radius=RADIUS, seed=1))
    initial = PoseWithCovarianceStamped()
    initial.header.frame_id = 'map'
    initial.pose.pose.position.x, initial.pose.pose.position.y = 0.6, 0.6
    initial.pose.pose.orientation.w = 1.0
    h.initial_pub.publish(initial)
    assert spin_until(executor, lambda: h.planner._initial is not None)
    bad_initial = [((math.nan, 1.0), (0.0, 0.0, 0.0, 1.0), 'non-finite'),
                   ((1.0, 1.0), (0.0, 0.0, math.inf, 1.0), 'non-finite'),
                   ((1.0, 1.0), (0.0, 0.0, 0.0, 0.0), 'unit quaternion')]
    for i, ((x, y), q, reason) in enumerate(bad_initial):
        msg = PoseWithCovarianceStamped()
        msg.header.frame_id = 'map'
        msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
        o = msg.pose.pose.orientation
        o.x, o.y, o.z, o.w = q
        seen = len(h.log.records)
        h.initial_pub.publish(msg)
        assert spin_until(executor, lambda: h.planner.dropped['initialpose'] == i + 1)
        if i == 0:  # the next one shares the cause: held back by the throttle
            assert any('initialpose' in m and reason in m for m in h.log.texts(seen))
        goal = (2.0 + 0.1 * i, 1.0)
        h.send_goal(*goal)
        check_plan(h.wait_plan(ends_at(*goal)), inflated, (0.6, 0.6), goal, 0.0)
    h.set_odom(1.0, 1.0)
    bad_odom = [((math.nan, 1.0), (0.0, 0.0, 0.0, 1.0)), ((1.0, math.inf), (0.0, 0.0, 0.0, 1.0)),
                ((-math.inf, -math.inf), (0.0, 0.0, 0.0, 1.0)), ((1e300, 1.0), (0, 0, 0, 1)),
                ((2.0, 2.0), (math.nan, 0.0, 0.0, 1.0)), ((2.0, 2.0), (0.0, 0.0, 0.0, 0.0))]
    for i, (xy, q) in enumerate(bad_odom):
        h.publish_odom(*xy, quaternion=q)
        # Read when the pose is asked for (the planner polls odometry, nodes/polled.py).
        assert spin_until(executor, lambda: h.robot_pose() is not None
                          and h.planner.dropped['odom'] == i + 1)
        assert h.robot_pose()[:2] == pytest.approx((1.0, 1.0))
        goal = (4.0 + 0.1 * i, 1.5)
        h.send_goal(*goal)
        check_plan(h.wait_plan(ends_at(*goal)), inflated, (1.0, 1.0), goal, 0.0)
    # One throttled line per cause (every 5 s), not one per message.
    drops = [m for m in h.log.texts() if m.startswith('dropped odom')]
    assert 1 <= len(drops) < len(bad_odom), drops
    assert 'keeping the last good pose' in drops[0]


def test_goal_orientation_must_be_a_finite_unit_quaternion(room):
    h, inflated = room
    # Issue 16 #9: (0, 0, inf, 1) gave yaw atan2(inf, -inf) = 2.36 rad and was planned.
    bad = [((0.0, 0.0, math.inf, 1.0), 'non-finite orientation'),
           ((0.0, 0.0, 0.0, math.nan), None),        # same cause: held back by the throttle
           ((0.0, 0.0, 0.0, 0.0), 'unit quaternion'), ((0.0, 0.0, 2.0, 2.0), None)]
    for i, (q, reason) in enumerate(bad):
        good = (4.0 + 0.1 * i, 1.5)
        h.send_goal(*good)
        check_plan(h.wait_plan(ends_at(*good)), inflated, (1.0, 1.0), good, 0.0)
        seen = len(h.log.records)
        h.send_goal(4.5, 1.0, quaternion=q)
        h.wait_plan(is_empty)
        assert h.planner.dropped['goal_pose'] == i + 1
        assert reason is None or any(reason in m for m in h.log.texts(seen)), (q, reason)
    # Within validation's tolerance (norm 1 +- 0.01) the quaternion is normalised first.
    s = 1.005 * math.sqrt(0.5)
    h.send_goal(4.5, 1.0, quaternion=(0.0, 0.0, s, s))
    msg = h.wait_plan(ends_at(4.5, 1.0))
    check_plan(msg, inflated, (1.0, 1.0), (4.5, 1.0), math.pi / 2)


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
    assert spin_until(h.executor, lambda: any('dropped map' in m and 'mismatch' in m
                                              for m in h.log.texts()))
    h.send_goal(4.5, 1.0)
    check_plan(h.wait_plan(ends_at(4.5, 1.0)), inflated, (1.0, 1.0), (4.5, 1.0), 0.0)


def test_oversized_or_foreign_frame_map_and_keepout_are_dropped(ros, executor):
    # Issue 16 #12: a 5000 x 5000 grid from another publisher was taken unbounded.
    h = Harness(ros, executor, max_map_cells=120 * 80, goal_tolerance=0.1)
    grid = room_map()                                    # 120 x 80: exactly the limit
    h.publish_world(grid, build_prm(grid, 600, k=10, robot_radius=RADIUS, seed=1))
    h.set_odom(1.0, 1.0)
    gen = dict(h.planner.planner._gen)
    big = OccupancyGrid(np.zeros((81, 120), np.int8), 0.05)
    h.map_pub.publish(grid_to_msg(big, 'map', h.stamp()))
    assert spin_until(executor, lambda: h.planner.dropped['map'] == 1)
    assert any('too large' in m and 'max_map_cells' in m for m in h.log.texts())
    h.keepout_pub.publish(grid_to_msg(big, 'map', h.stamp()))
    assert spin_until(executor, lambda: h.planner.dropped['keepout_mask'] == 1)
    free = OccupancyGrid(np.zeros((80, 120), np.int8), 0.05)  # right size, wrong frame
    h.map_pub.publish(grid_to_msg(free, 'odom', h.stamp()))
    assert spin_until(executor, lambda: h.planner.dropped['map'] == 2)
    assert any('frame' in m and 'odom' in m for m in h.log.texts())
    # Nothing was applied: plans still go round the room's wall (a free map goes straight).
    h.send_goal(5.5, 1.0)
    check_plan(h.wait_plan(ends_at(5.5, 1.0)), grid.inflate(RADIUS), (1.0, 1.0), (5.5, 1.0),
               0.0)
    assert h.planner.planner._gen == gen


def test_every_goal_is_answered_or_logged_as_superseded(room):
    h, inflated = room
    # Consecutive rejected goals each get their (identical, empty) answer.
    for goal in (dict(x=math.nan, y=1.0), dict(x=5.0, y=1.0, frame='odom'),
                 dict(x=100.0, y=1.0), dict(x=100.0, y=1.0)):
        seen = len(h.plans)
        h.send_goal(**goal)
        h.wait_plan(is_empty)
        assert len(h.plans) == seen + 1, goal
    # A burst of goals while the worker is busy: the newest is planned, every other one
    # gets a plan or is logged as superseded, none is lost silently.
    slow_down(h.planner, 0.3)
    goals = [(4.0 + 0.1 * i, 1.2) for i in range(6)]
    seen = len(h.plans)
    superseded = h.planner.goals_superseded
    for goal in goals:
        h.send_goal(*goal)
    h.wait_plan(ends_at(*goals[-1]))
    answered = sum(any(ends_at(*g)(m) for m in h.plans[seen:]) for g in goals)
    skipped = h.planner.goals_superseded - superseded
    assert skipped > 0 and answered + skipped == len(goals), (answered, skipped)
    assert any('superseded' in m for level, m in h.log.records if level == 'info')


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


def test_every_goal_is_answered_but_identical_replans_are_not_republished(room):
    h, inflated = room
    h.send_goal(5.0, 1.0)
    first = h.wait_plan(ends_at(5.0, 1.0))
    # Issue 16 #13: a goal is answered even when its plan equals the last one.
    h.send_goal(5.0, 1.0)                                   # same goal again
    again = h.wait_plan(ends_at(5.0, 1.0))
    assert np.array_equal(msg_to_points(again), msg_to_points(first))
    count = h.planner.plans_published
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
                        ('connect_k', 0), ('start', [1.0]), ('frame_id', ' '),
                        # Issue 16 #12: newlines, control characters, absurd lengths.
                        ('frame_id', 'map\nodom'), ('frame_id', 'ma\x07p'),
                        ('frame_id', 'm' * 257), ('max_map_cells', 0)):
        result = h.planner.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and result.reason, (name, value)
        if name == 'frame_id' and len(value) > 1:
            assert 'characters' in result.reason, result.reason
    assert h.planner.params['algorithm'] == 'dijkstra'
    assert h.planner.params['frame_id'] == 'map'
    assert h.planner.set_parameters([Parameter('frame_id', value='m' * 256)])[0].successful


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
    h.set_odom(1.5, 2.0)                       # the robot's pose wins over initialpose
    h.send_goal(2.5, 1.2)
    check_plan(h.wait_plan(ends_at(2.5, 1.2)), inflated, (1.5, 2.0), (2.5, 1.2), 0.0)
    # graph: grid explicitly, with PSO smoothing, through the door.
    h.planner.set_parameters([Parameter('graph', value='grid'),
                              Parameter('smoothing', value='pso')])
    h.send_goal(4.5, 1.0)
    msg = h.wait_plan(ends_at(4.5, 1.0))
    check_plan(msg, inflated, (1.5, 2.0), (4.5, 1.0), 0.0)


def map_but_no_keepout_mask(ros, executor):
    """A grid-mode planner with room_map and the robot at (1, 1); its keepout_mask
    publisher (the harness's) has sent nothing. Returns (harness, grid)."""
    h = Harness(ros, executor, graph='grid', smoothing='shortcut')
    grid = room_map()
    h.map_pub.publish(grid_to_msg(grid, 'map', h.stamp()))
    assert spin_until(executor, lambda: h.planner.planner.grid is not None)
    h.set_odom(1.0, 1.0)
    return h, grid


def test_a_goal_waits_for_the_keepout_mask_of_a_publisher_already_there(ros, executor):
    # In a stack of processes the planner can match map and roadmap before keepout_mask:
    # a goal then must not be planned straight through the keepout zone.
    h, grid = map_but_no_keepout_mask(ros, executor)
    h.send_goal(2.5, 1.0)
    assert h.quiet_for(0.5)                # held: a mask publisher exists
    mask = np.zeros_like(grid.data)
    mask[0:30, 30:35] = 100                # a keepout wall across the straight line
    h.keepout_pub.publish(grid_to_msg(OccupancyGrid(mask, 0.05), 'map', h.stamp()))
    first = h.wait_plan(lambda p: True, timeout=5.0)
    assert first is not None and ends_at(2.5, 1.0)(first)
    assert msg_to_points(first)[:, 1].max() > 1.45      # around the wall
    assert any('before the keepout mask' in m for m in h.log.texts())


def test_a_keepout_publisher_that_never_sends_holds_goals_once(ros, executor):
    # Held for KEEPOUT_WAIT, not forever, and only the first goal.
    h2, _ = map_but_no_keepout_mask(ros, executor)
    h2.send_goal(2.5, 1.0)
    assert h2.wait_plan(ends_at(2.5, 1.0), timeout=KEEPOUT_WAIT + 5.0) is not None
    h2.send_goal(2.0, 1.0)
    start = time.monotonic()
    assert h2.wait_plan(ends_at(2.0, 1.0), timeout=KEEPOUT_WAIT + 5.0) is not None
    assert time.monotonic() - start < KEEPOUT_WAIT


def test_a_goal_before_the_roadmap_waits_for_it_not_for_the_grid(ros, executor):
    # map_node publishes the map, then builds the roadmap: a goal in between is planned on
    # the roadmap once it comes (the grid fallback costs seconds on a large map).
    h = Harness(ros, executor, smoothing='shortcut')   # graph: roadmap, the default
    grid = room_map()
    h.publish_world(grid)                              # map and keepout, no roadmap yet
    h.set_odom(1.0, 1.0)
    h.send_goal(5.0, 1.0)
    assert h.quiet_for(0.5)                            # held: a roadmap publisher exists
    rm = build_prm(grid, 600, k=10, robot_radius=RADIUS, seed=1)
    h.roadmap_pub.publish(roadmap_to_markers(rm.nodes, rm.edges, 'map', h.stamp()))
    first = h.wait_plan(lambda p: True, timeout=5.0)
    assert first is not None and ends_at(5.0, 1.0)(first)
    assert h.planner.last_plan.graph == 'roadmap'
    assert any('goal received before the roadmap' in m for m in h.log.texts())
    # With the roadmap in, a request is answered at once.
    start = time.monotonic()
    answer = h.get_plan(h.pose(1.0, 1.0), h.pose(2.5, 1.0))
    assert len(answer.poses) > 0 and time.monotonic() - start < 1.0


def test_a_roadmap_publisher_that_never_sends_holds_a_goal_for_roadmap_wait(ros, executor):
    h = Harness(ros, executor, smoothing='none')
    h.publish_world(room_map())
    h.set_odom(1.0, 1.0)
    start = time.monotonic()
    h.send_goal(2.5, 1.0)
    assert h.wait_plan(ends_at(2.5, 1.0), timeout=ROADMAP_WAIT + 5.0) is not None
    assert ROADMAP_WAIT - 0.2 < time.monotonic() - start
    assert h.planner.last_plan.graph == 'grid'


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


# ---------------------------------------------------------------------- get_plan
@pytest.fixture(scope='module')
def depot_world():
    grid = OccupancyGrid.from_yaml(str(MAPS / 'depot.yaml'))
    return grid, build_prm(grid, 3000, k=10, robot_radius=RADIUS, seed=0), grid.inflate(RADIUS)


def test_get_plan_from_an_independent_client(ros, executor, depot_world):
    grid, roadmap, inflated = depot_world
    h = Harness(ros, executor)
    h.publish_world(grid, roadmap)
    h.set_odom(2.0, 2.0)
    labels = roadmap.components()
    ids = np.flatnonzero(labels == np.bincount(labels).argmax())
    start, goal = roadmap.nodes[ids[0]] + 0.01, roadmap.nodes[ids[-1]] - 0.01
    assert inflated.is_free(np.stack([start, goal])).all()
    seen = len(h.plans)
    msg = h.get_plan(h.pose(*start), h.pose(*goal, 0.7))
    check_plan(msg, inflated, start, goal, 0.7)
    # An empty frame_id counts as the map frame; the answer never goes out on `plan`.
    msg = h.get_plan(h.pose(*goal, frame=''), h.pose(*start, frame=''))
    check_plan(msg, inflated, goal, start, 0.0)
    assert h.quiet_for(0.3) and len(h.plans) == seen

    # Failures: each an empty plan and an error naming the reason.
    free = inflated.free_mask(False)
    depth, (near_r, near_c) = ndimage.distance_transform_edt(~free, return_indices=True)
    depth *= grid.resolution                                     # [m] to the nearest free cell
    rows, cols = np.nonzero(depth > 0.6)
    deep = inflated.cell_to_world([[cols[0], rows[0]]])[0]       # far inside an obstacle
    lab, _ = ndimage.label(free)
    order = np.bincount(lab.ravel())[1:].argsort() + 1
    rows, cols = np.nonzero(lab == order[-2])                    # second largest region
    island = inflated.cell_to_world([[cols[0], rows[0]]])[0]
    # Just inside the inflation, next to the start's region: snaps within 0.15 m only.
    rows, cols = np.nonzero((depth > 0.07) & (depth < 0.12)
                            & (lab[near_r, near_c] == order[-1]))
    shallow = inflated.cell_to_world([[cols[0], rows[0]]])[0]
    failures = [
        ('outside', h.pose(*start), h.pose(100.0, 5.0), 'outside the map'),
        ('start outside', h.pose(-5.0, 5.0), h.pose(*goal), 'start'),
        ('obstacle', h.pose(*start), h.pose(*deep), 'in an obstacle'),
        ('unreachable', h.pose(*start), h.pose(*island), 'unreachable'),
        ('nan', h.pose(*start), h.pose(math.nan, 5.0), 'non-finite position'),
        ('inf quaternion', h.pose(*start), h.pose(*goal, quaternion=(0, 0, math.inf, 1)),
         'non-finite orientation'),
        ('frame', h.pose(*start), h.pose(*goal, frame='odom'), 'frame'),
        ('start frame', h.pose(*start, frame='base_link'), h.pose(*goal), 'frame'),
        # The request's tolerance is capped at goal_tolerance (0.25 m): 5 m cannot reach.
        ('tolerance capped', h.pose(*start), h.pose(*deep), 'in an obstacle'),
        ('tolerance 0', h.pose(*start), h.pose(*shallow), 'in an obstacle'),
    ]
    for name, s, g, reason in failures:
        seen = len(h.log.records)
        tolerance = 5.0 if name == 'tolerance capped' else 0.0
        msg = h.get_plan(s, g, tolerance)
        assert len(msg.poses) == 0, name
        new = h.log.texts(seen)
        assert any(reason in m for m in new), (name, new)
    # Within the request's tolerance the goal snaps to free space.
    msg = h.get_plan(h.pose(*start), h.pose(*shallow), 0.15)
    end = msg_to_points(msg)[-1]
    assert 0.0 < np.hypot(*(end - shallow)) <= 0.15 and inflated.is_free(end[None])[0]
    # NaN tolerance is refused; the service keeps answering afterwards.
    assert len(h.get_plan(h.pose(*start), h.pose(*goal), math.nan).poses) == 0
    check_plan(h.get_plan(h.pose(*start), h.pose(*goal)), inflated, start, goal, 0.0)


def test_get_plan_waits_for_a_map_that_comes_within_map_wait(ros, executor):
    h = Harness(ros, executor, goal_tolerance=0.1, map_wait=30.0)
    assert spin_until(executor, h.plan_client.service_is_ready)
    future = h.plan_client.call_async(GetPlan.Request(start=h.pose(1.0, 1.0),
                                                      goal=h.pose(4.0, 1.0)))
    assert not spin_until(executor, future.done, timeout=1.0), 'answered before the map'
    grid = room_map()
    h.publish_world(grid, build_prm(grid, 600, k=10, robot_radius=RADIUS, seed=1))
    assert spin_until(executor, future.done, timeout=10.0)
    check_plan(future.result().plan, grid.inflate(RADIUS), (1.0, 1.0), (4.0, 1.0), 0.0)


def test_get_plan_before_a_map_and_while_goals_stream(ros, executor):
    h = Harness(ros, executor, goal_tolerance=0.1, map_wait=0.5)
    seen = len(h.log.records)
    t0 = time.monotonic()
    assert len(h.get_plan(h.pose(1.0, 1.0), h.pose(4.0, 1.0)).poses) == 0
    assert time.monotonic() - t0 >= 0.5    # it waited map_wait for a map
    assert any('no map' in m for m in h.log.texts(seen))
    grid = room_map()
    h.publish_world(grid, build_prm(grid, 600, k=10, robot_radius=RADIUS, seed=1))
    h.set_odom(1.0, 1.0)
    inflated = grid.inflate(RADIUS)
    # Requests and goals interleaved: every request answered, every goal planned.
    client = h.plan_client
    futures = []
    for i in range(10):
        h.send_goal(4.0 + 0.05 * i, 1.5)
        futures.append(client.call_async(GetPlan.Request(
            start=h.pose(0.6, 0.6), goal=h.pose(2.0, 0.5 + 0.2 * i))))
        h.wait_plan(ends_at(4.0 + 0.05 * i, 1.5))
    assert spin_until(executor, lambda: all(f.done() for f in futures))
    for i, f in enumerate(futures):
        check_plan(f.result().plan, inflated, (0.6, 0.6), (2.0, 0.5 + 0.2 * i), 0.0)


def test_get_plan_answers_while_the_node_spins_and_keeps_serving_topics(ros, executor):
    # planner_node spun by SingleThreadedExecutor.spin() on a thread of its own, as the
    # stack runs it: a pending request's coroutine must not hold back the node's other
    # callbacks (in the default mutually exclusive group it held back even the guard
    # condition that resumes it, and the second request never got an answer).
    from rclpy.executors import SingleThreadedExecutor
    h = Harness(ros, executor, goal_tolerance=0.1)
    grid = room_map()
    h.publish_world(grid, build_prm(grid, 600, k=10, robot_radius=RADIUS, seed=1))
    h.set_odom(1.0, 1.0)
    executor.remove_node(h.planner)
    own = SingleThreadedExecutor()
    own.add_node(h.planner)
    thread = threading.Thread(target=own.spin, daemon=True)
    thread.start()
    try:
        slow_down(h.planner, 0.5)
        inflated = grid.inflate(RADIUS)
        for i in range(3):
            future = h.plan_client.call_async(GetPlan.Request(
                start=h.pose(0.6, 0.6), goal=h.pose(2.0, 0.6 + 0.2 * i)))
            # While the worker plans, the node still takes goals.
            seq = h.planner._goal_seq
            h.send_goal(4.0 + 0.1 * i, 1.5)
            assert spin_until(executor, lambda: h.planner._goal_seq > seq, timeout=0.4)
            assert spin_until(executor, future.done, timeout=5.0), f'request {i} unanswered'
            check_plan(future.result().plan, inflated, (0.6, 0.6), (2.0, 0.6 + 0.2 * i), 0.0)
    finally:
        own.shutdown(timeout_sec=2.0)
        thread.join(timeout=2.0)
        own.remove_node(h.planner)
        h.planner.destroy_node()


def test_a_pose_in_a_foreign_frame_is_never_the_start(ros, executor):
    """REP 105: odometry is no map pose, whatever frame it claims; nor is an odom-frame fix."""
    h = Harness(ros, executor, goal_tolerance=0.1)
    grid = room_map()
    inflated = grid.inflate(RADIUS)
    h.publish_world(grid, build_prm(grid, 600, k=10, robot_radius=RADIUS, seed=1))
    h.set_odom(1.0, 1.0)
    # An odom-frame pose on amcl_pose, then odometry that claims the map frame with a
    # drifted pose: both are dropped, and the plan still starts where the robot is.
    h.amcl_pub.publish(pose_message(PoseWithCovarianceStamped, 'odom', 3.0, 1.5, 0.0,
                                    h.stamp()))
    assert spin_until(executor, lambda: h.robot_pose() is not None
                      and h.planner.dropped['amcl_pose'] == 1)
    h.odom_pub.publish(pose_message(Odometry, 'map', 3.0, 1.5, 0.0, h.stamp()))
    assert spin_until(executor, lambda: h.robot_pose() is not None
                      and h.planner.dropped['odom'] == 1)
    texts = h.log.texts()
    assert any('dropped amcl_pose: foreign frame: "odom", expected "map"' in m for m in texts)
    assert any('dropped odom: foreign frame: "map", expected "odom"' in m for m in texts)
    goal = (4.0, 1.5)
    h.send_goal(*goal)
    check_plan(h.wait_plan(ends_at(*goal)), inflated, (1.0, 1.0), goal, 0.0)
