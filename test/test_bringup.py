"""The ``stack`` bringup as a ROS 2 user drives it: namespaces, overrides, no silent fallbacks.

Each drive starts ``stack`` in a subprocess on this test session's domain; the test reads
the nodes' parameters through their parameter services and watches their topics, as any
other node would.
"""

import ast
import contextlib
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from conftest import DEFAULT_MAP, MAPS, PARAMS, ROOT, process_state, spin_until
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from rcl_interfaces.srv import GetParameters
from rclpy.parameter import parameter_value_to_python
from test_stack import STACK, PlanWatcher, assert_valid_plan, check_arrival, scenario

from mdp_planner.bringup import NODES, node_command
from mdp_planner.bringup.monitor import logger_name
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.nodes.qos import LATCHED
from mdp_planner.tools.record import RunRecord


class StackRun:
    """``stack`` in a subprocess; the test spins its own executor meanwhile."""

    def __init__(self, executor, args, timeout):
        self.executor = executor
        self.deadline = time.monotonic() + timeout
        self.started = time.monotonic()
        self.proc = subprocess.Popen(STACK + list(args), stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True)

    def spin_until(self, predicate):
        """Spin until ``predicate()``, the stack's exit or the deadline; the predicate."""
        while not predicate() and self.proc.poll() is None and time.monotonic() < self.deadline:
            self.executor.spin_once(timeout_sec=0.05)
        return predicate()

    def finish(self):
        """Wait for the stack (Ctrl-C at the deadline); return (exit code, output, wall s)."""
        self.spin_until(lambda: False)
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
        try:
            out, _ = self.proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            out, _ = self.proc.communicate()
        return self.proc.returncode, out, time.monotonic() - self.started


def read_parameters(run, node, fqn, names):
    """``names`` of node ``fqn`` through its ``get_parameters`` service, as Python values."""
    client = node.create_client(GetParameters, f'{fqn}/get_parameters')
    assert run.spin_until(client.service_is_ready), f'no parameter service for {fqn}'
    future = client.call_async(GetParameters.Request(names=list(names)))
    assert run.spin_until(future.done), f'{fqn}/get_parameters did not answer'
    return dict(zip(names, (parameter_value_to_python(v) for v in future.result().values)))


def check_file_values(run, node, namespace, doc):
    """Every node in ``namespace`` holds the value ``doc`` gives it, one parameter each."""
    checks = {'map_node': 'n_samples', 'planner_node': 'pso_particles',
              'decision_node': 'q_learning_steps', 'controller_node': 'controller_type',
              'sim_node': 'max_real_time_factor'}
    for name, param in checks.items():
        want = doc[f'/**/{name}']['ros__parameters'][param]
        got = read_parameters(run, node, f'{namespace}/{name}', [param])[param]
        assert got == want, (name, param, got, want)


def test_overrides_win_over_the_params_file_in_any_namespace(ros, tmp_path):
    from mdp_planner.nodes.planner_node import PlannerNode
    overrides = {'smoothing': 'none', 'start': [1.0, 2.0, 0.5], 'use_sim_time': True}
    for namespace in ('', '/robot1', '/fleet/robot2'):
        cmd = node_command('planner_node', str(PARAMS), overrides, namespace, tmp_path)
        node = PlannerNode(cli_args=cmd[cmd.index('--ros-args'):])
        try:
            assert node.get_fully_qualified_name() == f'{namespace}/planner_node'
            assert node.params['smoothing'] == 'none'
            assert list(node.params['start']) == [1.0, 2.0, 0.5]
            assert node.get_parameter('use_sim_time').value is True
            # The file's own values still apply: /**/planner_node and /** alike.
            assert node.params['connect_k'] == 10 and node.params['robot_radius'] == 0.2
        finally:
            node.destroy_node()
    # Why an override file and not -p: a -p rule lands in /**, which the file names
    # first, so its /**/planner_node section wins (rclpy's order of first appearance).
    node = PlannerNode(cli_args=['--ros-args', '--params-file', str(PARAMS),
                                 '-p', 'smoothing:=none'])
    try:
        assert node.params['smoothing'] == 'shortcut'
    finally:
        node.destroy_node()


def test_namespaced_stack_takes_the_params_file_and_drives(executor, tmp_path):
    # The shipped file's keys, with values no node has by default in every section.
    doc = yaml.safe_load(PARAMS.read_text())
    doc['/**/map_node']['ros__parameters']['n_samples'] = 1999   # unused: by-area sampling
    doc['/**/planner_node']['ros__parameters']['pso_particles'] = 23   # unused: shortcut
    doc['/**/decision_node']['ros__parameters']['q_learning_steps'] = 19999
    params = tmp_path / 'params.yaml'
    params.write_text(yaml.safe_dump(doc))
    watcher = PlanWatcher(executor, namespace='/robot1')
    record_path = tmp_path / 'run.json'
    run = StackRun(executor, ['--namespace', 'robot1', '--params-file', str(params),
                              '--goal', '0.55', '0.55', '0', '--timeout', '70',
                              '--record', str(record_path)], timeout=90)
    check_file_values(run, watcher.node, '/robot1', doc)
    assert run.spin_until(lambda: watcher.plans), 'no plan on /robot1/plan'
    topics = dict(watcher.node.get_topic_names_and_types())
    code, out, _ = run.finish()
    assert '/clock' in topics and '/robot1/clock' not in topics, sorted(topics)
    assert '/robot1/odom' in topics and '/odom' not in topics, sorted(topics)
    assert_valid_plan(watcher.plans[0], OccupancyGrid.from_yaml(str(DEFAULT_MAP)),
                      np.array([-2.0, -0.5, 0.0]), np.array([0.55, 0.55, 0.0]))
    check_arrival(RunRecord.load(str(record_path)), code, out)


def test_processes_take_map_start_and_overrides(executor, tmp_path):
    # The README's case: --map, --start and a -p that the params file also sets, one
    # process per node (there the file's node sections used to beat them), in a namespace.
    map_path = MAPS / 'depot.yaml'
    grid, start, goal = scenario(map_path)
    watcher = PlanWatcher(executor, namespace='/robot2')
    maps = []
    watcher.node.create_subscription(OccupancyGridMsg, 'map', maps.append, LATCHED)
    record_path = tmp_path / 'run.json'
    run = StackRun(executor, ['--processes', '--namespace', '/robot2', '--map', str(map_path),
                              '--start', *map(str, start), '--goal', *map(str, goal),
                              '-p', 'planner_node:smoothing:=none', '--timeout', '75',
                              '--record', str(record_path)], timeout=95)
    got = read_parameters(run, watcher.node, '/robot2/planner_node', ['smoothing'])
    assert got['smoothing'] == 'none'
    got = read_parameters(run, watcher.node, '/robot2/sim_node', ['start_pose', 'yaml_filename'])
    assert np.allclose(got['start_pose'], start) and got['yaml_filename'] == str(map_path)
    assert run.spin_until(lambda: maps and watcher.plans), 'no map or no plan'
    code, out, _ = run.finish()
    assert (maps[-1].info.width, maps[-1].info.height) == (grid.width, grid.height)
    assert_valid_plan(watcher.plans[0], grid, start, goal)
    record = RunRecord.load(str(record_path))
    assert math.dist(record.trajectory[0][1:3], start[:2]) < 0.05
    check_arrival(record, code, out)


def test_rejected_goal_ends_the_run_at_once_with_the_reason(executor, tmp_path):
    record_path = tmp_path / 'run.json'
    run = StackRun(executor, ['--goal', '50', '50', '0', '--timeout', '150',
                              '--record', str(record_path)], timeout=170)
    code, out, wall = run.finish()
    assert code == 1, out[-3000:]
    assert wall < 60, out[-3000:]   # the stack's start-up and the planner's answer
    assert 'failed: goal rejected by the planner' in out and 'outside the map' in out, out
    record = RunRecord.load(str(record_path))
    assert not record.success and record.goal_time is not None
    assert any('outside the map' in e for e in record.events), record.events


@pytest.mark.parametrize('case', ['missing file', 'missing image'])
def test_a_map_that_cannot_load_stops_the_stack_before_any_node(executor, tmp_path, case):
    if case == 'missing file':
        map_path = tmp_path / 'nonexistent.yaml'
    else:
        map_path = tmp_path / 'broken.yaml'
        map_path.write_text(yaml.safe_dump({'image': 'gone.pgm', 'resolution': 0.05,
                                            'origin': [0.0, 0.0, 0.0], 'negate': 0,
                                            'occupied_thresh': 0.65, 'free_thresh': 0.25}))
    seen = set()
    watcher = PlanWatcher(executor)

    def look():
        seen.update(watcher.node.get_node_names())
        return False
    run = StackRun(executor, ['--map', str(map_path), '--log-dir', str(tmp_path / 'logs'),
                              '--record', str(tmp_path / 'run.json')], timeout=30)
    run.spin_until(look)
    code, out, wall = run.finish()
    assert code == 2 and str(map_path) in out, out
    assert not seen & set(NODES), seen
    assert not (tmp_path / 'logs').exists() and not (tmp_path / 'run.json').exists()


def test_monitor_knows_the_planner_logger_name():
    # rcl's logger names, the ``name`` field of /rosout: namespace parts joined by dots.
    assert logger_name('/', 'planner_node') == 'planner_node'
    assert logger_name('/robot1', 'planner_node') == 'robot1.planner_node'
    assert logger_name('/fleet/robot2', 'planner_node') == 'fleet.robot2.planner_node'


def test_launch_file_takes_the_arguments_a_distro_user_passes():
    # launch_ros is not among the pip wheels: read the file rather than run it.
    tree = ast.parse((ROOT / 'launch' / 'stack.launch.py').read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)]

    def named(name):
        return [c for c in calls if getattr(c.func, 'id', getattr(c.func, 'attr', '')) == name]
    declared = {c.args[0].value for c in named('DeclareLaunchArgument')}
    assert declared == {'namespace', 'use_sim_time', 'use_sim', 'params_file', 'map'}
    nodes = named('Node')
    names = {kw.value.value for c in nodes for kw in c.keywords if kw.arg == 'name'}
    assert names == set(NODES)
    for call in nodes:
        keywords = {kw.arg: kw.value for kw in call.keywords}
        assert ast.unparse(keywords['namespace']) == 'namespace', ast.unparse(call)
    sim = next(c for c in nodes if any(kw.arg == 'name' and kw.value.value == 'sim_node'
                                       for kw in c.keywords))
    assert 'use_sim' in ast.unparse(sim), 'sim_node must start only with use_sim'


def test_node_processes_die_with_a_killed_stack():
    # The nodes run in sessions of their own; a SIGKILLed stack must not leave them
    # publishing a robot into the next run.
    code = ('import sys, time\n'
            'from mdp_planner.bringup import child_process\n'
            'print(child_process(["sleep", "60"]).pid, flush=True)\n'
            'time.sleep(60)\n')
    parent = subprocess.Popen([sys.executable, '-c', code], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert os.getpgid(child) == child            # its own session: Ctrl-C reaches the stack
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        try:
            if process_state(child) == 'Z':      # dead, waiting for init to reap it
                break
        except FileNotFoundError:
            break
        time.sleep(0.05)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail('the child outlived the killed stack')


@contextlib.contextmanager
def spinning(executor, nodes):
    """Spin ``nodes`` (a list: one added later joins via :func:`join`), then destroy them."""
    for node in nodes:
        executor.add_node(node)
    try:
        yield nodes
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()


def join(executor, nodes, node):
    """Spin ``node`` too, destroyed with ``nodes`` (a :func:`spinning` list)."""
    nodes.append(node)
    executor.add_node(node)


def test_monitor_sends_no_goal_before_the_controller_publishes_cmd_vel(executor):
    """controller_node loads TD3 (torch) for seconds; the goal waited for nothing before.

    Measured on the stack benchmark's pairs: the robot stood 5-15 s of sim time after the
    goal, counted as drive time (td3 median ratio 1.79 against 1.02 once moving).
    """
    from geometry_msgs.msg import Twist
    from rclpy.node import Node

    from mdp_planner.bringup.monitor import StackMonitor
    monitor = StackMonitor(RunRecord(map='', start=[0, 0, 0], goal=[1, 0, 0]),
                           namespace='/ready_probe')
    other = Node('navigator_node', namespace='/ready_probe')  # a cmd_vel user, not a publisher
    other.create_subscription(Twist, 'cmd_vel', lambda _: None, 10)
    with spinning(executor, [monitor, other]) as nodes:
        spin_until(executor, lambda: False, timeout=1.0)
        assert not monitor.controller_ready()
        controller = Node('controller_node', namespace='/ready_probe')
        controller.create_publisher(Twist, 'cmd_vel', 10)
        join(executor, nodes, controller)
        assert spin_until(executor, monitor.controller_ready)


def test_the_goal_waits_for_the_stack_controller_to_say_it_is_ready(executor):
    from geometry_msgs.msg import Twist
    from rclpy.node import Node
    from std_srvs.srv import Trigger

    from mdp_planner.bringup.monitor import StackMonitor
    monitor = StackMonitor(RunRecord(map='', start=[0, 0, 0], goal=[1, 0, 0]),
                           stack_nodes=['controller_node'], namespace='/ask_probe')
    controller = Node('controller_node', namespace='/ask_probe')
    controller.create_publisher(Twist, 'cmd_vel', 10)
    ready = []

    def is_ready(request, response):
        response.success = bool(ready)
        response.message = 'ready' if ready else 'waiting for: /ask_probe/odom'
        return response
    controller.create_service(Trigger, '~/is_ready', is_ready)
    with spinning(executor, [monitor, controller]):
        # Publishes cmd_vel, but is not ready yet: never true in 2 s.
        assert not spin_until(executor, monitor.controller_ready, timeout=2.0)
        assert monitor._controller_said == 'waiting for: /ask_probe/odom'
        ready.append(True)
        assert spin_until(executor, monitor.controller_ready)


def test_the_goal_waits_for_both_ends_of_each_link_of_the_stack(executor):
    from geometry_msgs.msg import Twist
    from rclpy.node import Node

    from mdp_planner.bringup.monitor import StackMonitor
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import LaserScan
    # Only links between nodes the stack runs count: here controller and sim.
    monitor = StackMonitor(RunRecord(map='', start=[0, 0, 0], goal=[1, 0, 0]),
                           stack_nodes=['controller_node', 'sim_node', 'map_node'],
                           namespace='/links_probe')
    assert {link[0] for link in monitor.goal_links} == {'cmd_vel', 'odom', 'scan'}
    controller = Node('controller_node', namespace='/links_probe')
    controller.create_publisher(Twist, 'cmd_vel', 10)
    controller.create_subscription(Odometry, 'odom', lambda _: None, 10)
    with spinning(executor, [monitor, controller]) as nodes:
        spin_until(executor, lambda: False, timeout=1.0)
        assert set(monitor.missing_links()) == {
            'cmd_vel: controller_node -> sim_node', 'odom: sim_node -> controller_node',
            'scan: sim_node -> controller_node'}
        assert not monitor.links_ready()
        sim = Node('sim_node', namespace='/links_probe')
        sim.create_subscription(Twist, 'cmd_vel', lambda _: None, 10)
        sim.create_publisher(Odometry, 'odom', 10)
        spin_until(executor, lambda: len(monitor.missing_links()) <= 1)
        assert monitor.missing_links() == ['scan: sim_node -> controller_node']
        controller.create_subscription(LaserScan, 'scan', lambda _: None, 10)
        sim.create_publisher(LaserScan, 'scan', 10)
        join(executor, nodes, sim)
        assert spin_until(executor, monitor.links_ready) and monitor.missing_links() == []


def test_the_record_says_where_and_when_each_contact_was(ros):
    from std_msgs.msg import UInt32

    from mdp_planner.bringup.monitor import StackMonitor
    record = RunRecord(map='', start=[0, 0, 0], goal=[1, 0, 0])
    monitor = StackMonitor(record, namespace='/contacts_probe')
    try:
        monitor.pose = (1.25, -0.5, 0.75)
        monitor.collisions_callback(UInt32(data=0))
        monitor.collisions_callback(UInt32(data=1))
        monitor.collisions_callback(UInt32(data=1))  # the same count again: no new contact
        contacts = [e for e in record.events if 'contact' in e]
        assert record.collisions == 1 and len(contacts) == 1, record.events
        assert 'contact 1 at (1.25, -0.50), heading 0.75 rad' in contacts[0]
    finally:
        monitor.destroy_node()


def test_monitor_places_no_blocker_before_sim_node_listens(executor):
    """A blocker published before sim_node matched ``blockers`` was lost (volatile topic)."""
    from geometry_msgs.msg import PoseArray
    from rclpy.node import Node

    from mdp_planner.bringup.monitor import StackMonitor
    record = RunRecord(map='', start=[0, 0, 0], goal=[1, 0, 0])
    monitor = StackMonitor(record, demo_blocker=True, namespace='/blocker_probe')
    plain = StackMonitor(RunRecord(map='', start=[0, 0, 0], goal=[1, 0, 0]),
                         namespace='/blocker_probe')
    sim = Node('sim_node', namespace='/blocker_probe')
    nodes = [monitor, plain, sim]
    for node in nodes:
        executor.add_node(node)
    try:
        assert 'sim_node' in monitor.missing_goal_listeners()
        assert 'sim_node' not in plain.missing_goal_listeners()  # no blockers to place
        sim.create_subscription(PoseArray, 'blockers', lambda _: None, 10)
        deadline = time.monotonic() + 10.0
        while 'sim_node' in monitor.missing_goal_listeners() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert 'sim_node' not in monitor.missing_goal_listeners()
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
