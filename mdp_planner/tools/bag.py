"""rosbag2 recordings of a run: MCAP storage, CDR as published, ROS 2 Jazzy message definitions.

:class:`BagSink` writes what a :class:`~mdp_planner.tools.topics.TopicTap` hears with the
``rosbags`` library (format version 8, as Jazzy's rosbag2 writes it), each topic with the
QoS its publishers offered, so latched topics replay latched under ``ros2 bag play``.
Timestamps are sim time [ns]. ``record_bag`` records a running stack; ``stack --bag DIR``
records its own run. :func:`read_bag` turns a bag back into a
:class:`~mdp_planner.tools.record.RunRecord` for ``render``.
"""

from __future__ import annotations

import argparse
import json
import math
import threading
from pathlib import Path

import yaml
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from mdp_planner.nodes.conversions import (markers_to_graph, msg_to_grid, msg_to_points,
                                           pose_xy_yaw, quaternion_to_yaw)
from mdp_planner.nodes.localization import compose, inverse
from mdp_planner.tools.record import RunRecord

BAG_VERSION = 8            # rosbag2 metadata version of ROS 2 Jazzy
STOPPED_SPEED = 0.02       # [m/s, rad/s] the stack monitor's "at rest"
CUSTOM_KEY = 'mdp_planner'  # custom_data entry holding the run's settings (JSON)


def typestore():
    """The ROS 2 Jazzy message definitions ``rosbags`` ships."""
    return get_typestore(Stores.ROS2_JAZZY)


def _time(duration) -> QosTime:
    ns = int(duration.nanoseconds)
    return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)


def to_bag_qos(profile) -> Qos:
    """An rclpy QoSProfile as rosbag2 metadata stores it (the enum values agree)."""
    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)),
               durability=QosDurability(int(profile.durability)),
               deadline=_time(profile.deadline), lifespan=_time(profile.lifespan),
               liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=_time(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


class BagSink:
    """A TopicTap sink that writes a rosbag2 bag (a new folder ``path``).

    ``compress`` zstd-compresses the MCAP chunks (rosbag2's ``storage`` mode, which
    ``ros2 bag play`` and Foxglove read as they are).
    """

    def __init__(self, path, settings: dict | None = None, compress: bool = True):
        self.path = Path(path)
        self.types = typestore()
        self.writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.settings = dict(settings or {})
        self.lock = threading.Lock()
        self.connections = {}
        self.counts = {}
        self.skipped = []
        self.writer.open()

    def add_topic(self, topic, msgtype, offered):
        with self.lock:
            if self.writer is None:
                return
            try:
                self.connections[topic] = self.writer.add_connection(
                    topic, msgtype, typestore=self.types,
                    offered_qos_profiles=[to_bag_qos(q) for q in offered])
            except Exception:  # a type the Jazzy store lacks: record the rest
                self.skipped.append((topic, msgtype))
                return
            self.counts[topic] = 0

    def write(self, topic, t_ns, data):
        with self.lock:
            conn = self.connections.get(topic)
            if conn is None or self.writer is None:
                return
            self.writer.write(conn, int(t_ns), bytes(data))
            self.counts[topic] += 1

    def close(self, **settings):
        """Write the metadata (``settings`` join the run's custom data) and close the bag."""
        with self.lock:
            if self.writer is None:
                return
            self.settings.update(settings)
            self.writer.set_custom_data(CUSTOM_KEY, json.dumps(self.settings))
            self.writer.close()
            self.writer = None

    def size_bytes(self) -> int:
        """Bytes on disk of the bag folder."""
        return sum(p.stat().st_size for p in self.path.iterdir() if p.is_file())


def bag_settings(path) -> dict:
    """The run settings ``stack --bag`` stored in the bag's metadata (empty if none)."""
    meta = yaml.safe_load((Path(path) / 'metadata.yaml').read_text())
    custom = meta.get('rosbag2_bagfile_information', {}).get('custom_data') or {}
    return json.loads(custom.get(CUSTOM_KEY, '{}'))


def read_bag(path):
    """A bag of a run as ``(RunRecord, OccupancyGrid or None)``: what the monitor would record.

    Plans, routes, blockers, walkers and collisions come from their topics, the map from
    ``map``. The trajectory (sim time [s], map frame [m, rad]) is each ``odom`` pose moved
    into the map frame by the latest ``map -> odom`` on ``/tf`` (or, in a bag without it,
    by ``amcl_pose``), as the monitor's MapPose does; poses before the first map-frame fix
    are left out. Start, goal and the arrival rule follow the settings ``stack --bag``
    stored, else the first pose and the last ``goal_pose``.
    """
    settings = bag_settings(path)
    store = typestore()
    record = RunRecord(map=settings.get('map', ''), start=settings.get('start'),
                       goal=settings.get('goal'),
                       goal_tolerance=settings.get('goal_tolerance', 0.3),
                       blocker_size=settings.get('blocker_size', 0.5))
    record.set_walkers(settings.get('walkers', []))
    poses = MapFramePoses(settings.get('frame_id', 'map'),
                          settings.get('odom_frame_id', 'odom'))
    grid = None
    goal_time = settings.get('goal_time')
    with Reader(path) as reader:
        for conn, t_ns, raw in reader.messages():
            t = t_ns * 1e-9
            topic = conn.topic.rsplit('/', 1)[-1]
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if topic == 'map' and grid is None:
                grid = msg_to_grid(msg)
            elif topic == 'roadmap':
                nodes, edges = markers_to_graph(msg)
                record.roadmap = {'nodes': nodes.round(4).tolist(), 'edges': edges.tolist()}
            elif topic == 'plan':
                record.add_path('plan', t, msg_to_points(msg))
            elif topic == 'route':
                record.add_path('route', t, msg_to_points(msg))
            elif topic == 'collisions':
                record.collisions = int(msg.data)
            elif topic == 'blockers':
                record.blockers.append({'t': t, 'poses': [[p.position.x, p.position.y]
                                                          for p in msg.poses]})
            elif topic == 'walker_poses':
                stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
                record.add_walker_poses(stamp, [pose_xy_yaw(p) for p in msg.poses])
            elif topic == 'goal_pose':
                x, y, yaw = pose_xy_yaw(msg.pose)
                record.goal = record.goal or [x, y, yaw]
                goal_time = t if goal_time is None else goal_time
            elif topic == 'tf' and conn.msgtype == 'tf2_msgs/msg/TFMessage':
                poses.transforms(msg)
            elif topic == 'amcl_pose':
                poses.fix(msg)
            elif topic == 'odom':
                _add_odom(record, msg, poses.odometry(msg), t, goal_time)
    record.goal_time = goal_time
    record.wall_time = settings.get('wall_time', 0.0)
    record.start = record.start or (record.trajectory[0][1:4] if record.trajectory else
                                    [0.0, 0.0, 0.0])
    record.goal = record.goal or list(record.start)
    return record, grid


class MapFramePoses:
    """Map-frame robot poses [m, rad] from bagged messages: ``map -> odom`` ∘ each odom pose.

    ``map -> odom`` is the latest one on ``/tf`` (tf2's lookup at time zero); until the bag
    has one, ``amcl_pose`` (in ``map_frame``) with the odometry pose of that moment. Odometry
    in any frame other than ``odom_frame`` is never taken for a pose.
    """

    def __init__(self, map_frame: str = 'map', odom_frame: str = 'odom'):
        self.map_frame, self.odom_frame = map_frame, odom_frame
        self.map_odom = None   # (x, y, yaw) of odom in the map frame
        self.from_tf = False   # map -> odom came from /tf: amcl_pose is not needed
        self.odom = None       # the latest odometry pose (x, y, yaw) in odom_frame

    def transforms(self, msg) -> None:
        """Take ``map -> odom`` from a tf2_msgs/TFMessage, if it holds one."""
        for tf in msg.transforms:
            if tf.header.frame_id == self.map_frame and tf.child_frame_id == self.odom_frame:
                t = tf.transform.translation
                self.map_odom = (t.x, t.y, quaternion_to_yaw(tf.transform.rotation))
                self.from_tf = True

    def fix(self, msg) -> None:
        """A PoseWithCovarianceStamped fix: ``map -> odom`` from it and the latest odometry."""
        if self.from_tf or self.odom is None or msg.header.frame_id != self.map_frame:
            return
        self.map_odom = compose(pose_xy_yaw(msg.pose.pose), inverse(self.odom))

    def odometry(self, msg):
        """The map-frame pose (x, y, yaw) of an Odometry message, or None (no fix yet)."""
        if msg.header.frame_id != self.odom_frame:
            return None
        pose = pose_xy_yaw(msg.pose.pose)
        if not all(math.isfinite(v) for v in pose):
            return None
        self.odom = pose
        return None if self.map_odom is None else compose(self.map_odom, pose)


def _add_odom(record, msg, pose, t, goal_time):
    """One odometry message, its map-frame ``pose``, into ``record`` with the arrival rule."""
    if pose is None or not all(math.isfinite(v) for v in pose):
        return
    x, y, yaw = pose
    v = math.hypot(msg.twist.twist.linear.x, msg.twist.twist.linear.y)
    record.add_pose(t, x, y, yaw, v)
    record.sim_time = t
    if goal_time is None or record.goal is None or record.success:
        return
    at_rest = v < STOPPED_SPEED and abs(msg.twist.twist.angular.z) < STOPPED_SPEED
    if at_rest and math.hypot(x - record.goal[0], y - record.goal[1]) <= record.goal_tolerance:
        record.success = True
        record.arrival_time = t


def record_stack(topics, out: str, duration: float = 0.0) -> dict:
    """Record ``topics`` (all when empty) of a running stack into the bag ``out``.

    Runs until Ctrl-C, or ``duration`` wall seconds when positive. Returns the message
    count per topic.
    """
    from mdp_planner.tools.topics import spin_tap

    sink = BagSink(out)
    try:
        spin_tap([sink], topics, 'record_bag', duration)
    finally:
        sink.close()
    return sink.counts


def main(argv=None):
    """Entry point of the ``record_bag`` executable."""
    p = argparse.ArgumentParser(prog='record_bag', description=__doc__.split('\n\n')[0])
    p.add_argument('-o', '--output', required=True, help='bag folder to create (must not exist)')
    p.add_argument('--topics', nargs='*', default=[],
                   help='topics to record (default: every topic of the graph)')
    p.add_argument('--duration', type=float, default=0.0,
                   help='stop after this many wall seconds (default: at Ctrl-C)')
    args = p.parse_args(argv)
    if Path(args.output).exists():
        raise SystemExit(f'{args.output} exists already; a bag goes into a new folder')
    counts = record_stack(args.topics, args.output, args.duration)
    for topic, n in sorted(counts.items()):
        print(f'{topic:<20} {n:7d} messages')
    print(f'bag written to {args.output}')


if __name__ == '__main__':
    main()
