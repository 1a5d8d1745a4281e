"""Subscriptions a node reads when it needs them, not each time a message comes.

Every message that wakes rclpy's executor costs a wait-set rebuild in Python: odometry at
20 Hz in each navigation node was most of what an idle stack spent (``benchmarks/cpu.py
--floor``: 2.6 % of a core for a node that takes clock and odometry at 20 Hz, 0.6 % for
one that lets them queue). A closed :class:`Gate` keeps its subscriptions matched, and DDS keeps
their last ``depth`` messages, but the executor never waits on them; :meth:`Gate.poll`
takes what has come and runs the callbacks on the calling thread, as rclcpp's
``Subscription::take`` does for a node that reads a topic at its own pace.
"""

from __future__ import annotations

import threading
import time
from typing import Optional

from rclpy.callback_groups import CallbackGroup
from rclpy.exceptions import InvalidHandle

MAX_TAKE = 1000  # messages per subscription and poll: a flood cannot hold the caller


class Gate(CallbackGroup):
    """A callback group whose subscriptions the executor runs only while the gate is open.

    ``node.create_subscription`` goes through :meth:`subscribe`. Open, they are ordinary
    subscriptions; closed, their messages wait until :meth:`poll` (from any thread) or
    :meth:`open`. Only subscriptions belong here: a closed gate would starve anything else.
    """

    def __init__(self, node, is_open: bool = True):
        super().__init__()
        self._node = node
        self._subs = []
        self._lock = threading.Lock()
        self.is_open = is_open

    # CallbackGroup: reentrant while open; the executor leaves a closed gate alone.
    def can_execute(self, entity) -> bool:
        return self.is_open

    def beginning_execution(self, entity) -> bool:
        return self.is_open

    def ending_execution(self, entity) -> None:
        pass

    def subscribe(self, msg_type, topic: str, callback, qos, **kwargs):
        """``node.create_subscription`` in this gate; the Subscription."""
        sub = self._node.create_subscription(msg_type, topic, callback, qos,
                                             callback_group=self, **kwargs)
        self._subs.append(sub)
        return sub

    def open(self) -> None:
        """Let the executor run the callbacks again (woken, so it need not time out first)."""
        self.is_open = True
        executor = self._node.executor
        if executor is not None:
            executor.wake()

    def close(self) -> None:
        """Leave the messages queued for :meth:`poll` from the executor's next wait on."""
        self.is_open = False

    def poll(self, subs=None, max_age: Optional[float] = None) -> int:
        """Run the callbacks on every message queued since the last poll, oldest first.

        ``subs``: those subscriptions (default: all of the gate's, in the order they were
        made). ``max_age`` [s wall]: a message received longer ago is taken and dropped
        (a reading queued while nobody looked, say). Returns how many were passed on. An
        open gate takes nothing here: its messages are the executor's.
        """
        if self.is_open:
            return 0
        now = time.time_ns()
        passed = 0
        with self._lock:
            for sub in self._subs if subs is None else subs:
                for _ in range(MAX_TAKE):
                    item = self._take(sub)
                    if item is None:
                        break
                    msg, info = item
                    received = info['received_timestamp']  # [ns] system clock; 0: unknown
                    if max_age is not None and 0 < received < now - max_age * 1e9:
                        continue
                    sub.callback(msg)
                    passed += 1
        return passed

    @staticmethod
    def _take(sub):
        """``(message, info)`` queued on ``sub``, or None (none, or ``sub`` destroyed)."""
        try:
            with sub.handle:
                return sub.handle.take_message(sub.msg_type, sub.raw)
        except InvalidHandle:  # destroyed: a cleanup or shutdown under way
            return None
