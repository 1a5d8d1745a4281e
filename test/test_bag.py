"""stack --bag: one recorded drive on tb3_sandbox, read back with rosbags alone.

A watcher node in the test process keeps the plans and scans the stack published; the
bag must hold every stack topic with its type (REP 105 /tf, /tf_static and amcl_pose
included), odom at its rate, one latched map, and the same plan and scans byte for byte
once deserialised. ``render`` on the bag must agree with ``render`` on the JSON record of
the same run, both with the map-frame trajectory.
"""

import sys
import uuid

import numpy as np
import pytest
import yaml
from conftest import DEFAULT_MAP, PARAMS
from nav_msgs.msg import Path
from rosbags.interfaces import QosDurability
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import LaserScan
from test_stack import run_while_spinning

from mdp_planner.core.polyline import point_segment_distance
from mdp_planner.nodes.qos import LATCHED, SENSOR
from mdp_planner.package_paths import DEFAULT_START_POSE

TYPES = {
    '/map': 'nav_msgs/msg/OccupancyGrid', '/roadmap': 'visualization_msgs/msg/MarkerArray',
    '/plan': 'nav_msgs/msg/Path', '/route': 'nav_msgs/msg/Path',
    '/edge_beliefs': 'visualization_msgs/msg/MarkerArray',
    '/decision_status': 'std_msgs/msg/String', '/odom': 'nav_msgs/msg/Odometry',
    '/scan': 'sensor_msgs/msg/LaserScan', '/cmd_vel': 'geometry_msgs/msg/Twist',
    '/clock': 'rosgraph_msgs/msg/Clock', '/collisions': 'std_msgs/msg/UInt32',
    '/goal_pose': 'geometry_msgs/msg/PoseStamped', '/blockers': 'geometry_msgs/msg/PoseArray',
    '/tf': 'tf2_msgs/msg/TFMessage', '/tf_static': 'tf2_msgs/msg/TFMessage',
    '/amcl_pose': 'geometry_msgs/msg/PoseWithCovarianceStamped',
    '/walker_poses': 'geometry_msgs/msg/PoseArray',
}
LATCHED_TOPICS = ('/map', '/roadmap', '/plan', '/tf_static', '/amcl_pose')
# [Hz] sim_node's odom_rate, as config/params.yaml sets it for the stack
ODOM_RATE = yaml.safe_load(PARAMS.read_text())['/**/sim_node']['ros__parameters']['odom_rate']


@pytest.fixture(scope='module')
def drive(ros, tmp_path_factory):
    """Drive the default start to goal with --bag and --record; what a watcher saw."""
    from rclpy.executors import SingleThreadedExecutor
    tmp = tmp_path_factory.mktemp('bag_drive')
    executor = SingleThreadedExecutor()
    node = ros.create_node(f'bag_watcher_{uuid.uuid4().hex[:8]}')
    executor.add_node(node)
    seen = {'plans': [], 'scans': []}
    node.create_subscription(Path, 'plan', seen['plans'].append, LATCHED)
    node.create_subscription(LaserScan, 'scan', seen['scans'].append, SENSOR)
    cmd = [sys.executable, '-m', 'mdp_planner.bringup', '--quiet', '--map', str(DEFAULT_MAP),
           '--timeout', '120', '--record', str(tmp / 'run.json'), '--bag', str(tmp / 'bag')]
    code, out = run_while_spinning(executor, cmd, 180)
    executor.remove_node(node)
    node.destroy_node()
    executor.shutdown()
    assert code == 0, out[-3000:]
    return tmp, seen, out


def read_all(bag):
    """{topic: [(t_ns, message)]} and the connections, with rosbags only."""
    store = get_typestore(Stores.ROS2_JAZZY)
    out = {}
    with Reader(bag) as reader:
        connections = {c.topic: c for c in reader.connections}
        for conn, t_ns, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t_ns, store.deserialize_cdr(raw,
                                                                               conn.msgtype)))
    return out, connections


def test_bag_holds_every_topic_with_its_type_and_qos(drive):
    tmp, _, _ = drive
    assert (tmp / 'bag' / 'metadata.yaml').exists()
    assert list((tmp / 'bag').glob('*.mcap'))
    messages, connections = read_all(tmp / 'bag')
    for topic, msgtype in TYPES.items():
        assert topic in connections, sorted(connections)
        assert connections[topic].msgtype == msgtype
        assert connections[topic].ext.serialization_format == 'cdr'
        assert connections[topic].msgdef.data.strip()
    assert 'MSG: nav_msgs/MapMetaData' in connections['/map'].msgdef.data
    assert len(messages['/map']) == 1
    for topic in LATCHED_TOPICS:
        qos = connections[topic].ext.offered_qos_profiles
        assert qos and all(q.durability == QosDurability.TRANSIENT_LOCAL for q in qos), topic
    assert connections['/odom'].ext.offered_qos_profiles[0].durability == QosDurability.VOLATILE
    # Header stamps are the sim's own times (bag times are the recorder's latest clock).
    # On a loaded machine the sim's 10-deep reliable queue can overwrite a few messages
    # before the recorder takes them, so the count has some slack; the spacing has none.
    odom_t = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
                       for _, m in messages['/odom']])
    assert np.median(np.diff(odom_t)) == pytest.approx(1.0 / ODOM_RATE)
    assert len(odom_t) >= 0.7 * ODOM_RATE * (odom_t[-1] - odom_t[0])
    assert len(messages['/goal_pose']) == 1
    # REP 105: the static lidar mount, and both links of map -> odom -> base_link on /tf.
    static = [(tf.header.frame_id, tf.child_frame_id)
              for _, m in messages['/tf_static'] for tf in m.transforms]
    assert ('base_link', 'base_scan') in static
    links = {(tf.header.frame_id, tf.child_frame_id) for _, m in messages['/tf']
             for tf in m.transforms}
    assert {('map', 'odom'), ('odom', 'base_link')} <= links
    assert messages['/amcl_pose'] and messages['/amcl_pose'][0][1].header.frame_id == 'map'


def test_bag_messages_are_what_was_published(drive):
    tmp, seen, _ = drive
    messages, _ = read_all(tmp / 'bag')
    assert seen['plans'] and seen['scans']
    published = [(p.pose.position.x, p.pose.position.y) for p in seen['plans'][0].poses]
    bagged = [(p.pose.position.x, p.pose.position.y) for p in messages['/plan'][0][1].poses]
    assert bagged == published
    by_stamp = {(m.header.stamp.sec, m.header.stamp.nanosec): m for _, m in messages['/scan']}
    # Scans are best effort for every subscriber: compare the ones both received, since the
    # recorder listened (its process may start seconds after the sim on a loaded machine).
    first = min(by_stamp)
    heard = [m for m in seen['scans'] if (m.header.stamp.sec, m.header.stamp.nanosec) >= first]
    both = [m for m in heard if (m.header.stamp.sec, m.header.stamp.nanosec) in by_stamp]
    assert len(both) >= 0.5 * len(heard)
    scan = both[len(both) // 2]
    match = by_stamp[(scan.header.stamp.sec, scan.header.stamp.nanosec)]
    assert match.header.frame_id == scan.header.frame_id
    np.testing.assert_array_equal(match.ranges, np.asarray(scan.ranges, dtype=np.float32))
    assert match.angle_increment == pytest.approx(scan.angle_increment)


def test_render_on_the_bag_matches_render_on_the_record(drive):
    from mdp_planner.tools.record import RunRecord
    from mdp_planner.tools.render import load, render
    tmp, _, _ = drive
    from_json = RunRecord.load(str(tmp / 'run.json'))
    from_bag, grid = load(str(tmp / 'bag'))
    assert grid is not None and grid.data.shape == (384, 384)
    a, b = from_json.summary(), from_bag.summary()
    assert b['plan length [m]'] == a['plan length [m]'], (a, b)
    # Both sample odometry every 0.05 s of sim time, not at the same instants.
    assert b['driven length [m]'] == pytest.approx(a['driven length [m]'], rel=0.03), (a, b)
    assert b['success'] and b['collisions'] == a['collisions'], (a, b)
    assert b['route changes'] == a['route changes'], (a, b)
    # Both trajectories are map-frame (odom starts at zero and drifts): the record's from the
    # start pose, the bag's along it from where the recorder began (it may start late), both
    # ending at the same place within the goal tolerance of the goal.
    driven = np.asarray(from_json.trajectory)[:, 1:3]
    assert np.allclose(driven[0], DEFAULT_START_POSE[:2], atol=0.02), driven[0]
    bagged = np.asarray(from_bag.trajectory)[:, 1:3]
    # To the driven polyline, not its points: either side may miss odometry for a moment
    # (a busy process), and the robot covers 0.1 m in 0.45 s.
    gaps = point_segment_distance(bagged, driven[:-1], driven[1:]).min(axis=1)
    assert gaps.max() < 0.05, (gaps.max(), bagged[gaps.argmax()])
    # The two may stop sampling at different moments of the last approach; both end at
    # the goal within its tolerance.
    for end in (bagged[-1], driven[-1]):
        assert np.hypot(*(end - from_json.goal[:2])) <= from_json.goal_tolerance, end
    render(from_bag, str(tmp / 'bag.png'), grid)
    assert (tmp / 'bag.png').stat().st_size > 10_000


def test_map_frame_poses_follow_map_to_odom_and_never_take_odom_as_map():
    from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
    from nav_msgs.msg import Odometry
    from tf2_msgs.msg import TFMessage

    from mdp_planner.nodes.conversions import yaw_to_quaternion
    from mdp_planner.tools.bag import MapFramePoses

    def odom(x, y, yaw, frame='odom'):
        msg = Odometry()
        msg.header.frame_id = frame
        msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
        msg.pose.pose.orientation = yaw_to_quaternion(yaw)
        return msg

    poses = MapFramePoses()
    assert poses.odometry(odom(1.0, 0.0, 0.0)) is None  # no fix yet
    # amcl_pose says the robot (odom (1, 0, 0)) is at map (-2, -0.5, pi/2).
    fix = PoseWithCovarianceStamped()
    fix.header.frame_id = 'map'
    fix.pose.pose.position.x, fix.pose.pose.position.y = -2.0, -0.5
    fix.pose.pose.orientation = yaw_to_quaternion(np.pi / 2)
    poses.fix(fix)
    # One metre further along odom's x is one metre along the map's y.
    np.testing.assert_allclose(poses.odometry(odom(2.0, 0.0, 0.0)), (-2.0, 0.5, np.pi / 2),
                               atol=1e-9)
    assert poses.odometry(odom(2.0, 0.0, 0.0, frame='map')) is None
    # /tf's map -> odom wins over amcl_pose from then on.
    tf = TransformStamped()
    tf.header.frame_id, tf.child_frame_id = 'map', 'odom'
    tf.transform.translation.x = 10.0
    tf.transform.rotation.w = 1.0
    poses.transforms(TFMessage(transforms=[tf]))
    poses.fix(fix)
    np.testing.assert_allclose(poses.odometry(odom(2.0, 1.0, 0.3)), (12.0, 1.0, 0.3), atol=1e-9)
