"""A tap on a running stack: every topic (or the chosen ones) as raw CDR bytes.

:class:`TopicTap` finds topics as they appear in the ROS graph, subscribes with
``raw=True`` (the bytes stay as published, nothing is deserialised) and with a QoS that
matches what the publishers offer (latched topics are subscribed transient-local, so a
late tap still gets the map), and hands each message to its sinks: the bag recorder and
the Foxglove live view. Times are sim time from ``clock`` [ns], read from the raw bytes:
the time a message was taken, as rosbag2 stamps it. ``clock`` is subscribed one deep, so a
tap that lags keeps no stale clock (and records fewer clock messages than were sent).
"""

from __future__ import annotations

import importlib
import struct

from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)

#: Graph plumbing, not the stack's data.
SKIPPED = {'/rosout', '/parameter_events'}
DISCOVERY_PERIOD = 0.2  # [s] wall time between looks at the graph
# Messages a subscription may queue while the tap is busy or starved of CPU: 20 s of a
# 50 Hz topic. At 100, a loaded machine lost seconds of odom (the reader's history
# overwrites, whatever the publisher's depth).
DEPTH = 1000
DRAIN_QUIET = 0.3  # [s] wall time without a message that ends the drain at shutdown
DRAIN_MAX = 3.0    # [s] wall time the drain may take at most
#: Node name of the stack's own tap (``stack --bag`` / ``--foxglove``); the monitor waits
#: for it among the ``goal_pose`` subscribers so that the bag holds the goal.
TAP_NAME = 'stack_tap'
# The clock only stamps the other messages: its latest value, never a backlog (a clock
# subscription that matched before odom's lagged 3 s behind it on a loaded machine).
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'


def clock_ns(cdr: bytes) -> int:
    """Sim time [ns] in a raw rosgraph_msgs/Clock (4-byte CDR header, int32 sec, uint32 ns)."""
    sec, nanosec = struct.unpack_from('<iI' if cdr[1] == 1 else '>iI', cdr, 4)
    return sec * 1_000_000_000 + nanosec


def subscription_qos(offered, depth: int = DEPTH) -> QoSProfile:
    """A QoS that matches every offered profile (rosbag2's rule).

    Reliable and transient-local only when every publisher offers them, so a best-effort
    ``scan`` still connects and a latched ``map`` still arrives late.
    """
    reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE
                                     for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                    for q in offered)
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=(ReliabilityPolicy.RELIABLE if reliable
                                   else ReliabilityPolicy.BEST_EFFORT),
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE),
                      liveliness=LivelinessPolicy.AUTOMATIC)


def hidden(topic: str) -> bool:
    """Whether ``topic`` is a hidden one: a part starts ``_``, as in action feedback.

    ``ros2 bag record`` leaves hidden topics out unless asked; so does the tap.
    """
    return any(part.startswith('_') for part in topic.split('/'))


def resolve(name: str, namespace: str = '/') -> str:
    """A topic name as the graph lists it (``scan`` -> ``/scan``)."""
    if name.startswith('/'):
        return name
    return namespace.rstrip('/') + '/' + name


class TopicTap(Node):
    """Subscribe raw to every topic of the graph (or ``topics``) and feed ``sinks``.

    A sink has ``add_topic(topic, msgtype, offered_qos)`` (called once per topic before
    its first message; ``msgtype`` like ``nav_msgs/msg/Odometry``, ``offered_qos`` the
    publishers' rclpy QoS profiles) and ``write(topic, sim_time_ns, cdr_bytes)``.
    """

    def __init__(self, sinks, topics=(), name='topic_tap', **kwargs):
        super().__init__(name, **kwargs)
        self.sinks = list(sinks)
        self.wanted = {resolve(t, self.get_namespace()) for t in topics}
        self.now_ns = 0
        self.received = 0  # messages handed to the sinks so far
        self.types = {}
        self._subs = {}
        self._untapped = set()  # types without a Python class, warned about once
        self.discover()
        self.create_timer(DISCOVERY_PERIOD, self.discover)

    def discover(self):
        """Subscribe to the topics that appeared since the last look."""
        for topic, types in self.get_topic_names_and_types():
            if topic in self._subs or topic in SKIPPED or len(types) != 1:
                continue
            if topic not in self.wanted and (self.wanted or hidden(topic)):
                continue
            offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)]
            if not offered:
                continue
            msg_class = self._message_class(types[0])
            if msg_class is None:
                continue
            self.types[topic] = types[0]
            for sink in self.sinks:
                sink.add_topic(topic, types[0], offered)
            self._subs[topic] = self.create_subscription(
                msg_class, topic, self._callback(topic),
                subscription_qos(offered, 1 if types[0] == CLOCK_TYPE else DEPTH), raw=True)

    def _message_class(self, msgtype: str):
        package, _, name = msgtype.rpartition('/')
        try:
            return getattr(importlib.import_module(package.replace('/', '.')), name)
        except (AttributeError, ImportError, ValueError):
            if msgtype not in self._untapped:
                self._untapped.add(msgtype)
                self.get_logger().warning(f'no Python message package for {msgtype}; '
                                          'not tapped')
            return None

    def _callback(self, topic):
        is_clock = self.types[topic] == CLOCK_TYPE

        def callback(data: bytes):
            self.received += 1
            if is_clock:
                self.now_ns = clock_ns(data)
            for sink in self.sinks:
                sink.write(topic, self.now_ns, data)
        return callback


def spin_tap(sinks, topics=(), name='topic_tap', duration: float = 0.0) -> None:
    """Tap a running stack into ``sinks`` until Ctrl-C, or ``duration`` wall seconds [s].

    At Ctrl-C (SIGINT) it first takes what the subscriptions still hold, until no message
    came for ``DRAIN_QUIET`` s: a tap that fell behind a fast sim would lose its tail.
    """
    import signal
    import threading
    import time

    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda signum, frame: stop.set())
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    tap = TopicTap(sinks, topics=topics, name=name)
    executor = SingleThreadedExecutor()
    executor.add_node(tap)
    t0 = time.monotonic()
    try:
        while (rclpy.ok() and not stop.is_set()
               and (duration <= 0 or time.monotonic() - t0 < duration)):
            executor.spin_once(timeout_sec=0.1)
        _drain(executor, tap)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        signal.signal(signal.SIGINT, previous)
        executor.remove_node(tap)
        tap.destroy_node()
        rclpy.try_shutdown()


def _drain(executor, tap) -> None:
    """Spin until ``tap`` heard nothing for DRAIN_QUIET s (DRAIN_MAX s at most)."""
    import time

    import rclpy

    start = last = time.monotonic()
    count = tap.received
    while rclpy.ok() and time.monotonic() - last < DRAIN_QUIET:
        if time.monotonic() - start > DRAIN_MAX:
            return
        executor.spin_once(timeout_sec=0.05)
        if tap.received != count:
            count, last = tap.received, time.monotonic()


def main(argv=None):
    """The stack's own tap process (``stack --bag`` / ``--foxglove``): bag, live view or both.

    Its own process, so that its callbacks never wait for the nodes' interpreter lock: in
    the stack's process a busy node delayed the tap long enough for the 10-deep reliable
    odom queue to overwrite messages it had not taken yet.
    """
    import argparse
    import json
    p = argparse.ArgumentParser(prog='topic_tap', description=main.__doc__.split('\n\n')[0])
    p.add_argument('--bag', default='', help='bag folder to create')
    p.add_argument('--settings', default='{}', help='JSON run settings for the bag metadata')
    p.add_argument('--foxglove-port', type=int, default=-1, help='live view port (-1: none)')
    args = p.parse_args(argv)
    sinks = []
    if args.bag:
        from mdp_planner.tools.bag import BagSink
        sinks.append(BagSink(args.bag, settings=json.loads(args.settings)))
    if args.foxglove_port >= 0:
        from mdp_planner.tools.live_view import FoxgloveSink
        sinks.append(FoxgloveSink(port=args.foxglove_port))
    try:
        spin_tap(sinks, name=TAP_NAME)
    finally:
        for sink in sinks:
            sink.close()


if __name__ == '__main__':
    main()
