"""Parameters: a bad value in a parameter file stops the node with the reason; lists set
through the parameter service are accepted. Real nodes, in-process and as processes."""

import os
import subprocess
import sys

import pytest
from conftest import ROOT, spin_until
from rclpy.parameter import Parameter

from mdp_planner.nodes.parameters import Param, ParameterError, ParameterSet

SPECS = [
    Param('count', 10, 'an integer', low=1, high=100),
    Param('gain', 0.5, 'a number', low=0.0, high=1.0),
    Param('mode', 'a', 'a choice', choices=('a', 'b')),
    Param('pose', [0.0, 0.0, 0.0], 'a list of numbers',
          check=lambda v: None if len(v) == 3 else 'must be [x, y, yaw]'),
]


def make_node(name, **overrides):
    import rclpy
    node = rclpy.create_node(name, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()])
    try:
        node.params = ParameterSet(node, SPECS)
    except ParameterError:
        node.destroy_node()
        raise
    return node


@pytest.mark.parametrize('name, value, words', [
    ('count', 'lots', ["count='lots'", 'must be an integer', 'an integer in [1, 100]']),
    ('count', 1e9, ['count=1000000000.0', 'an integer in [1, 100]']),
    ('count', 1000, ['count=1000', 'above its maximum 100']),
    ('gain', 'high', ["gain='high'", 'must be a number', 'a number in [0.0, 1.0]']),
    ('gain', 2.0, ['gain=2.0', 'above its maximum 1.0']),
    ('mode', 'c', ["mode='c'", "one of ['a', 'b']"]),
    ('pose', [1.0, 2.0], ['pose=[1.0, 2.0]', 'must be [x, y, yaw]']),
])
def test_bad_override_is_an_error_not_the_default(ros, name, value, words):
    with pytest.raises(ParameterError) as info:
        make_node('bad_override', **{name: value})
    message = str(info.value)
    assert message.startswith(f'invalid parameter {name}=')
    assert all(w in message for w in words), message


def test_every_bad_override_is_reported_at_once(ros):
    with pytest.raises(ParameterError, match='count=.*; invalid parameter gain='):
        make_node('two_bad', count='lots', gain=-1.0)


def test_integer_lists_and_arrays_are_lists_of_floats(ros, executor):
    from rclpy.parameter_client import AsyncParameterClient
    node = make_node('lists', pose=[2, 2, 0])
    executor.add_node(node)
    assert node.params['pose'] == [2.0, 2.0, 0.0]
    assert all(isinstance(v, float) for v in node.params['pose'])
    # Through the parameter service a double array arrives as array('d', ...).
    client_node = __import__('rclpy').create_node('lists_client')
    executor.add_node(client_node)
    client = AsyncParameterClient(client_node, 'lists')
    assert spin_until(executor, lambda: client.services_are_ready(), timeout=10.0)
    future = client.set_parameters([Parameter('pose', value=[1.5, -2.0, 0.25])])
    assert spin_until(executor, future.done, timeout=10.0)
    assert future.result().results[0].successful, future.result().results[0].reason
    assert node.params['pose'] == [1.5, -2.0, 0.25]
    future = client.set_parameters([Parameter('pose', value=[1, 2, 3])])
    assert spin_until(executor, future.done, timeout=10.0)
    assert future.result().results[0].successful
    assert node.params['pose'] == [1.0, 2.0, 3.0]
    future = client.set_parameters([Parameter('pose', value=['a', 'b', 'c'])])
    assert spin_until(executor, future.done, timeout=10.0)
    result = future.result().results[0]
    assert not result.successful and 'list of numbers' in result.reason
    assert node.params['pose'] == [1.0, 2.0, 3.0]


def test_planner_start_set_through_the_parameter_service(ros, executor):
    from rclpy.parameter_client import AsyncParameterClient

    from mdp_planner.nodes.planner_node import PlannerNode
    node = PlannerNode()
    executor.add_node(node)
    client_node = __import__('rclpy').create_node('planner_params_client')
    executor.add_node(client_node)
    client = AsyncParameterClient(client_node, 'planner_node')
    assert spin_until(executor, lambda: client.services_are_ready(), timeout=10.0)
    future = client.set_parameters([Parameter('start', value=[1.0, 2.0, 0.5])])
    assert spin_until(executor, future.done, timeout=10.0)
    assert future.result().results[0].successful, future.result().results[0].reason
    assert node.get_parameter('start').value.tolist() == [1.0, 2.0, 0.5]
    assert node.params['start'] == [1.0, 2.0, 0.5]


def run_node(module, params_yaml, tmp_path, *args):
    """Start ``module`` as its own process with a parameter file; return (code, output)."""
    path = tmp_path / 'params.yaml'
    path.write_text(params_yaml)
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED='1')
    proc = subprocess.run(
        [sys.executable, '-m', module, '--ros-args', '--params-file', str(path), *args],
        capture_output=True, text=True, timeout=90, env=env, cwd=str(ROOT))
    return proc.returncode, proc.stdout + proc.stderr


@pytest.mark.parametrize('module, params_yaml, words', [
    ('mdp_planner.nodes.map_node', 'map_node:\n  ros__parameters:\n    n_samples: lots\n',
     ["invalid parameter n_samples='lots'", 'an integer in [1, 1000000]']),
    ('mdp_planner.nodes.map_node',
     'map_node:\n  ros__parameters:\n    yaml_filename: /nonexistent/map.yaml\n',
     ["invalid parameter yaml_filename='/nonexistent/map.yaml'", 'not found']),
    ('mdp_planner.nodes.planner_node',
     'planner_node:\n  ros__parameters:\n    pso_particles: 1e9\n',
     ['invalid parameter pso_particles=1000000000.0', 'an integer in [2, 1000]']),
    ('mdp_planner.nodes.planner_node',
     'planner_node:\n  ros__parameters:\n    pso_particles: 5000\n',
     ['invalid parameter pso_particles=5000', 'above its maximum 1000']),
])
def test_bad_params_file_stops_the_node_with_the_reason(tmp_path, module, params_yaml, words):
    code, output = run_node(module, params_yaml, tmp_path)
    assert code == 1, output
    assert '[ERROR]' in output and all(w in output for w in words), output
    assert 'Traceback' not in output, output   # a clean exit with the reason, not a crash
