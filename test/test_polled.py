"""Gated subscriptions: closed, the executor leaves their messages queued for ``poll``.

Real rclpy nodes on one executor: a closed gate's callback never runs while spinning;
``poll`` runs it on every queued message, oldest first; ``max_age`` drops the stale ones;
an opened gate's messages reach the callback from the executor again. A ``LAZY_CLOCK``
node's sim time moves when it asks ``now()``, and at each ``/clock`` once its gate opens.
"""

import time

from builtin_interfaces.msg import Time
from std_msgs.msg import Int32

from conftest import spin_until, wait_for_subscribers
from mdp_planner.nodes.polled import Gate
from mdp_planner.nodes.qos import RELIABLE

QUIET = 0.5  # [s wall] spun to show that a callback does not run


def make_pair(ros, executor, is_open):
    talker = ros.create_node('gate_talker')
    listener = ros.create_node('gate_listener')
    executor.add_node(talker)
    executor.add_node(listener)
    heard = []
    gate = Gate(listener, is_open=is_open)
    sub = gate.subscribe(Int32, 'gate_numbers', lambda msg: heard.append(msg.data), RELIABLE)
    pub = talker.create_publisher(Int32, 'gate_numbers', RELIABLE)
    assert wait_for_subscribers(executor, pub)
    return pub, gate, sub, heard


def publish(executor, pub, values):
    for v in values:
        pub.publish(Int32(data=v))
    spin_until(executor, lambda: False, timeout=QUIET)  # delivered, and given every chance


def test_a_closed_gate_queues_until_polled_in_order(ros, executor):
    pub, gate, _, heard = make_pair(ros, executor, is_open=False)
    publish(executor, pub, [1, 2, 3])
    assert heard == []                      # the executor never ran the callback
    assert gate.poll() == 3
    assert heard == [1, 2, 3]
    assert gate.poll() == 0                 # taken once
    publish(executor, pub, [4])
    assert heard == [1, 2, 3]
    gate.poll()
    assert heard == [1, 2, 3, 4]


def test_the_queue_keeps_the_latest_depth_messages(ros, executor):
    pub, gate, _, heard = make_pair(ros, executor, is_open=False)
    publish(executor, pub, list(range(25)))  # RELIABLE keeps the last 10
    gate.poll()
    assert heard == list(range(15, 25))


def test_max_age_drops_messages_received_longer_ago(ros, executor):
    pub, gate, sub, heard = make_pair(ros, executor, is_open=False)
    publish(executor, pub, [1, 2])          # received, then QUIET s pass
    pub.publish(Int32(data=3))
    time.sleep(0.05)
    assert gate.poll([sub], max_age=0.3) == 1
    assert heard == [3]


def test_an_open_gate_runs_on_the_executor_and_can_close_and_reopen(ros, executor):
    pub, gate, _, heard = make_pair(ros, executor, is_open=True)
    pub.publish(Int32(data=1))
    assert spin_until(executor, lambda: heard == [1])
    gate.close()
    publish(executor, pub, [2])
    assert heard == [1]
    gate.open()
    assert gate.poll() == 0                 # open: the message is the executor's to take
    assert spin_until(executor, lambda: heard == [1, 2])


def test_poll_after_the_subscription_is_destroyed_takes_nothing(ros, executor):
    pub, gate, sub, heard = make_pair(ros, executor, is_open=False)
    publish(executor, pub, [1])
    gate._node.destroy_subscription(sub)
    assert gate.poll() == 0 and heard == []


def test_a_lazy_clock_moves_when_asked_and_while_its_gate_is_open(ros, executor):
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock

    from mdp_planner.nodes.lifecycle import ManagedNode

    class Lazy(ManagedNode):
        LAZY_CLOCK = True

    node = Lazy('lazy_clock_node', parameter_overrides=[Parameter('use_sim_time', value=True)])
    talker = ros.create_node('clock_talker')
    executor.add_node(node)
    executor.add_node(talker)
    pub = talker.create_publisher(Clock, '/clock', 10)
    assert wait_for_subscribers(executor, pub)

    def tick(sec):
        pub.publish(Clock(clock=Time(sec=sec)))
        spin_until(executor, lambda: False, timeout=QUIET)

    tick(5)
    assert node.get_clock().now().nanoseconds == 0   # the executor left it queued
    assert node.now().nanoseconds == 5 * 10**9        # read when asked
    node.clock_gate.open()
    tick(7)
    assert node.get_clock().now().nanoseconds == 7 * 10**9  # open: a live clock
