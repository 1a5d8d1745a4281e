"""Message validation: plain cases per message type, and generated malformed messages
(hypothesis) that must each be accepted as valid-and-finite or rejected with a reason."""

import math

import numpy as np
import pytest
from geometry_msgs.msg import Point, Pose, PoseArray, PoseStamped, PoseWithCovarianceStamped, Twist
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.msg import Odometry, Path
from rclpy.time import Time
from sensor_msgs.msg import LaserScan
from visualization_msgs.msg import Marker, MarkerArray

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.nodes import validation as v
from mdp_planner.nodes.conversions import (grid_to_msg, markers_to_graph, msg_to_grid,
                                           path_to_msg, roadmap_to_markers)

STAMP = Time().to_msg()
PROPERTY = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def scan(n=360, **fields):
    msg = LaserScan()
    msg.header.frame_id = 'base_scan'
    msg.angle_min, msg.angle_increment = -math.pi, 2 * math.pi / n
    msg.angle_max = msg.angle_min + (n - 1) * msg.angle_increment
    msg.range_min, msg.range_max = 0.12, 3.5
    msg.ranges = [1.0] * n
    for k, value in fields.items():
        setattr(msg, k, value)
    return msg


def odom(x=1.0, yaw_z=0.0, frame='odom'):
    msg = Odometry()
    msg.header.frame_id, msg.child_frame_id = frame, 'base_link'
    msg.pose.pose.position.x = x
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = yaw_z, math.sqrt(1 - yaw_z ** 2)
    return msg


def goal(x=1.0, q=(0.0, 0.0, 0.0, 1.0), frame='map'):
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.pose.position.x = x
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = q
    return msg


def grid_msg(res=0.05, w=4, h=3):
    msg = grid_to_msg(OccupancyGrid(np.zeros((h, w), np.int8), 0.05), 'map', STAMP)
    msg.info.resolution = res  # what a foreign publisher may send
    return msg


def test_valid_messages_pass():
    assert v.check_laser_scan(scan(), 'base_scan') is None
    assert v.check_laser_scan(scan(ranges=[float('inf')] * 360)) is None  # REP 117
    assert v.check_odometry(odom(), 'odom', 'base_link') is None
    assert v.check_pose_stamped(goal(), 'map') is None
    amcl = PoseWithCovarianceStamped()
    amcl.header.frame_id, amcl.pose.pose.orientation.w = 'map', 1.0
    assert v.check_pose_with_covariance_stamped(amcl, 'map') is None
    assert v.check_twist(Twist()) is None
    assert v.check_path(path_to_msg([(0, 0), (1, 1)], 'map', STAMP), 'map') is None
    assert v.check_path(Path(header=goal().header), 'map') is None
    poses = PoseArray(header=goal().header, poses=[Pose()] * 3)
    for p in poses.poses:
        p.orientation.w = 1.0
    assert v.check_pose_array(poses, 'map') is None
    assert v.check_occupancy_grid(grid_msg(), 'map') is None
    nodes = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 2.0]])
    markers = roadmap_to_markers(nodes, np.array([[0, 1], [1, 2]]), 'map', STAMP)
    assert v.check_roadmap_markers(markers, 'map') is None


@pytest.mark.parametrize('msg, check, cause', [
    (scan(angle_min=float('nan')), v.check_laser_scan, 'non-finite angles'),
    (scan(angle_increment=float('inf')), v.check_laser_scan, 'non-finite angles'),
    (scan(angle_increment=0.0), v.check_laser_scan, 'angle_increment'),
    (scan(ranges=[1.0] * 10), v.check_laser_scan, 'beam count mismatch'),
    (scan(intensities=[1.0] * 3), v.check_laser_scan, 'intensities'),
    (scan(range_min=5.0), v.check_laser_scan, 'range limits'),
    (odom(x=float('nan')), v.check_odometry, 'non-finite position'),
    (odom(x=1e308), v.check_odometry, 'position out of range'),
    (goal(q=(0.0, 0.0, float('inf'), 1.0)), v.check_pose_stamped, 'non-finite orientation'),
    (goal(q=(0.0, 0.0, 0.0, 0.0)), v.check_pose_stamped, 'not a unit quaternion'),
    (goal(frame='odom'), lambda m: v.check_pose_stamped(m, 'map'), 'foreign frame'),
    (goal(frame='map\nx'), v.check_pose_stamped, 'whitespace or control'),
    (goal(frame='m' * 100_000), v.check_pose_stamped, 'frame_id too long'),
    (goal(frame=''), v.check_pose_stamped, 'empty frame_id'),
    (grid_msg(res=1e-30), v.check_occupancy_grid, 'resolution'),
    (grid_msg(res=float('inf')), v.check_occupancy_grid, 'resolution'),
])
def test_malformed_messages_name_their_cause(msg, check, cause):
    reason = check(msg)
    assert reason is not None and cause in reason, reason


def test_bad_twist_path_grid_and_roadmap():
    t = Twist()
    t.angular.z = float('nan')
    assert 'non-finite angular' in v.check_twist(t)
    t.angular.z, t.linear.x = 0.0, 1.0
    assert 'out of range' in v.check_twist(t, max_linear=0.22)
    path = path_to_msg([(0, 0), (1e308, 1e308)], 'map', STAMP)
    assert 'position out of range at index 1' in v.check_path(path)
    path.poses[1].header.frame_id = 'odom'
    assert 'pose 1 in frame "odom"' in v.check_path(path)
    assert 'empty path' in v.check_path(Path(header=goal().header), allow_empty=False)
    big = OccupancyGridMsg()
    big.header.frame_id, big.info.width, big.info.height = 'map', 5000, 5000
    assert 'map too large' in v.check_occupancy_grid(big, max_cells=1_000_000)
    short = grid_msg()
    short.data = short.data[:-1]
    assert 'data length mismatch' in v.check_occupancy_grid(short)
    wild = grid_msg()
    wild.data[0] = 120
    assert 'cell values out of range' in v.check_occupancy_grid(wild)
    nodes = np.array([[0.0, 0.0], [1.0, 0.5]])
    markers = roadmap_to_markers(nodes, np.array([[0, 1]]), 'map', STAMP)
    markers.markers[1].points.append(Point(x=5.0))
    assert 'odd number' in v.check_roadmap_markers(markers)
    markers.markers[1].points.append(Point(x=5.0))
    assert 'not a node point' in v.check_roadmap_markers(markers)
    markers.markers[0].points.append(Point(x=float('inf')))
    assert 'non-finite roadmap node' in v.check_roadmap_markers(markers)
    assert 'contract' in v.check_roadmap_markers(MarkerArray())


def test_foreign_objects_give_a_reason_not_an_exception():
    for check in (v.check_laser_scan, v.check_odometry, v.check_pose_stamped,
                  v.check_pose_with_covariance_stamped, v.check_twist, v.check_path,
                  v.check_pose_array, v.check_occupancy_grid, v.check_roadmap_markers):
        assert v.check_laser_scan(None).startswith('malformed message')
        assert isinstance(check(object()), str)


def test_drop_log_reports_once_per_cause_and_period():
    lines, now = [], [0.0]

    class Logger:
        def warning(self, text):
            lines.append(text)

    log = v.DropLog(Logger(), period=5.0, clock=lambda: now[0])
    assert log.drop('scan', 'non-finite angles: nan')
    for _ in range(100):
        assert not log.drop('scan', 'non-finite angles: inf')
    assert log.drop('scan', 'beam count mismatch: 3')   # another cause
    assert log.drop('odom', 'non-finite angles: nan')   # another topic
    now[0] = 6.0
    assert log.drop('scan', 'non-finite angles: nan')
    assert len(lines) == 4 and '100 more since the last report' in lines[-1]


# ---------------------------------------------------------------------- generated
# Half sane values, half anything (NaN, inf, 1e308, subnormals), so that both verdicts occur.
F64 = st.floats(-50.0, 50.0) | st.floats(allow_nan=True, allow_infinity=True)
F32 = st.floats(0.125, 4.0, width=32) | st.floats(width=32)
FRAMES = st.booleans().flatmap(lambda good: st.sampled_from(['map', 'odom', '/map', 'base_link'])
                               if good else st.sampled_from(['', ' ', 'a\nb'])
                               | st.text(max_size=300))
COVARIANCES = st.just([0.0] * 36) | st.lists(F64, min_size=36, max_size=36)


def _verdict(reason):
    assert reason is None or (isinstance(reason, str) and reason), reason
    return reason is None


def _set_point(p, xyz):
    p.x, p.y, p.z = xyz


def _set_quaternion(q, xyzw):
    q.x, q.y, q.z, q.w = xyzw


def _finite(*values):
    return all(math.isfinite(x) for x in values)


def _pose_is_sane(pose):
    p, q = pose.position, pose.orientation
    return (_finite(p.x, p.y, p.z, q.x, q.y, q.z, q.w)
            and max(abs(p.x), abs(p.y), abs(p.z)) <= v.MAX_COORDINATE
            and abs(math.sqrt(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2) - 1) <= 0.01)


SANE = st.floats(-50.0, 50.0)
POSITIONS = st.tuples(SANE, SANE, SANE) | st.tuples(F64, F64, F64)
QUATERNIONS = st.tuples(F64, F64, F64, F64) | st.just((0.0, 0.0, 0.0, 1.0))


@PROPERTY
@given(a0=F32, a1=F32, inc=F32, r0=F32, r1=F32, ranges=st.lists(F32, max_size=400),
       n_int=st.integers(0, 3), frame=FRAMES, consistent=st.booleans())
def test_generated_scans(a0, a1, inc, r0, r1, ranges, n_int, frame, consistent):
    msg = LaserScan()
    msg.header.frame_id = frame
    if consistent and ranges:  # angles that agree with the beam count: often valid
        a0, inc, r0, r1 = -3.0, 6.0 / max(1, len(ranges)), 0.1, 3.5
        a1 = float(np.float32(a0 + (len(ranges) - 1) * inc))
    msg.angle_min, msg.angle_max, msg.angle_increment = a0, a1, inc
    msg.range_min, msg.range_max, msg.ranges = r0, r1, ranges
    msg.intensities = [0.0] * (len(ranges) if n_int == 0 else n_int - 1)
    if _verdict(v.check_laser_scan(msg)):
        assert _finite(a0, a1, inc, r0, r1) and inc != 0 and 0 <= r0 < r1
        assert 1 <= len(ranges) and abs(len(ranges) - (round((a1 - a0) / inc) + 1)) <= 1


@PROPERTY
@given(pos=POSITIONS, q=QUATERNIONS, lin=POSITIONS, ang=POSITIONS,
       cov=COVARIANCES, frame=FRAMES, child=FRAMES)
def test_generated_odometry(pos, q, lin, ang, cov, frame, child):
    msg = Odometry()
    msg.header.frame_id, msg.child_frame_id = frame, child
    _set_point(msg.pose.pose.position, pos)
    _set_quaternion(msg.pose.pose.orientation, q)
    _set_point(msg.twist.twist.linear, lin)
    _set_point(msg.twist.twist.angular, ang)
    msg.pose.covariance = cov
    if _verdict(v.check_odometry(msg)):
        assert frame and '\n' not in frame and _pose_is_sane(msg.pose.pose)
        assert _finite(*lin, *ang, *cov)


@PROPERTY
@given(pos=POSITIONS, q=QUATERNIONS, frame=FRAMES, cov=COVARIANCES)
def test_generated_poses(pos, q, frame, cov):
    msg = PoseStamped()
    msg.header.frame_id = frame
    _set_point(msg.pose.position, pos)
    _set_quaternion(msg.pose.orientation, q)
    if _verdict(v.check_pose_stamped(msg, 'map')):
        assert _pose_is_sane(msg.pose)
    with_cov = PoseWithCovarianceStamped(header=msg.header)
    with_cov.pose.pose, with_cov.pose.covariance = msg.pose, cov
    if _verdict(v.check_pose_with_covariance_stamped(with_cov)):
        assert _pose_is_sane(msg.pose) and _finite(*cov)


@PROPERTY
@given(lin=POSITIONS, ang=POSITIONS)
def test_generated_twists(lin, ang):
    msg = Twist()
    _set_point(msg.linear, lin)
    _set_point(msg.angular, ang)
    if _verdict(v.check_twist(msg, max_linear=0.22, max_angular=2.84)):
        assert _finite(*lin, *ang) and max(map(abs, lin)) <= 0.22
        assert max(map(abs, ang)) <= 2.84


@PROPERTY
@given(poses=st.lists(st.tuples(POSITIONS, QUATERNIONS, st.sampled_from(['', 'map', 'odom'])),
                      max_size=20), frame=FRAMES)
def test_generated_paths_and_pose_arrays(poses, frame):
    path = Path()
    path.header.frame_id = frame
    for pos, q, pose_frame in poses:
        ps = PoseStamped()
        ps.header.frame_id = pose_frame
        _set_point(ps.pose.position, pos)
        _set_quaternion(ps.pose.orientation, q)
        path.poses.append(ps)
    if _verdict(v.check_path(path, 'map')):
        assert all(_pose_is_sane(p.pose) for p in path.poses)
        assert all(p.header.frame_id in ('', 'map') for p in path.poses)
    array = PoseArray(header=path.header, poses=[p.pose for p in path.poses])
    if _verdict(v.check_pose_array(array)):
        assert all(_pose_is_sane(p) for p in array.poses)


@PROPERTY
@given(w=st.integers(0, 40), h=st.integers(0, 40), extra=st.integers(-2, 2), res=F32,
       ox=F64, fill=st.integers(-1, 100) | st.integers(-128, 127), frame=FRAMES)
def test_generated_grids(w, h, extra, res, ox, fill, frame):
    msg = OccupancyGridMsg()
    msg.header.frame_id = frame
    msg.info.width, msg.info.height, msg.info.resolution = w, h, res
    msg.info.origin.position.x, msg.info.origin.orientation.w = ox, 1.0
    msg.data = [fill] * max(0, w * h + extra)
    if _verdict(v.check_occupancy_grid(msg, max_cells=1000)):
        grid = msg_to_grid(msg)  # a valid message always converts
        assert grid.data.size == w * h <= 1000 and np.float32(res) > 0
        assert -1 <= fill <= 100 and math.isfinite(ox)


@st.composite
def roadmaps(draw):
    n = draw(st.integers(0, 12))
    nodes = list({(draw(F64), draw(F64)) for _ in range(n)})
    n = len(nodes)
    edges = [(draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1)))
             for _ in range(draw(st.integers(0, 10)))] if n else []
    msg = roadmap_to_markers(np.zeros((0, 2)), np.zeros((0, 2)), draw(FRAMES), STAMP)
    msg.markers[0].points = [Point(x=x, y=y) for x, y in nodes]
    msg.markers[1].points = [Point(x=nodes[i][0], y=nodes[i][1]) for e in edges for i in e]
    if draw(st.booleans()):   # a stray or missing point, a wrong type, a duplicate marker
        msg.markers[draw(st.integers(0, 1))].points.append(Point(x=draw(F64), y=draw(F64)))
    if draw(st.booleans()):
        msg.markers[draw(st.integers(0, 1))].type = draw(st.sampled_from(
            [Marker.SPHERE_LIST, Marker.LINE_LIST, Marker.POINTS]))
    if draw(st.integers(0, 9)) == 0:
        msg.markers.append(msg.markers[draw(st.integers(0, 1))])
    return msg


@PROPERTY
@given(msg=roadmaps())
def test_generated_roadmaps(msg):
    if _verdict(v.check_roadmap_markers(msg)):
        nodes, edges = markers_to_graph(msg)  # a valid roadmap always converts
        assert np.isfinite(nodes).all() and len(np.unique(nodes, axis=0)) == len(nodes)
        assert edges.size == 0 or edges.max() < len(nodes)


def test_negative_stamps_and_node_names_are_rejected():
    from geometry_msgs.msg import PoseWithCovarianceStamped

    from mdp_planner.nodes.validation import check_node_name, check_pose_with_covariance_stamped
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = 'map'
    msg.pose.pose.orientation.w = 1.0
    assert check_pose_with_covariance_stamped(msg, 'map') is None
    msg.header.stamp.sec = -1    # fuzz finding: crashed navigator_node building a Time
    assert 'negative stamp' in check_pose_with_covariance_stamped(msg, 'map')
    assert check_node_name('planner_node') is None
    for bad in ('', 'map\x7f', 'a b', '1planner', 'x' * 300, 'plänner'):
        assert check_node_name(bad), bad


def test_drop_log_table_stays_bounded():
    from mdp_planner.nodes.validation import MAX_DROP_CAUSES, DropLog

    class Logger:
        lines = []

        def warning(self, text):
            self.lines.append(text)

    log = DropLog(Logger(), period=60.0, clock=lambda: 0.0)
    for i in range(5000):   # the numbers in a cause do not make it new
        log.drop('scan', f'angle_increment {i * 0.1} does not step: detail')
    assert len(Logger.lines) == 1
    for i in range(5000):   # nor can new causes grow the table without bound
        log.drop('scan', f'cause {chr(0x4e00 + i)}: detail')
    assert len(log._seen) <= MAX_DROP_CAUSES + 1
