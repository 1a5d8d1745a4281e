"""Fuzz every node at its boundary: generated malformed messages, service calls, parameters.

Each node runs in-process on a private executor with a driver node that publishes
hypothesis-generated messages on every topic the node subscribes (NaN/inf, huge values,
wrong lengths, foreign and weird frame_ids, empty messages, floods), calls its services
with generated requests and sets generated bad parameters through the parameter service.
After each batch the driver sends good input and waits for the good output. A case fails
as a crash (an exception out of spin, a dead worker thread or context, an internal error
logged by a worker guard), a hang (no answer within the deadline) or a wrong output
(NaN in cmd_vel, a plan through an obstacle, a half-built message, a bad parameter taken).

    python benchmarks/fuzz.py                  # >= 10,000 cases over all nodes
    python benchmarks/fuzz.py --cases 3000 --nodes planner_node controller_node

Each node runs in a child process (a blocked executor cannot stop the others); the table
lists cases per node and category; benchmarks/results/fuzz.json keeps it with every
failure's message. test/test_zz_fuzz.py runs the same campaigns, bounded, in ``make test``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path as FilePath

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

ROOT = FilePath(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

from builtin_interfaces.msg import Time as TimeMsg  # noqa: E402
from geometry_msgs.msg import (Pose, PoseArray, PoseStamped, PoseWithCovarianceStamped,  # noqa: E402,E501
                               Twist)
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg  # noqa: E402
from nav_msgs.msg import Odometry, Path  # noqa: E402
from nav_msgs.srv import GetPlan, LoadMap  # noqa: E402
from rcl_interfaces.msg import Log  # noqa: E402
from rcl_interfaces.srv import SetParameters, SetParametersAtomically  # noqa: E402
from rclpy.logging import LoggingSeverity  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import LaserScan  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String, UInt32  # noqa: E402
from std_srvs.srv import Empty  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from mdp_planner.core.occupancy import OccupancyGrid  # noqa: E402
from mdp_planner.core.roadmap import build_prm  # noqa: E402
from mdp_planner.nodes.conversions import (grid_to_msg, msg_to_points, path_to_msg,  # noqa: E402
                                           roadmap_to_markers, yaw_to_quaternion)
from mdp_planner.nodes.qos import LATCHED, RELIABLE, SENSOR  # noqa: E402
from mdp_planner.nodes.validation import (check_laser_scan, check_odometry, check_path,  # noqa: E402,E501
                                          check_pose_array, check_pose_stamped,
                                          check_pose_with_covariance_stamped,
                                          check_roadmap_markers, check_twist)

RESULTS = ROOT / 'benchmarks' / 'results' / 'fuzz.json'
ANSWER_DEADLINE = 10.0  # [s wall] good input must get its good output within this
SETTLE = 0.05           # [s wall] spun after a batch before the good input goes out
FLOOD = 200             # copies of one message in a flood
RESOLUTION = 0.05       # [m/cell] of the fuzz room
RADIUS = 0.2            # [m] robot radius the planner inflates by (its default)
START = (0.6, 0.6)      # [m] free in the room, > RADIUS from every wall
GOALS = ((3.4, 2.4), (3.4, 0.6))
# A logged error naming an exception class is a worker guard that caught a bug.
QUIET = True  # silence the nodes' own log lines (thousands of drops)
INTERNAL = re.compile(r'\b[A-Z]\w*(Error|Exception)\b|Traceback|failed:')


# ====================================================================== values
NAN, INF = math.nan, math.inf
SPECIAL = [NAN, INF, -INF, 1e308, -1e308, 3.4e38, -3.4e38, 1e19, -1e19, 1e6, -1e6,
           0.0, -0.0, 5e-324, 1e-300, 1e-30]
FRAMES = ['', 'map', 'odom', 'base_link', 'base_scan', '/map', 'map\n', 'map ', ' map',
          'ma\tp', 'x' * 10_000, 'карта', 'map\x7f', '../map', 'world', '\n', '*', 'Map']


def floats():
    """Any float64, weighted to the values that break arithmetic."""
    return st.sampled_from(SPECIAL) | st.floats(allow_nan=True, allow_infinity=True)


def sane():
    """Finite values in the range a message usually holds, for the fields left alone."""
    return st.floats(-10.0, 10.0)


def frames():
    """frame_id strings: ours, foreign ones, newlines, 10,000 characters, any text."""
    return st.sampled_from(FRAMES) | st.text(max_size=12)


def stamps():
    """Header stamps, nanosec beyond 1e9 included (rclpy's Time refuses those)."""
    secs = st.sampled_from([0, -1, 2**31 - 1, -2**31, 1]) | st.integers(-2**31, 2**31 - 1)
    nanos = st.sampled_from([0, 999_999_999, 10**9, 2**32 - 1]) | st.integers(0, 2**32 - 1)
    return st.builds(lambda s, n: TimeMsg(sec=s, nanosec=n), secs, nanos)


def float_lists(max_len=40):
    """Lists of floats: short random ones, or long ones of a repeated value."""
    lengths = st.sampled_from([0, 1, 2, 35, 36, 37, 180, 359, 360, 361, 720])
    return (st.lists(floats(), max_size=max_len)
            | st.builds(lambda n, v: [v] * n, lengths, floats()))


def covariances():
    """36-value covariances with one generated entry."""
    return st.builds(lambda v, i: [0.0] * i + [v] + [0.0] * (35 - i), floats(),
                     st.integers(0, 35))


def poses(n_max=6):
    """A list of generated geometry_msgs/Pose (finite, huge or not finite)."""
    def pose(x, y, q):
        p = Pose()
        p.position.x, p.position.y = x, y
        p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = q
        return p
    quats = st.sampled_from([(0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, INF, 1.0),
                             (NAN, 0.0, 0.0, 1.0), (0.0, 0.0, 0.7071, 0.7071)]) | st.tuples(
                                 floats(), floats(), floats(), floats())
    return st.lists(st.builds(pose, floats() | sane(), floats() | sane(), quats),
                    max_size=n_max)


def _assign(msg, path, value):
    """Set the dotted ``path`` of ``msg``; False when the message type refuses the value."""
    *parents, last = path.split('.')
    target = msg
    for name in parents:
        target = getattr(target, name)
    try:
        setattr(target, last, value)
    except (AssertionError, TypeError, ValueError, OverflowError):
        return False
    return True


@st.composite
def mutated(draw, base, fields, max_changes=3):
    """A good message from ``base()`` with 1..max_changes of ``fields`` (path, strategy) set."""
    msg = base()
    chosen = draw(st.lists(st.sampled_from(fields), min_size=1, max_size=max_changes,
                           unique_by=lambda f: f[0]))
    for path, strategy in chosen:
        _assign(msg, path, draw(strategy))
    return msg


def messages(cls, base, fields):
    """Malformed ``cls`` messages: mostly mutated good ones, some empty (all defaults)."""
    return st.one_of(st.builds(cls), mutated(base, fields), mutated(base, fields, 6))


def header_fields(prefix='header'):
    """Mutations of a header: frame_id and stamp."""
    return [(f'{prefix}.frame_id', frames()), (f'{prefix}.stamp', stamps())]


def point_fields(prefix):
    """Mutations of the x, y, z of a Point or Vector3 at ``prefix``."""
    return [(f'{prefix}.{a}', floats()) for a in 'xyz']


def quat_fields(prefix):
    """Mutations of the x, y, z, w of a Quaternion at ``prefix``."""
    return [(f'{prefix}.{a}', floats()) for a in 'xyzw']


# ====================================================================== good messages
def room_grid(toggle=None) -> OccupancyGrid:
    """4 m x 3 m: border walls, a block in the middle; ``toggle`` flips one inner cell."""
    data = np.zeros((60, 80), np.int8)
    data[[0, -1], :] = 100
    data[:, [0, -1]] = 100
    data[25:35, 35:45] = 100
    if toggle is not None:
        data[5 + toggle % 3, 70] = 100
    return OccupancyGrid(data, RESOLUTION, (0.0, 0.0, 0.0))


def now(node):
    """``node``'s clock now, as a builtin_interfaces/Time."""
    return node.get_clock().now().to_msg()


def pose_msg(cls, frame, x, y, yaw=0.0, stamp=None):
    """A ``cls`` (Odometry, PoseStamped, PoseWithCovarianceStamped) at (x, y [m], yaw [rad])."""
    msg = cls()
    msg.header.frame_id = frame
    if stamp is not None:
        msg.header.stamp = stamp
    pose = msg.pose.pose if hasattr(msg.pose, 'pose') else msg.pose
    pose.position.x, pose.position.y = float(x), float(y)
    pose.orientation = yaw_to_quaternion(yaw)
    if isinstance(msg, Odometry):
        msg.child_frame_id = 'base_link'
    return msg


def scan_msg(n=360, value=INF):
    """A good full-circle LaserScan of ``n`` beams, every range ``value`` [m]."""
    msg = LaserScan()
    msg.header.frame_id = 'base_scan'
    msg.angle_min, msg.angle_increment = 0.0, 2 * math.pi / n
    msg.angle_max = msg.angle_increment * (n - 1)
    msg.range_min, msg.range_max = 0.12, 3.5
    msg.ranges = [value] * n
    return msg


def scan_strategy():
    """Malformed LaserScans: angles, limits, lengths, ranges and frames."""
    fields = header_fields() + [(f, floats()) for f in (
        'angle_min', 'angle_max', 'angle_increment', 'time_increment', 'scan_time',
        'range_min', 'range_max')] + [('ranges', float_lists()), ('intensities', float_lists())]
    return messages(LaserScan, lambda: scan_msg(value=2.0), fields)


def odom_strategy():
    """Malformed Odometry: frames, stamps, poses, quaternions, twists, covariances."""
    fields = (header_fields() + [('child_frame_id', frames())]
              + point_fields('pose.pose.position') + quat_fields('pose.pose.orientation')
              + [('pose.covariance', covariances()), ('twist.covariance', covariances())]
              + point_fields('twist.twist.linear') + point_fields('twist.twist.angular'))
    return messages(Odometry, lambda: pose_msg(Odometry, 'odom', *START), fields)


def pose_stamped_strategy(frame='map'):
    """Malformed PoseStamped goals."""
    fields = header_fields() + point_fields('pose.position') + quat_fields('pose.orientation')
    return messages(PoseStamped, lambda: pose_msg(PoseStamped, frame, *GOALS[0]), fields)


def pwcs_strategy(frame='map'):
    """Malformed PoseWithCovarianceStamped (amcl_pose, initialpose)."""
    fields = (header_fields() + point_fields('pose.pose.position')
              + quat_fields('pose.pose.orientation') + [('pose.covariance', covariances())])
    return messages(PoseWithCovarianceStamped,
                    lambda: pose_msg(PoseWithCovarianceStamped, frame, *START), fields)


def _path_poses(frame_strategy):
    def build(ps, frame):
        out = []
        for p in ps:
            s = PoseStamped()
            s.header.frame_id = frame
            s.pose = p
            out.append(s)
        return out
    return st.builds(build, poses(), frame_strategy)


def path_strategy():
    """Malformed Paths: frames, per-pose frames, non-finite or huge poses, empty."""
    base = lambda: path_to_msg(np.array([START, GOALS[1]]), 'map', TimeMsg())  # noqa: E731
    fields = header_fields() + [('poses', _path_poses(st.just('map') | frames())),
                                ('poses', st.just([]))]
    return messages(Path, base, fields)


def grid_strategy(good):
    """Malformed OccupancyGrids near ``good``: sizes, lengths, values, resolution, origin."""
    def data(kind, n, v):
        return {'short': [0] * max(n - 1, 0), 'long': [0] * (n + 1), 'values': [v] * n,
                'empty': []}[kind]
    n = good.width * good.height
    fields = header_fields() + [
        ('info.resolution', floats()),
        ('info.width', st.sampled_from([0, 1, 2**32 - 1, 100_000]) | st.integers(0, 2**32 - 1)),
        ('info.height', st.sampled_from([0, 1, 2**32 - 1, 100_000]) | st.integers(0, 2**32 - 1)),
        ('data', st.builds(data, st.sampled_from(['short', 'long', 'values', 'empty']),
                           st.just(n), st.integers(-128, 127))),
    ] + point_fields('info.origin.position') + quat_fields('info.origin.orientation')
    return messages(OccupancyGridMsg, lambda: grid_to_msg(good, 'map', TimeMsg()), fields)


def roadmap_strategy(nodes, edges):
    """Roadmap MarkerArrays that break DESIGN.md's contract one way or another."""
    def build(op, value, index, frame):
        msg = roadmap_to_markers(nodes, edges, 'map', TimeMsg())
        node_m = next(m for m in msg.markers if m.ns == 'nodes')
        edge_m = next(m for m in msg.markers if m.ns == 'edges')
        i = index % len(node_m.points)
        if op == 'node_value':
            node_m.points[i].x = value
        elif op == 'edge_value':
            edge_m.points[index % len(edge_m.points)].y = value
        elif op == 'no_nodes':
            node_m.points = []
        elif op == 'no_edges':
            edge_m.points = []
        elif op == 'odd_edges':
            edge_m.points = edge_m.points[:-1]
        elif op == 'duplicate_node':
            node_m.points[i] = node_m.points[(i + 1) % len(node_m.points)]
        elif op == 'swap_ns':
            node_m.ns, edge_m.ns = 'edges', 'nodes'
        elif op == 'wrong_type':
            node_m.type = Marker.CUBE
        elif op == 'frame':
            node_m.header.frame_id = frame
        elif op == 'extra_nodes':
            msg.markers.append(node_m)
        elif op == 'empty':
            msg.markers = []
        elif op == 'one_node':
            node_m.points = node_m.points[:1]
            edge_m.points = []
        return msg
    ops = st.sampled_from(['node_value', 'edge_value', 'no_nodes', 'no_edges', 'odd_edges',
                           'duplicate_node', 'swap_ns', 'wrong_type', 'frame', 'extra_nodes',
                           'empty', 'one_node'])
    return st.builds(build, ops, floats(), st.integers(0, 10_000), frames())


def twist_strategy():
    """Twists with any float64 in each component."""
    fields = point_fields('linear') + point_fields('angular')
    return messages(Twist, Twist, fields)


def pose_array_strategy():
    """Generated poses and frames in a PoseArray."""
    fields = [('header.frame_id', frames()), ('poses', poses())]
    return messages(PoseArray, PoseArray, fields)


def walkers_strategy():
    """Float64MultiArray walkers: wrong lengths, non-finite values, odd layouts."""
    def build(data, dims):
        msg = Float64MultiArray()
        msg.data = data
        msg.layout.dim = [MultiArrayDimension(label='d', size=s, stride=s) for s in dims]
        return msg
    data = st.lists(floats() | sane(), max_size=12) | st.builds(
        lambda v: [1.0, 1.0, 2.0, 1.0, v], floats())
    dims = st.lists(st.integers(0, 2**32 - 1) | st.sampled_from([0, 1, 5]), max_size=3)
    return st.builds(build, data, dims)


def log_strategy(planner_logger='planner_node'):
    """rcl_interfaces/Log lines on /rosout, some in the planner's name."""
    return st.builds(lambda level, name, text: Log(level=level, name=name, msg=text),
                     st.sampled_from([10, 20, 30, 40, 50]) | st.integers(0, 255),
                     st.sampled_from([planner_logger, '', 'x' * 10_000]) | st.text(max_size=10),
                     st.sampled_from(['no plan', '', 'x' * 10_000, '\n\x00']) | st.text())


# ====================================================================== parameters
FRAME_PARAMS = ('frame_id', 'pose_topic', 'map_topic', 'planner_node_name')
PATH_PARAMS = ('yaml_filename', 'keepout_filename')
SKIP_PARAMS = ('model_path',)  # a missing model falls back to pure pursuit (documented)


def bad_values(spec):
    """Values that ``spec`` (a parameters.Param) must reject, as a list of candidates."""
    d = spec.default
    out = []
    if isinstance(d, bool):
        out += [1, 0.0, 'true', [True]]
    elif isinstance(d, (int, float)):
        out += ['lots', True, [1.0], '']
        if isinstance(d, int):
            out += [1.5, NAN]
        else:
            out += [NAN, INF, -INF]
        if spec.low is not None:
            out += [spec.low - 1 if isinstance(d, int) else
                    math.nextafter(float(spec.low), -INF), -1e308 if isinstance(d, float)
                    else -2**63]
        if spec.high is not None:
            out += [spec.high + 1 if isinstance(d, int) and spec.high < 2**63 - 1 else 1e308,
                    1e308 if isinstance(d, float) else 2**63 - 1]
    elif isinstance(d, str):
        out += [1, 2.5, True, ['map']]
        if spec.choices:
            out += ['', 'no such choice', spec.choices[0] + '\n', 'x' * 10_000]
        if spec.name in FRAME_PARAMS or spec.name.endswith('frame_id'):
            out += ['', '   ', 'map\nodom', 'x' * 100_000, 'ma p', 'map\x7f']
        if spec.name in PATH_PARAMS:
            out += ['/nonexistent/map.yaml', '/tmp', '/dev/null', 'x' * 10_000 + '.yaml']
    elif isinstance(d, (list, tuple)):
        out += ['lots', 1.0, True]
        if d and all(isinstance(v, float) for v in d):
            out += [[NAN] * len(d), [INF] * len(d), ['a'] * len(d), [], [1.0] * 99]
    return out


def parameter_cases(node):
    """(name, bad value, atomically with a good one?) strategies for every Param of ``node``."""
    specs = [s for s in node.params._specs.values() if s.name not in SKIP_PARAMS]
    cases = []
    for spec in specs:
        for value in bad_values(spec):
            if spec.read_only or _to_msg(spec.name, value) is not None:
                cases.append((spec.name, value))
        if spec.read_only:
            cases.append((spec.name, spec.default))  # read-only: any set is refused
    return st.tuples(st.sampled_from(cases), st.booleans())


def _to_msg(name, value):
    try:
        return Parameter(name, value=value).to_parameter_msg()
    except Exception:  # a value no ROS parameter type holds (mixed lists, 2**64)
        return None


# ====================================================================== harness
class Failure(Exception):
    """A fuzz finding: ``kind`` is crash, hang or wrong_output."""

    def __init__(self, kind, detail):
        super().__init__(f'{kind}: {detail}')
        self.kind, self.detail = kind, detail


class ErrorLog:
    """Stands in for a node's logger; keeps the error lines, forwards everything."""

    def __init__(self, logger):
        self.logger = logger
        self.errors = []

    def __getattr__(self, name):
        return getattr(self.logger, name)

    def error(self, msg, **kwargs):
        self.errors.append(msg)
        return self.logger.error(msg, **kwargs)


class Target:
    """One node under fuzz: its topics and services, output oracles and the good check."""

    name = ''
    threads = ()  # attribute names of the node's worker threads, which must stay alive

    def __init__(self, executor, domain_tag):
        import rclpy
        self.executor = executor
        self.io = rclpy.create_node(f'fuzz_driver_{self.name}_{domain_tag}')
        executor.add_node(self.io)
        self.wrong = []          # output violations seen by the oracles
        self.pubs = {}
        self.strategies = {}
        self.services = {}       # category -> (strategy, callable(request) -> None)

    # ---------------------------------------------------------------- set-up helpers
    def attach(self, node):
        self.node = node
        self.log = ErrorLog(node.get_logger())
        node.get_logger = lambda: self.log
        if QUIET:  # the wrapper still records the errors; the console stays readable
            self.log.logger.set_level(LoggingSeverity.FATAL)
        self.executor.add_node(node)
        self.param_client = self.io.create_client(
            SetParameters, f'{node.get_fully_qualified_name()}/set_parameters')
        self.atomic_client = self.io.create_client(
            SetParametersAtomically,
            f'{node.get_fully_qualified_name()}/set_parameters_atomically')
        self.strategies['parameters'] = parameter_cases(node)

    def topic(self, name, cls, qos, strategy):
        self.pubs[name] = self.io.create_publisher(cls, name, qos)
        self.strategies[name] = strategy

    def watch(self, name, cls, qos, oracle, inbox=None):
        """Check every message on ``name`` with ``oracle(msg)`` (a reason or None)."""
        def callback(msg):
            if inbox is not None:
                inbox.append(msg)
            try:
                reason = oracle(msg)
            except Exception as exc:  # the oracle's own failure is a wrong output too
                reason = f'{type(exc).__name__}: {exc}'
            if reason:
                self.wrong.append(f'{name}: {reason}: {_brief(msg, 300)}')
        self.io.create_subscription(cls, name, callback, qos)

    def connect(self, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not all(
                p.get_subscription_count() for p in self.pubs.values()):
            self.spin(0.05)
        for client in (self.param_client, self.atomic_client):
            client.wait_for_service(timeout_sec=5.0)

    # ---------------------------------------------------------------- spinning
    def spin(self, seconds):
        """Spin for ``seconds``; an exception out of a callback is a crash."""
        deadline = time.monotonic() + seconds
        while True:
            try:
                self.executor.spin_once(timeout_sec=min(0.02, max(seconds, 0.0)))
            except Exception as exc:
                raise Failure('crash', f'{type(exc).__name__} out of spin: {exc}\n'
                              f'{traceback.format_exc(limit=6)}') from None
            if time.monotonic() >= deadline:
                return

    def spin_until(self, predicate, timeout=ANSWER_DEADLINE, what='an answer'):
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                self.alive()
                if self.wrong:  # the answer came, wrong (a NaN command is no command)
                    raise Failure('wrong_output', self.wrong[0][:500])
                raise Failure('hang', f'no {what} within {timeout:g} s')
            self.spin(0.02)

    def call(self, client, request, what):
        future = client.call_async(request)
        self.spin_until(future.done, what=f'answer to {what}')
        return future.result()

    def alive(self):
        if not self.node.context.ok():
            raise Failure('crash', 'the context is shut down')
        for attr in self.threads:
            thread = getattr(self.node, attr)
            if not thread.is_alive():
                raise Failure('crash', f'worker thread {attr} died')
        internal = [e for e in self.log.errors if INTERNAL.search(e)]
        self.log.errors.clear()
        if internal:
            raise Failure('crash', f'internal error logged: {internal[0][:500]}')

    # ---------------------------------------------------------------- cases
    def categories(self):
        return sorted(self.strategies) + sorted(self.services)

    def batches(self):
        """Per category, a hypothesis strategy of one batch: {category: [case, ...]}."""
        options = {}
        for cat, strategy in sorted(self.strategies.items()):
            options[cat] = st.lists(strategy, min_size=1, max_size=5)
            if cat != 'parameters':
                options[f'flood:{cat}'] = st.lists(strategy, min_size=1, max_size=1)
        for cat, (strategy, _) in sorted(self.services.items()):
            options[cat] = st.lists(strategy, min_size=1, max_size=3)
        return options

    def run(self, category, cases):
        """Send one batch, then good input; raises Failure for a finding."""
        self.wrong.clear()
        topic = category.split(':', 1)[-1]
        if category.startswith('flood:'):
            for _ in range(FLOOD):
                self.pubs[topic].publish(cases[0])
            self.spin(SETTLE)
        elif category == 'parameters':
            for case in cases:
                self.set_bad_parameter(*case)
        elif category in self.services:
            for case in cases:
                self.services[category][1](case)
        else:
            for case in cases:
                self.pubs[topic].publish(case)
                self.spin(0.0)
        self.spin(SETTLE)
        self.alive()
        self.good(topic)
        self.spin(0.0)
        self.alive()
        if self.wrong:
            raise Failure('wrong_output', self.wrong[0][:500])

    def set_bad_parameter(self, case, atomic):
        name, value = case
        before = self.node.get_parameter(name).value
        if atomic:
            # One bad value beside a good one: neither may be applied.
            good = next(s for s in self.node.params._specs.values()
                        if not s.read_only and s.name != name)
            request = SetParametersAtomically.Request(parameters=[
                Parameter(good.name, value=self.node.get_parameter(good.name).value)
                .to_parameter_msg(), Parameter(name, value=value).to_parameter_msg()])
            results = [self.call(self.atomic_client, request, f'setting {name}').result]
        else:
            request = SetParameters.Request(parameters=[
                Parameter(name, value=value).to_parameter_msg()])
            results = self.call(self.param_client, request, f'setting {name}').results
        after = self.node.get_parameter(name).value
        shown = repr(value)[:80]
        if results[0].successful:
            self.node.set_parameters([Parameter(name, value=before)])  # one finding, once
            raise Failure('wrong_output', f'parameter {name}={shown} accepted')
        if not results[0].reason.strip():
            raise Failure('wrong_output', f'parameter {name}={shown} rejected without reason')
        if _differs(after, before):
            raise Failure('wrong_output', f'parameter {name}={shown} rejected but applied')

    def good(self, topic):
        raise NotImplementedError

    def close(self):
        # Logger levels are per name and process-wide: a later node of the same name (the
        # next test's map_node) must log as usual again.
        self.log.logger.set_level(LoggingSeverity.UNSET)
        for node in (self.node, self.io):
            self.executor.remove_node(node)
            node.destroy_node()


def _differs(a, b):
    try:
        return not np.array_equal(np.asarray(a, dtype=object), np.asarray(b, dtype=object))
    except Exception:
        return a != b


def plan_oracle(msg):
    """A reason when a published Path is not valid in the map frame."""
    return check_path(msg, 'map')


# ---------------------------------------------------------------------- planner_node
class PlannerTarget(Target):
    """planner_node: a valid goal gets a finite plan through free space after every batch."""

    name = 'planner_node'
    threads = ('_worker',)

    def __init__(self, executor, tag):
        super().__init__(executor, tag)
        from mdp_planner.nodes.planner_node import PlannerNode
        self.grid = room_grid()
        self.inflated = self.grid.inflate(RADIUS)
        self.roadmap = build_prm(self.grid, 300, k=8, robot_radius=RADIUS, seed=1)
        self.attach(PlannerNode(parameter_overrides=[Parameter('pose_source', value='topic')]))
        self.plans = []
        self.watch('plan', Path, LATCHED, plan_oracle, self.plans)
        self.topic('map', OccupancyGridMsg, LATCHED, grid_strategy(self.grid))
        self.topic('keepout_mask', OccupancyGridMsg, LATCHED, grid_strategy(self.grid))
        self.topic('roadmap', MarkerArray, LATCHED,
                   roadmap_strategy(self.roadmap.nodes, self.roadmap.edges))
        self.topic('odom', Odometry, RELIABLE, odom_strategy())
        self.topic('amcl_pose', PoseWithCovarianceStamped, LATCHED, pwcs_strategy())
        self.topic('initialpose', PoseWithCovarianceStamped, RELIABLE, pwcs_strategy())
        self.topic('goal_pose', PoseStamped, RELIABLE, pose_stamped_strategy())
        self.plan_client = self.io.create_client(GetPlan, 'get_plan')
        requests = st.builds(lambda s, g, t: GetPlan.Request(start=s, goal=g, tolerance=t),
                             pose_stamped_strategy(), pose_stamped_strategy(), floats())
        self.services['get_plan'] = (requests, self.bad_get_plan)
        self.connect()
        self.plan_client.wait_for_service(timeout_sec=5.0)
        self.turn = 0
        self.world()

    def world(self):
        gen = self.node.planner._gen
        before = dict(gen)
        self.pubs['map'].publish(grid_to_msg(self.grid, 'map', now(self.io)))
        self.pubs['roadmap'].publish(roadmap_to_markers(self.roadmap.nodes, self.roadmap.edges,
                                                        'map', now(self.io)))
        empty = OccupancyGridMsg()
        empty.header.frame_id = 'map'
        self.pubs['keepout_mask'].publish(empty)  # 0 x 0: no keepout
        self.spin_until(lambda: all(gen[k] > before[k] for k in ('map', 'roadmap')),
                        what='the good map and roadmap applied')

    def bad_get_plan(self, request):
        response = self.call(self.plan_client, request, 'get_plan')
        reason = check_path(response.plan, 'map')
        if reason:
            raise Failure('wrong_output', f'get_plan answered a bad plan: {reason}')
        self.check_free(response.plan, 'get_plan')

    def check_free(self, msg, what):
        pts = msg_to_points(msg)
        if len(pts) >= 2 and self.node.planner.grid is not None and self.node.planner.grid \
                .data.shape == self.grid.data.shape and not self.inflated.segments_free(
                    pts[:-1], pts[1:]).all() and self.node.planner.keepout is None:
            raise Failure('wrong_output', f'{what} crosses an obstacle: {pts.tolist()}')

    def good(self, topic):
        if topic in ('map', 'roadmap', 'keepout_mask'):
            self.world()
        stamp = now(self.io)
        self.pubs['odom'].publish(pose_msg(Odometry, 'odom', *START, stamp=stamp))
        self.pubs['amcl_pose'].publish(pose_msg(PoseWithCovarianceStamped, 'map', *START,
                                                stamp=stamp))
        loc = self.node.localization
        self.spin_until(lambda: loc.pose() is not None and np.allclose(loc.pose()[:2], START),
                        what='the good robot pose taken')
        self.turn += 1
        goal = GOALS[self.turn % 2]
        count = len(self.plans)
        self.pubs['goal_pose'].publish(pose_msg(PoseStamped, 'map', *goal, stamp=now(self.io)))
        self.spin_until(lambda: any(len(p.poses) and np.allclose(msg_to_points(p)[-1], goal)
                                    for p in self.plans[count:]), what='a plan to a good goal')
        plan = next(p for p in self.plans[count:] if len(p.poses))
        pts = msg_to_points(plan)
        if not np.allclose(pts[0], START) or not self.inflated.segments_free(
                pts[:-1], pts[1:]).all():
            raise Failure('wrong_output', f'good goal plan not from the start through free '
                          f'space: {pts.tolist()}')
        request = GetPlan.Request(start=pose_msg(PoseStamped, 'map', *START),
                                  goal=pose_msg(PoseStamped, 'map', *goal))
        response = self.call(self.plan_client, request, 'a good get_plan')
        if not len(response.plan.poses):
            raise Failure('wrong_output', 'a good get_plan got an empty plan')
        self.check_free(response.plan, 'good get_plan')
        del self.plans[:-1]


# ---------------------------------------------------------------------- controller_node
class ControllerTarget(Target):
    """controller_node: cmd_vel always finite and within limits; good input drives."""

    name = 'controller_node'

    def __init__(self, executor, tag):
        super().__init__(executor, tag)
        from mdp_planner.nodes.controller_node import ControllerNode
        self.attach(ControllerNode(parameter_overrides=[Parameter('pose_source',
                                                                  value='topic')]))
        self.cmds = []
        self.watch('cmd_vel', Twist, RELIABLE, self.cmd_oracle, self.cmds)
        self.topic('route', Path, LATCHED, path_strategy())
        self.topic('plan', Path, LATCHED, path_strategy())
        self.topic('odom', Odometry, RELIABLE, odom_strategy())
        self.topic('scan', LaserScan, SENSOR, scan_strategy())
        self.topic('amcl_pose', PoseWithCovarianceStamped, LATCHED, pwcs_strategy())
        self.connect()

    def cmd_oracle(self, msg):
        p = self.node.params
        return check_twist(msg, p['max_linear_speed'] + 1e-9, p['max_angular_speed'] + 1e-9)

    def good(self, topic):
        # A goal as the stack gives one: planner_node's plan, then decision_node's route. An
        # empty plan (a case of the plan category) stops the robot until the next plan.
        route = path_to_msg(np.array([START, (START[0] + 2.0, START[1])]), 'map', now(self.io))
        self.pubs['plan'].publish(route)
        self.pubs['route'].publish(route)
        count = len(self.cmds)

        def driving():
            stamp = now(self.io)
            self.pubs['odom'].publish(pose_msg(Odometry, 'odom', *START, stamp=stamp))
            self.pubs['amcl_pose'].publish(pose_msg(PoseWithCovarianceStamped, 'map', *START,
                                                    stamp=stamp))
            self.pubs['scan'].publish(scan_msg())
            return any(c.linear.x > 0.0 for c in self.cmds[count:])
        self.spin_until(driving, what='a forward cmd_vel for a good route, odom and scan')
        del self.cmds[:]


# ---------------------------------------------------------------------- decision_node
NODES = np.array([[0.6, 0.6], [1.6, 0.6], [2.6, 0.6], [3.4, 0.6], [1.6, 2.4], [3.4, 2.4]])
EDGES = np.array([[0, 1], [1, 2], [2, 3], [0, 4], [4, 5], [3, 5]])
PLANS = (np.array([[0.6, 0.6], [2.1, 0.6], [3.4, 0.6]]),
         np.array([[0.6, 0.6], [1.6, 2.4], [3.4, 2.4]]))


class DecisionTarget(Target):
    """decision_node: a good plan and pose give a finite route after every batch."""

    name = 'decision_node'
    threads = ('_worker',)

    def __init__(self, executor, tag):
        super().__init__(executor, tag)
        from mdp_planner.nodes.decision_node import DecisionNode
        self.attach(DecisionNode(parameter_overrides=[Parameter('pose_source', value='topic')]))
        self.routes = []
        self.watch('route', Path, RELIABLE, plan_oracle, self.routes)
        self.watch('decision_status', String, RELIABLE,
                   lambda m: None if isinstance(json.loads(m.data), dict) else 'not an object')
        self.watch('edge_beliefs', MarkerArray, LATCHED, self.beliefs_oracle)
        free = OccupancyGrid(np.zeros((60, 80), np.int8), RESOLUTION, (0.0, 0.0, 0.0))
        self.grid = free
        self.topic('roadmap', MarkerArray, LATCHED, roadmap_strategy(NODES, EDGES))
        self.topic('map', OccupancyGridMsg, LATCHED, grid_strategy(free))
        self.topic('plan', Path, LATCHED, path_strategy())
        self.topic('odom', Odometry, RELIABLE, odom_strategy())
        self.topic('scan', LaserScan, SENSOR, scan_strategy())
        self.topic('amcl_pose', PoseWithCovarianceStamped, LATCHED, pwcs_strategy())
        self.connect()
        self.turn = 0
        self.world()

    @staticmethod
    def beliefs_oracle(msg):
        for m in msg.markers:
            if not all(math.isfinite(v) for p in m.points for v in (p.x, p.y, p.z)):
                return 'non-finite edge_beliefs point'
        return None

    def world(self):
        self.pubs['roadmap'].publish(roadmap_to_markers(NODES, EDGES, 'map', now(self.io)))
        self.pubs['map'].publish(grid_to_msg(self.grid, 'map', now(self.io)))

    def good(self, topic):
        if topic in ('roadmap', 'map'):
            self.world()
        stamp = now(self.io)
        self.pubs['amcl_pose'].publish(pose_msg(PoseWithCovarianceStamped, 'map', *START,
                                                stamp=stamp))
        self.pubs['odom'].publish(pose_msg(Odometry, 'odom', *START, stamp=stamp))
        self.turn += 1
        plan = PLANS[self.turn % 2]
        count = len(self.routes)
        self.pubs['plan'].publish(path_to_msg(plan, 'map', now(self.io)))

        def routed():
            # odometry keeps coming, as from a robot; a route for this plan must follow
            self.pubs['odom'].publish(pose_msg(Odometry, 'odom', *START, stamp=now(self.io)))
            return any(len(r.poses) and np.allclose(msg_to_points(r)[-1], plan[-1], atol=0.05)
                       for r in self.routes[count:])
        self.spin_until(routed, what='a route for a good plan')
        del self.routes[:-1]


# ---------------------------------------------------------------------- sim_node
class SimTarget(Target):
    """sim_node: odom, scan, amcl_pose and walker_poses always valid; good cmd_vel drives."""

    name = 'sim_node'
    threads = ('_thread',)

    def __init__(self, executor, tag):
        super().__init__(executor, tag)
        from mdp_planner.nodes.sim_node import SimNode
        params = dict(start_pose=[START[0], START[1], 0.0], real_time_factor=0.0,
                      max_real_time_factor=5.0, pose_rate=50.0)
        self.attach(SimNode(parameter_overrides=[Parameter(k, value=v)
                                                 for k, v in params.items()]))
        self.odom = []
        self.watch('odom', Odometry, RELIABLE, lambda m: check_odometry(m, 'odom'), self.odom)
        self.watch('scan', LaserScan, SENSOR, lambda m: check_laser_scan(m, 'base_scan'))
        self.watch('amcl_pose', PoseWithCovarianceStamped, LATCHED,
                   lambda m: check_pose_with_covariance_stamped(m, 'map'))
        self.watch('walker_poses', PoseArray, RELIABLE, lambda m: check_pose_array(m, 'map'))
        self.grid = room_grid()
        self.topic('cmd_vel', Twist, RELIABLE, twist_strategy())
        self.topic('blockers', PoseArray, RELIABLE, pose_array_strategy())
        self.topic('walkers', Float64MultiArray, RELIABLE, walkers_strategy())
        self.topic('map', OccupancyGridMsg, LATCHED, grid_strategy(self.grid))
        self.reset_client = self.io.create_client(Empty, 'reset')
        self.services['reset'] = (st.builds(Empty.Request), lambda r: self.call(
            self.reset_client, r, 'reset'))
        self.connect()
        self.reset_client.wait_for_service(timeout_sec=5.0)
        self.world()

    def world(self):
        self.pubs['map'].publish(grid_to_msg(self.grid, 'map', now(self.io)))
        self.spin_until(lambda: self.node.world is not None and self.node._grid is not None
                        and self.node._grid.data.shape == self.grid.data.shape,
                        what='the world built from the good map')

    def good(self, topic):
        if topic == 'map':
            before = self.node.world
            self.pubs['map'].publish(grid_to_msg(self.grid, 'map', now(self.io)))
            self.spin_until(lambda: self.node.world is not before,
                            what='the world rebuilt from the good map')
        if topic == 'blockers':
            self.pubs['blockers'].publish(PoseArray())
        if topic == 'walkers':
            self.pubs['walkers'].publish(Float64MultiArray())
        self.call(self.reset_client, Empty.Request(), 'reset')
        count = len(self.odom)
        cmd = Twist()
        cmd.linear.x = 0.2

        def moving():
            self.pubs['cmd_vel'].publish(cmd)
            return any(o.twist.twist.linear.x > 0.02 for o in self.odom[count:])
        self.spin_until(moving, what='odometry moving for a good cmd_vel')
        self.pubs['cmd_vel'].publish(Twist())
        del self.odom[:]


# ---------------------------------------------------------------------- map_node
class MapTarget(Target):
    """map_node on a map topic: a valid roadmap for every good map after bad ones."""

    name = 'map_node'
    threads = ()

    def __init__(self, executor, tag):
        super().__init__(executor, tag)
        from mdp_planner.nodes.map_node import MapNode
        params = dict(map_source='topic', map_topic='fuzz_map', n_samples_by_area=False,
                      n_samples=40, use_cache=False, min_rebuild_period=0.0)
        self.attach(MapNode(parameter_overrides=[Parameter(k, value=v)
                                                 for k, v in params.items()]))
        self.roadmaps = []
        self.watch('roadmap', MarkerArray, LATCHED,
                   lambda m: check_roadmap_markers(m, 'map'), self.roadmaps)
        self.topic('fuzz_map', OccupancyGridMsg, LATCHED, grid_strategy(room_grid()))
        self.connect()
        self.turn = 0

    def good(self, topic):
        self.turn += 1
        grid = room_grid(self.turn)
        count = len(self.roadmaps)
        self.pubs['fuzz_map'].publish(grid_to_msg(grid, 'map', now(self.io)))

        def built():
            self.spin(0.0)
            return len(self.roadmaps) > count and self.node.grid is not None and np.array_equal(
                self.node.grid.data, grid.data)
        self.spin_until(built, what='a roadmap for a good map')
        nodes = np.array([(p.x, p.y) for m in self.roadmaps[-1].markers if m.ns == 'nodes'
                          for p in m.points]).reshape(-1, 2)
        if len(nodes) and not grid.inflate(RADIUS).is_free(nodes).all():
            raise Failure('wrong_output', 'a roadmap node in an obstacle')
        del self.roadmaps[:-1]


class MapFileTarget(Target):
    """map_node on files: load_map and file parameters with generated bad files."""

    name = 'map_node_file'
    threads = ()

    def __init__(self, executor, tag):
        super().__init__(executor, tag)
        from mdp_planner.nodes.map_node import MapNode
        self.tmp = tempfile.mkdtemp(prefix='fuzz_maps_')
        self.good_yaml = room_grid().to_yaml(os.path.join(self.tmp, 'room.yaml'))
        params = dict(yaml_filename=self.good_yaml, n_samples_by_area=False, n_samples=40,
                      use_cache=False)
        self.attach(MapNode(parameter_overrides=[Parameter(k, value=v)
                                                 for k, v in params.items()]))
        self.load_client = self.io.create_client(LoadMap, 'map_node/load_map')
        self.services['load_map'] = (self.map_urls(), self.bad_load)
        self.connect()
        self.load_client.wait_for_service(timeout_sec=5.0)
        self.count = 0

    def map_urls(self):
        fields = {'image': st.sampled_from(['', 'missing.pgm', '/dev/null', 'room.yaml',
                                            '/tmp', 'x' * 5000]),
                  'resolution': floats() | st.sampled_from(['a', None, [], {}]),
                  'origin': st.lists(floats(), max_size=4) | st.sampled_from(['0', None]),
                  'negate': st.sampled_from([0, 1, 2, -1, 'yes', None]),
                  'occupied_thresh': floats(), 'free_thresh': floats(),
                  'mode': st.sampled_from(['trinary', 'scale', 'raw', 'bogus', '', None])}
        files = st.builds(self.write_yaml, st.dictionaries(
            st.sampled_from(sorted(fields)), st.none(), min_size=1, max_size=4).flatmap(
                lambda keys: st.fixed_dictionaries({k: fields[k] for k in keys})),
            st.sampled_from(['fields', 'text', 'deep']), st.text(max_size=200))
        plain = st.sampled_from(['', '/nonexistent.yaml', '/tmp', '/dev/null', 'x' * 10_000,
                                 'map\n.yaml', '/etc/hostname'])
        return st.builds(lambda url: LoadMap.Request(map_url=url), files | plain)

    def write_yaml(self, changes, kind, text):
        import yaml
        with open(self.good_yaml) as f:
            doc = yaml.safe_load(f)
        self.count += 1
        path = os.path.join(self.tmp, f'fuzz_{self.count % 50}.yaml')
        if kind == 'text':
            body = text
        elif kind == 'deep':
            body = 'image: ' + '[' * 2000 + ']' * 2000 + '\n'
        else:
            doc.update({k: v for k, v in changes.items()})
            doc['image'] = os.path.join(os.path.dirname(self.good_yaml), doc['image']) \
                if doc.get('image') == 'room.pgm' else doc.get('image')
            body = yaml.safe_dump(doc)
        with open(path, 'w') as f:
            f.write(body)
        return path

    def bad_load(self, request):
        response = self.call(self.load_client, request, 'load_map')
        if response.result == LoadMap.Response.RESULT_SUCCESS:
            w, h = response.map.info.width, response.map.info.height
            if w * h == 0 or len(response.map.data) != w * h:
                raise Failure('wrong_output', 'load_map succeeded with a half-built map')

    def good(self, topic):
        response = self.call(self.load_client, LoadMap.Request(map_url=self.good_yaml),
                             'a good load_map')
        if response.result != LoadMap.Response.RESULT_SUCCESS:
            raise Failure('wrong_output', f'a good load_map failed: result {response.result}')


# ---------------------------------------------------------------------- navigator_node
class NavigatorTarget(Target):
    """navigator_node: a valid goal goes out on goal_pose after every batch."""

    name = 'navigator_node'

    def __init__(self, executor, tag):
        super().__init__(executor, tag)
        from rclpy.action import ActionClient

        from mdp_planner.nodes.navigator_node import NavigateToPose, NavigatorNode
        self.NavigateToPose = NavigateToPose
        self.attach(NavigatorNode(parameter_overrides=[Parameter('pose_source',
                                                                 value='topic')]))
        self.sent = set()  # hashes of our own messages: a flood is heard back for a while
        self.goals = []
        self.topic('goal_pose', PoseStamped, RELIABLE, pose_stamped_strategy())
        self.topic('plan', Path, LATCHED, path_strategy())
        self.topic('route', Path, LATCHED, path_strategy())
        self.topic('odom', Odometry, RELIABLE, odom_strategy())
        self.topic('cmd_vel', Twist, RELIABLE, twist_strategy())
        self.topic('collisions', UInt32, RELIABLE, st.builds(
            UInt32, data=st.sampled_from([0, 1, 2**32 - 1]) | st.integers(0, 2**32 - 1)))
        self.topic('/rosout', Log, RELIABLE, log_strategy())
        self.topic('amcl_pose', PoseWithCovarianceStamped, LATCHED, pwcs_strategy())
        self.watch('goal_pose', PoseStamped, RELIABLE, self.ours(check_pose_stamped),
                   self.goals)
        self.watch('plan', Path, LATCHED, self.ours(check_path))
        self.watch('route', Path, RELIABLE, self.ours(check_path))
        self.action = ActionClient(self.io, NavigateToPose, 'navigate_to_pose')
        self.services['navigate_to_pose'] = (pose_stamped_strategy(), self.bad_goal)
        self.connect()
        self.action.wait_for_server(timeout_sec=5.0)
        self.turn = 0

    def ours(self, check):

        def oracle(msg):
            if hash(repr(msg)) in self.sent:
                return None  # the driver's own fuzz message, heard back
            return check(msg, 'map')
        return oracle

    def run(self, category, cases):
        if category != 'parameters' and category not in self.services:
            self.sent.update(hash(repr(c)) for c in cases)
        return super().run(category, cases)

    def send(self, pose):
        goal = self.NavigateToPose.Goal(pose=pose)
        future = self.action.send_goal_async(goal)
        self.spin_until(future.done, what='navigate_to_pose goal response')
        return future.result()

    def bad_goal(self, pose):
        handle = self.send(pose)
        if not handle.accepted:
            return
        if check_pose_stamped(pose, 'map') is not None:
            result = handle.get_result_async()
            self.spin_until(result.done, what='the result of an invalid navigate_to_pose goal')
            if result.result().status != 6:  # GoalStatus.STATUS_ABORTED
                raise Failure('wrong_output', f'invalid goal ended with status '
                              f'{result.result().status}, not aborted')

    def good(self, topic):
        self.turn += 1
        goal = GOALS[self.turn % 2]
        count = len(self.goals)
        handle = self.send(pose_msg(PoseStamped, 'map', *goal, stamp=now(self.io)))
        if not handle.accepted:
            raise Failure('wrong_output', 'a good navigate_to_pose goal was rejected')
        self.spin_until(lambda: any(np.allclose((g.pose.position.x, g.pose.position.y), goal)
                                    for g in self.goals[count:]),
                        what='goal_pose for a good navigate_to_pose goal')
        del self.goals[:]


TARGETS = {t.name: t for t in (PlannerTarget, ControllerTarget, DecisionTarget, SimTarget,
                               MapTarget, MapFileTarget, NavigatorTarget)}


# ====================================================================== campaign
def campaign(target, examples, derandomize=True, shrink=False):
    """Run about ``examples`` hypothesis batches on ``target``, spread over its categories.

    ``shrink``: raise the first Failure so hypothesis reports a minimal failing batch (the
    test); otherwise record every finding and go on (the benchmark).
    """
    stats = {'cases': Counter(), 'batches': Counter(), 'crash': Counter(), 'hang': Counter(),
             'wrong_output': Counter(), 'findings': []}
    phases = [Phase.explicit, Phase.generate] + ([Phase.shrink] if shrink else [])
    options = target.batches()
    # Every category gets its share: hypothesis' one_of would lean to the first ones.
    share = max(1, round(examples / len(options)))
    for category, strategy in options.items():
        @settings(max_examples=share, deadline=None, derandomize=derandomize, database=None,
                  phases=phases, suppress_health_check=list(HealthCheck),
                  report_multiple_bugs=False)
        @given(st.just(category), strategy)  # the category shows in a failure report
        def run(category, cases):
            stats['batches'][category] += 1
            stats['cases'][category] += len(cases)
            try:
                target.run(category, cases)
            except Failure as failure:
                if shrink:
                    raise
                stats[failure.kind][category] += 1
                if len(stats['findings']) < 200:
                    stats['findings'].append({'category': category, 'kind': failure.kind,
                                              'detail': failure.detail[:2000],
                                              'cases': [_brief(c) for c in cases]})
                recover(target)
        run()
    return stats


def recover(target):
    """After a finding, give the node a few seconds to settle so one bug is counted once."""
    try:
        target.spin(1.0)
        target.log.errors.clear()
        target.wrong.clear()
    except Failure:
        pass


def _brief(msg, limit=600):
    text = repr(msg)
    return text if len(text) <= limit else text[:limit] + f'... ({len(text)} characters)'


def child(name, examples, out):
    """Fuzz one node in this process; write its stats as JSON to ``out``."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    rclpy.init()
    executor = SingleThreadedExecutor()
    t0 = time.monotonic()
    target = TARGETS[name](executor, os.getpid())
    stats = campaign(target, examples)
    stats['seconds'] = time.monotonic() - t0
    with open(out, 'w') as f:
        json.dump(stats, f)
    target.close()
    rclpy.try_shutdown()


def run_child(name, examples, timeout, domain) -> dict:
    """One node's campaign in a child process on ROS domain ``domain``; its stats."""
    with tempfile.NamedTemporaryFile(suffix='.json', delete=False) as f:
        out = f.name
    t0 = time.monotonic()
    cmd = [sys.executable, __file__, '--child', name, '--examples', str(examples),
           '--child-out', out]
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    try:
        proc = subprocess.run(cmd, timeout=timeout, capture_output=True, text=True, env=env)
        status = proc.returncode
    except subprocess.TimeoutExpired:
        status = 'timeout'
    try:
        with open(out) as f:
            stats = json.load(f)
    except (OSError, ValueError):
        tail = proc.stderr[-3000:] if status != 'timeout' else ''
        stats = {'cases': {}, 'crash': {'process': 1}, 'hang': {'process': int(
            status == 'timeout')}, 'wrong_output': {}, 'findings': [
                {'category': 'process', 'kind': 'crash', 'detail': f'exit {status}: {tail}',
                 'cases': []}]}
    os.unlink(out)
    stats['wall_s'] = time.monotonic() - t0
    print(f'{name}: {sum(stats["cases"].values())} cases in {stats["wall_s"]:.0f} s',
          file=sys.stderr, flush=True)
    return stats


def main():
    """Run every node campaign in a child process; print the table, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--cases', type=int, default=12_000,
                        help='generated cases in all (spread over the nodes)')
    parser.add_argument('--quick', action='store_true', help='1,200 cases instead')
    parser.add_argument('--jobs', type=int, default=1,
                        help='node campaigns run side by side (each on a ROS domain of its own)')
    parser.add_argument('--nodes', nargs='*', default=list(TARGETS), choices=list(TARGETS))
    parser.add_argument('--timeout', type=float, default=3600.0,
                        help='wall seconds a node may take before it counts as hung')
    parser.add_argument('--out', default=str(RESULTS))
    parser.add_argument('--child', help=argparse.SUPPRESS)
    parser.add_argument('--examples', type=int, help=argparse.SUPPRESS)
    parser.add_argument('--child-out', help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args.child, args.examples, args.child_out)
    if args.quick:
        args.cases = min(args.cases, 1200)
        if args.out == str(RESULTS):
            args.out = str(RESULTS.with_name('fuzz_quick.json'))
    # ~2.1 cases per batch on average (lists of 1..5 or 1..3, floods count once; 2,395
    # cases in 1,132 batches on 2026-12-16).
    per_node = max(1, round(args.cases / 2.1 / len(args.nodes)))
    rows, results = [], {}
    jobs = max(1, min(args.jobs, len(args.nodes)))
    base = int(os.environ.get('ROS_DOMAIN_ID', '0'))
    # Campaigns side by side each get a ROS domain of their own: their topics would meet.
    domains = {name: (base + i) % 101 if jobs > 1 else base
               for i, name in enumerate(args.nodes)}
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        done = dict(zip(args.nodes, pool.map(
            lambda name: run_child(name, per_node, args.timeout, domains[name]), args.nodes)))
    for name in args.nodes:
        stats = results[name] = done[name]
        cats = sorted(set(stats['cases']) | set(stats['crash']) | set(stats['hang'])
                      | set(stats['wrong_output']))
        for cat in cats:
            rows.append((name, cat, stats['cases'].get(cat, 0), stats['crash'].get(cat, 0),
                         stats['hang'].get(cat, 0), stats['wrong_output'].get(cat, 0)))
    print(f'\n{"node":16} {"category":26} {"cases":>7} {"crashes":>8} {"hangs":>6} '
          f'{"wrong":>6}')
    for row in rows:
        print(f'{row[0]:16} {row[1][:26]:26} {row[2]:7d} {row[3]:8d} {row[4]:6d} {row[5]:6d}')
    total = [sum(r[i] for r in rows) for i in range(2, 6)]
    print(f'{"total":16} {"":26} {total[0]:7d} {total[1]:8d} {total[2]:6d} {total[3]:6d}')
    summary = {'cases': total[0], 'crashes': total[1], 'hangs': total[2],
               'wrong_outputs': total[3], 'command': ' '.join(sys.argv),
               'per_node': results}
    FilePath(args.out).parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, 'w') as f:
        json.dump(summary, f, indent=1, default=str)
    for name, stats in results.items():
        for finding in stats['findings'][:5]:
            print(f'\n[{name} / {finding["category"]}] {finding["kind"]}: '
                  f'{finding["detail"][:400]}\n  first case: '
                  f'{(finding["cases"] or [""])[0][:300]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
