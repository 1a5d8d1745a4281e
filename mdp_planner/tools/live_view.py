"""live_view: watch a running stack in the Foxglove app, no ROS distro needed.

Serves the Foxglove WebSocket protocol (subprotocol ``foxglove.sdk.v1``) with foxglove-sdk:
each topic of the stack is a channel of raw CDR with its ROS 2 message definition
(``ros2msg``), exactly the bytes published. The server announces sim time (``clock``) so
the app's timeline follows the stack, resends latched topics (map, roadmap, plan) to a
client that subscribes late, and shows the stack's own ``/tf`` and ``/tf_static``
(sim_node's REP 105 tree, map -> odom -> base_link -> base_scan). Only while no ``/tf`` is
published (tf2_msgs missing) does it derive one from ``odom`` (odom frame -> base frame ->
scan frame), so the 3D panel still places the robot and its scan.

Connect: open Foxglove, "Open connection", Foxglove WebSocket, ``ws://localhost:8765``;
then import ``config/foxglove_layout.json`` (Layouts -> Import from file).
"""

from __future__ import annotations

import argparse
import threading

import foxglove
from foxglove.channels import FrameTransformsChannel
from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3
from foxglove.websocket import Capability

from mdp_planner.tools.bag import typestore

DEFAULT_PORT = 8765
RESEND_DELAY = 0.3      # [s] after a subscribe, before a latched message is sent again
TIME_PERIOD_NS = 50_000_000  # [ns] sim time between two time broadcasts
SCAN_FRAME = 'base_scan'


class FoxgloveSink:
    """A TopicTap sink that serves every topic over a Foxglove WebSocket server."""

    def __init__(self, host: str = '127.0.0.1', port: int = DEFAULT_PORT,
                 name: str = 'mdp_planner'):
        self.types = typestore()
        self.context = foxglove.Context()
        self.lock = threading.Lock()
        self.channels = {}
        self.latched = {}      # topic -> last message, for late subscribers
        self.last_time = -TIME_PERIOD_NS
        self.tf_channel = None
        self.server = foxglove.start_server(
            name=name, host=host, port=port, context=self.context,
            capabilities=[Capability.Time], server_listener=self,
            supported_encodings=['cdr'])

    @property
    def port(self) -> int:
        """The TCP port the server listens on (useful with port 0)."""
        return self.server.port

    def add_topic(self, topic, msgtype, offered):
        try:
            msgdef, _ = self.types.generate_msgdef(msgtype, ros_version=2)
        except Exception:  # a type the Jazzy store lacks: serve the rest
            return
        schema = foxglove.Schema(name=msgtype, encoding='ros2msg', data=msgdef.encode())
        channel = foxglove.Channel(topic, schema=schema, message_encoding='cdr',
                                   context=self.context)
        latched = bool(offered) and all(int(q.durability) == 1 for q in offered)
        with self.lock:
            self.channels[topic] = (channel, msgtype, latched)
            if topic == '/tf':
                # The stack's own tf wins: the derived channel goes (unadvertised).
                if self.tf_channel is not None:
                    self.tf_channel.close()
                self.tf_channel = None
            elif topic.endswith('odom') and self.tf_channel is None and '/tf' not in \
                    self.channels:
                self.tf_channel = FrameTransformsChannel('/tf', context=self.context)

    def write(self, topic, t_ns, data):
        entry = self.channels.get(topic)
        if entry is None:
            return
        channel, msgtype, latched = entry
        data = bytes(data)
        if latched:
            self.latched[topic] = (data, t_ns)
        channel.log(data, log_time=int(t_ns))
        if msgtype == 'rosgraph_msgs/msg/Clock' and t_ns - self.last_time >= TIME_PERIOD_NS:
            self.last_time = t_ns
            self.server.broadcast_time(int(t_ns))
        elif msgtype == 'nav_msgs/msg/Odometry':
            derived = self.tf_channel  # one read: add_topic may close it meanwhile
            if derived is not None and derived.has_sinks():
                derived.log(self._odom_tf(data, msgtype), log_time=int(t_ns))

    def _odom_tf(self, data, msgtype) -> FrameTransforms:
        """Transforms odom frame -> base frame from an odometry message, and base -> scan.

        The lidar sits at the robot's centre in the sim.
        """
        msg = self.types.deserialize_cdr(data, msgtype)
        stamp = Timestamp(msg.header.stamp.sec, msg.header.stamp.nanosec)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        base = msg.child_frame_id or 'base_link'
        return FrameTransforms(transforms=[
            FrameTransform(timestamp=stamp, parent_frame_id=msg.header.frame_id or 'odom',
                           child_frame_id=base, translation=Vector3(x=p.x, y=p.y, z=p.z),
                           rotation=Quaternion(x=q.x, y=q.y, z=q.z, w=q.w)),
            FrameTransform(timestamp=stamp, parent_frame_id=base, child_frame_id=SCAN_FRAME,
                           translation=Vector3(x=0.0, y=0.0, z=0.0),
                           rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        ])

    # ------------------------------------------------------------ ServerListener
    def on_subscribe(self, client, channel_view):
        """A late subscriber to a latched topic gets its last message once more."""
        topic = channel_view.topic
        if topic in self.latched:
            threading.Timer(RESEND_DELAY, self._resend, args=(topic,)).start()

    def _resend(self, topic):
        data, t_ns = self.latched[topic]
        entry = self.channels.get(topic)
        if entry is not None:
            entry[0].log(data, log_time=int(t_ns))

    def close(self):
        """Stop the server."""
        self.server.stop()


def serve(topics=(), host='127.0.0.1', port=DEFAULT_PORT, duration=0.0):
    """Serve a running stack's topics (all when empty) until Ctrl-C or ``duration`` [s]."""
    from mdp_planner.tools.topics import spin_tap

    sink = FoxgloveSink(host, port)
    print(f'Foxglove live view on ws://{host}:{sink.port} (Ctrl-C to stop)', flush=True)
    try:
        spin_tap([sink], topics, 'live_view', duration)
    finally:
        sink.close()


def main(argv=None):
    """Entry point of the ``live_view`` executable."""
    p = argparse.ArgumentParser(prog='live_view', description=__doc__.split('\n\n')[0])
    p.add_argument('--host', default='127.0.0.1',
                   help='address to listen on (0.0.0.0 to reach it from another machine)')
    p.add_argument('--port', type=int, default=DEFAULT_PORT, help='TCP port')
    p.add_argument('--topics', nargs='*', default=[], help='topics to serve (default: all)')
    p.add_argument('--duration', type=float, default=0.0,
                   help='stop after this many wall seconds (default: at Ctrl-C)')
    args = p.parse_args(argv)
    serve(args.topics, args.host, args.port, args.duration)


if __name__ == '__main__':
    main()
