"""Fuzz each node, bounded: generated malformed messages and bad parameters (hypothesis).

Every node runs in this process beside a driver that publishes malformed messages on each
topic the node subscribes, calls its services with bad requests and sets bad parameters,
then checks that good input still gets good output (benchmarks/fuzz.py has the campaigns
and oracles; its long run is the benchmark). Derandomized, so a CI failure reproduces;
hypothesis prints the smallest failing batch. The file is named to run last: its
in-process campaigns leave process-wide ROS state (logger settings of the node names) that
broke later node tests in the same session (test_map_node's log checks); the cause is open.
"""

import importlib.util
import math

import numpy as np
import pytest
from geometry_msgs.msg import Twist

from conftest import ROOT

_spec = importlib.util.spec_from_file_location('fuzz_campaigns', ROOT / 'benchmarks' / 'fuzz.py')
fuzz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz)

# About this many batches per node (1..5 generated cases each, at least one batch per
# topic, flood, service and the parameters): ~60 s in all on a quiet 2-core machine.
EXAMPLES = {'planner_node': 16, 'controller_node': 11, 'decision_node': 13, 'sim_node': 10,
            'map_node': 9, 'map_node_file': 6, 'navigator_node': 18}


@pytest.mark.parametrize('name', sorted(EXAMPLES))
def test_node_survives_malformed_input_and_keeps_serving(ros, executor, name):
    target = fuzz.TARGETS[name](executor, name)
    # shrink=True: the first finding fails the test with hypothesis' smallest batch.
    stats = fuzz.campaign(target, EXAMPLES[name], derandomize=True, shrink=True)
    # Every topic, flood, service and the parameters were tried.
    assert set(stats['batches']) == set(target.batches())
    assert all(count >= 1 for count in stats['batches'].values())


def test_every_subscription_of_every_node_is_fuzzed(ros, executor):
    """The campaigns cover each topic a node subscribes, read from the live graph."""
    for name in ('planner_node', 'decision_node', 'controller_node', 'sim_node',
                 'navigator_node'):
        target = fuzz.TARGETS[name](executor, f'cover_{name}')
        subscribed = {topic.lstrip('/') for topic, _ in
                      target.node.get_subscriber_names_and_types_by_node(
                          target.node.get_name(), target.node.get_namespace())}
        fuzzed = {t.lstrip('/') for t in target.strategies}
        # clock: the sim clock (use_sim_time), parameter_events: rclpy's own.
        assert subscribed - fuzzed <= {'clock', 'parameter_events'}, name
        executor.remove_node(target.node)
        target.node.destroy_node()


def test_a_planted_crash_and_a_planted_nan_command_are_caught(ros, executor, monkeypatch):
    """The oracles can fail: a scan check that raises, and a controller that sends NaN."""
    from mdp_planner.nodes import controller_node
    target = fuzz.ControllerTarget(executor, 'planted')
    target.good('scan')

    def broken_check(msg):
        raise ValueError('planted')  # as SectorBinner raised for a NaN angle_increment
    monkeypatch.setattr(controller_node, 'check_laser_scan', broken_check)
    with pytest.raises(fuzz.Failure) as caught:
        target.run('scan', [fuzz.scan_msg()])
    assert caught.value.kind == 'crash' and 'ValueError' in caught.value.detail
    monkeypatch.undo()
    target.good('scan')

    def nan_command(v, omega):
        msg = Twist()
        msg.linear.x, msg.angular.z = float(v), math.nan
        target.node.cmd_pub.publish(msg)
    target.node._publish = nan_command
    with pytest.raises(fuzz.Failure) as caught:
        target.run('odom', [fuzz.pose_msg(fuzz.Odometry, 'odom', np.inf, 0.0)])
    assert caught.value.kind == 'wrong_output' and 'non-finite' in caught.value.detail
