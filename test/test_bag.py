"""stack --bag: one recorded drive on tb3_sandbox, read back with rosbags alone.

A watcher node in the test process keeps the plans and scans the stack published; the
bag must hold every stack topic with its type, odom at its rate, one latched map, and the
same plan and scans byte for byte once deserialised. ``render`` on the bag must agree
with ``render`` on the JSON record of the same run.
"""

import sys
import uuid

import numpy as np
import pytest
from conftest import DEFAULT_MAP
from nav_msgs.msg import Path
from rosbags.interfaces import QosDurability
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import LaserScan
from test_stack import run_while_spinning

from mdp_planner.nodes.qos import LATCHED, SENSOR

TYPES = {
    '/map': 'nav_msgs/msg/OccupancyGrid', '/roadmap': 'visualization_msgs/msg/MarkerArray',
    '/plan': 'nav_msgs/msg/Path', '/route': 'nav_msgs/msg/Path',
    '/edge_beliefs': 'visualization_msgs/msg/MarkerArray',
    '/decision_status': 'std_msgs/msg/String', '/odom': 'nav_msgs/msg/Odometry',
    '/scan': 'sensor_msgs/msg/LaserScan', '/cmd_vel': 'geometry_msgs/msg/Twist',
    '/clock': 'rosgraph_msgs/msg/Clock', '/collisions': 'std_msgs/msg/UInt32',
    '/goal_pose': 'geometry_msgs/msg/PoseStamped', '/blockers': 'geometry_msgs/msg/PoseArray',
}
ODOM_RATE = 50.0  # [Hz] sim_node's odom_rate in config/params.yaml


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
           '--timeout', '60', '--record', str(tmp / 'run.json'), '--bag', str(tmp / 'bag')]
    code, out = run_while_spinning(executor, cmd, 80)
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
    qos = connections['/map'].ext.offered_qos_profiles
    assert qos and all(q.durability == QosDurability.TRANSIENT_LOCAL for q in qos)
    assert connections['/odom'].ext.offered_qos_profiles[0].durability == QosDurability.VOLATILE
    # Header stamps are the sim's own times (bag times are the recorder's latest clock).
    # On a loaded machine the sim's 10-deep reliable queue can overwrite a few messages
    # before the recorder takes them, so the count has some slack; the spacing has none.
    odom_t = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
                       for _, m in messages['/odom']])
    assert np.median(np.diff(odom_t)) == pytest.approx(1.0 / ODOM_RATE)
    assert len(odom_t) >= 0.7 * ODOM_RATE * (odom_t[-1] - odom_t[0])
    assert len(messages['/goal_pose']) == 1


def test_bag_messages_are_what_was_published(drive):
    tmp, seen, _ = drive
    messages, _ = read_all(tmp / 'bag')
    assert seen['plans'] and seen['scans']
    published = [(p.pose.position.x, p.pose.position.y) for p in seen['plans'][0].poses]
    bagged = [(p.pose.position.x, p.pose.position.y) for p in messages['/plan'][0][1].poses]
    assert bagged == published
    by_stamp = {(m.header.stamp.sec, m.header.stamp.nanosec): m for _, m in messages['/scan']}
    # Scans are best effort for every subscriber: compare the ones both received.
    both = [m for m in seen['scans'] if (m.header.stamp.sec, m.header.stamp.nanosec) in by_stamp]
    assert len(both) >= 0.5 * len(seen['scans'])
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
    render(from_bag, str(tmp / 'bag.png'), grid)
    assert (tmp / 'bag.png').stat().st_size > 10_000
