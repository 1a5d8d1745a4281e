"""End-to-end: the whole stack headless on sim time, driven by a goal, checked from outside.

Each test starts the ``stack`` bringup (all five nodes plus its monitor) in a subprocess
on this test session's ROS domain; an independent subscriber in the test process checks
the ``plan`` it publishes; the run record tells where the robot went.
"""

import math
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from conftest import DEFAULT_MAP, MAPS, PARAMS, spin_until
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Path

from mdp_planner.bringup import NODES, node_command
from mdp_planner.core.keepout import segment_keepout
from mdp_planner.core.maps import rooms_and_doors
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.nodes.conversions import msg_to_points, yaw_to_quaternion
from mdp_planner.nodes.qos import LATCHED, RELIABLE
from mdp_planner.tools.record import RunRecord
from mdp_planner.sim.walkers import WALKER_RADIUS
from mdp_planner.tools.scenarios import sample_start_goal, walkers_across

ROBOT_RADIUS = 0.2
STACK = [sys.executable, '-m', 'mdp_planner.bringup', '--quiet']


class PlanWatcher:
    """An independent ROS node that records every `plan` (and optionally `cmd_vel`)."""

    def __init__(self, executor, name=None, namespace=''):
        import rclpy
        self.node = rclpy.create_node(name or f'watcher_{uuid.uuid4().hex[:8]}',
                                      namespace=namespace)
        executor.add_node(self.node)
        self.plans = []
        self.cmds = []
        self.node.create_subscription(Path, 'plan', lambda m: self.plans.append(
            msg_to_points(m)), LATCHED)
        self.node.create_subscription(Twist, 'cmd_vel', self.cmds.append, RELIABLE)
        self.goal_pub = self.node.create_publisher(PoseStamped, 'goal_pose', RELIABLE)

    def planner_listens(self) -> bool:
        """planner_node subscribes goal_pose (not only navigator_node, which starts sooner)."""
        infos = self.node.get_subscriptions_info_by_topic(self.goal_pub.topic_name)
        return any(info.node_name == 'planner_node' for info in infos)

    def send_goal(self, x, y, yaw=0.0):
        msg = PoseStamped()
        msg.header.frame_id = 'map'
        msg.pose.position.x, msg.pose.position.y = float(x), float(y)
        msg.pose.orientation = yaw_to_quaternion(yaw)
        self.goal_pub.publish(msg)


def run_while_spinning(executor, cmd, timeout, env=None, until=None):
    """Run ``cmd`` to completion while spinning ``executor``; return (returncode, output)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            if until is not None and until():
                break
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
    return proc.returncode, out


def assert_valid_plan(points, grid, start, goal):
    """Starts at the robot, ends at the goal, every segment free on the inflated map."""
    assert len(points) >= 2, 'empty plan'
    assert np.linalg.norm(points[0] - start[:2]) < 0.3, (points[0], start)
    assert np.linalg.norm(points[-1] - goal[:2]) < 0.05, (points[-1], goal)
    inflated = grid.inflate(ROBOT_RADIUS)
    assert inflated.segments_free(points[:-1], points[1:]).all()


def drive(executor, tmp_path, map_path, start, goal, *extra, timeout=150.0):
    """Run the stack once; return (record, plans seen by the watcher, exit code, output).

    ``timeout`` is wall time, generous on purpose: the warehouse drive (11 m, ~120 s of
    sim time at 3x) took 57 s alone on a 2-core machine; speed is the benchmark's to judge.
    """
    watcher = PlanWatcher(executor)
    record_path = tmp_path / 'run.json'
    cmd = STACK + ['--map', str(map_path), '--start', *map(str, start), '--goal',
                   *map(str, goal), '--timeout', str(timeout - 15), '--record',
                   str(record_path), *extra]
    code, out = run_while_spinning(executor, cmd, timeout)
    assert record_path.exists(), out
    return RunRecord.load(str(record_path)), watcher.plans, code, out + log_tail(tmp_path)


def log_tail(folder, lines=25) -> str:
    """The end of the run's node log: what a failed drive's assertion shows first."""
    log = folder / 'stack.log'
    if not log.exists():
        return ''
    return '\n--- stack.log, last lines ---\n' + '\n'.join(
        log.read_text(errors='replace').splitlines()[-lines:])


def check_arrival(record, code, out):
    assert record.success, out[-3000:]
    assert code == 0, out[-3000:]
    assert record.collisions == 0
    x, y = record.trajectory[-1][1:3]
    assert math.hypot(x - record.goal[0], y - record.goal[1]) <= record.goal_tolerance


def scenario(map_path, seed=3):
    grid = OccupancyGrid.from_yaml(str(map_path))
    start, goal = sample_start_goal(grid, 1, seed=seed, min_distance=2.5,
                                    max_distance=4.5)[0]
    return grid, start, goal


@pytest.mark.parametrize('name', ['tb3_sandbox', 'depot', 'warehouse'])
def test_drive_on_real_map(executor, tmp_path, name):
    map_path = MAPS / f'{name}.yaml'
    grid, start, goal = scenario(map_path)
    record, plans, code, out = drive(executor, tmp_path, map_path, start, goal)
    assert plans, out[-3000:]
    assert_valid_plan(plans[0], grid, start, goal)
    check_arrival(record, code, out)


def test_drive_on_depot_with_its_keepout_mask(executor, tmp_path):
    # depot_keepout in config/maps is a Nav2 keepout-filter mask for depot, not a map:
    # map_node serves it on keepout_mask, and no plan segment may cross a lethal cell.
    grid = OccupancyGrid.from_yaml(str(MAPS / 'depot.yaml'))
    mask_path = MAPS / 'depot_keepout.yaml'
    mask = OccupancyGrid.from_yaml(str(mask_path))
    allowed = OccupancyGrid(np.where(mask.data >= 100, 100, grid.data).astype(np.int8),
                            grid.resolution, grid.origin)
    # Seed 28: the straight line is free on the map but crosses a keepout column.
    start, goal = sample_start_goal(allowed, 1, seed=28, min_distance=2.5,
                                    max_distance=4.5)[0]
    line = start[None, :2], goal[None, :2]
    assert grid.inflate(ROBOT_RADIUS).segments_free(*line)[0]
    assert segment_keepout(mask, *line)[0].all()
    record, plans, code, out = drive(executor, tmp_path, MAPS / 'depot.yaml', start, goal,
                                     '-p', f'map_node:keepout_filename:={mask_path}')
    assert plans, out[-3000:]
    assert_valid_plan(plans[0], grid, start, goal)
    pts = plans[0]
    forbidden, _ = segment_keepout(mask, pts[:-1], pts[1:])
    assert not forbidden.any(), pts
    check_arrival(record, code, out)


def test_drive_through_rooms_and_doors(executor, tmp_path):
    grid = rooms_and_doors(rows=2, cols=3, seed=4)
    map_path = grid.to_yaml(str(tmp_path / 'rooms.yaml'))
    # From the middle of the first room to the middle of the last one: through doors.
    xmin, ymin, xmax, ymax = grid.bounds()
    cells = np.argwhere(grid.inflate(0.45).free_mask())
    pts = grid.cell_to_world(cells[:, ::-1])
    start = pts[np.argmin(np.hypot(pts[:, 0] - xmin, pts[:, 1] - ymin))]
    goal = pts[np.argmin(np.hypot(pts[:, 0] - (xmin + (xmax - xmin) * 0.55),
                                  pts[:, 1] - ymin))]
    start, goal = [*start, 0.0], [*goal, 0.0]
    record, plans, code, out = drive(executor, tmp_path, map_path, start, goal, timeout=90)
    assert plans, out[-3000:]
    assert_valid_plan(plans[0], grid, np.array(start), np.array(goal))
    check_arrival(record, code, out)


@pytest.mark.parametrize('turn', ['rotate_to_heading', 'wide_arc_then_recovery'])
def test_start_facing_away_from_a_doorway(executor, tmp_path, turn):
    """The path leaves through a door at 70 deg off the start heading, the jamb 0.35 m away.

    With the stack's rotate_to_heading_angle the robot turns first; allowed to arc from
    1 rad off the heading, it comes within the jamb's safety distance and has to back off
    and thread through (before the recovery existed it waited there for ever).
    """
    grid = rooms_and_doors(rows=3, cols=3, seed=0)
    map_path = grid.to_yaml(str(tmp_path / 'office.yaml'))
    # rotate_to_heading_angle and the recovery are pure pursuit's (also TD3's fallback).
    extra = ['-p', 'controller_node:controller_type:=pure_pursuit']
    if turn != 'rotate_to_heading':
        extra += ['-p', 'controller_node:rotate_to_heading_angle:=1.0']
    record, plans, code, out = drive(executor, tmp_path, map_path, (9.375, 9.475, 0.67),
                                     (8.925, 13.575, 1.442), *extra)
    check_arrival(record, code, out)


def test_blocked_corridor_reroutes(executor, tmp_path):
    record, plans, code, out = drive(executor, tmp_path, DEFAULT_MAP, (-2.0, -0.5, 0.0),
                                     (1.9, 0.5, 0.0), '--demo-blocker')
    check_arrival(record, code, out)
    assert record.blockers, 'no blocker was placed'
    assert record.route_changes() >= 1, out[-3000:]
    bx, by = record.blockers[-1]['poses'][0]
    traj = np.asarray(record.trajectory)
    # The robot (radius 0.105 m) never overlapped the 0.5 m blocker box (axis-aligned): the
    # distance from its centre to the box, corners included, stays above 0.1 m.
    outside = np.maximum(np.abs(traj[:, 1:3] - (bx, by)) - 0.25, 0.0)
    assert np.hypot(outside[:, 0], outside[:, 1]).min() > 0.1


def test_q_learning_reroutes_around_the_blocker(executor, tmp_path):
    record, plans, code, out = drive(executor, tmp_path, DEFAULT_MAP, (-2.0, -0.5, 0.0),
                                     (1.9, 0.5, 0.0), '--demo-blocker',
                                     '-p', 'decision_node:solver:=q_learning')
    check_arrival(record, code, out)
    assert record.blockers, 'no blocker was placed'
    assert record.route_changes() >= 1, out[-3000:]


def test_a_walker_crossing_the_route_is_let_by(executor, tmp_path):
    """A person paces across the robot's way (a drive benchmark scenario): no contact.

    The robot meets the walker on the way (they come within a metre of each other at the
    same sim time), the record lists the walker and its moving trajectory, and the robot
    arrives with no collision: the walker waits for a robot in its way, the controller
    stops for a walker in front.
    """
    map_path = MAPS / 'warehouse.yaml'
    grid, start, goal = scenario(map_path, seed=5)
    walkers = walkers_across(grid.inflate(WALKER_RADIUS), start, goal, 1,
                             np.random.default_rng(0))
    assert len(walkers) == 1
    record, plans, code, out = drive(executor, tmp_path, map_path, start, goal,
                                     '--walker', *map(str, walkers[0]))
    check_arrival(record, code, out)
    assert [w['segment'] + [w['speed']] for w in record.walkers] == walkers
    walked = np.asarray(record.walkers[0]['trajectory'])
    assert np.ptp(walked[:, 1:3], axis=0).max() > 0.5, 'the walker did not walk'
    robot = np.asarray(record.trajectory)
    at = np.column_stack([np.interp(walked[:, 0], robot[:, 0], robot[:, i]) for i in (1, 2)])
    during = (walked[:, 0] >= robot[0, 0]) & (walked[:, 0] <= robot[-1, 0])
    gap = np.hypot(*(walked[during, 1:3] - at[during]).T).min()
    assert gap < 1.0, f'the robot never met the walker (closest {gap:.2f} m)'


def test_one_process(executor, tmp_path):
    record, plans, code, out = drive(executor, tmp_path, DEFAULT_MAP, (-2.0, -0.5, 0.0),
                                     (0.55, 0.55, 0.0), '--one-process', timeout=90)
    assert plans
    check_arrival(record, code, out)


def test_bad_goals_give_empty_plans_and_nodes_keep_running(executor, tmp_path):
    watcher = PlanWatcher(executor)
    cmd = STACK + ['--serve', '--timeout', '60']
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        assert spin_until(executor, watcher.planner_listens, timeout=30)
        # Inside a pillar, then outside the map; a good goal between them, since an empty
        # plan identical to the latched one is not republished.
        for bad in ((0.0, 0.0), (50.0, 50.0)):
            n = len(watcher.plans)
            watcher.send_goal(*bad)
            assert spin_until(executor, lambda: len(watcher.plans) > n, timeout=15), bad
            assert len(watcher.plans[-1]) == 0, bad
            # On an empty plan the robot stops (within a command or two) and stays stopped.
            cmds = len(watcher.cmds)
            spin_until(executor, lambda: False, timeout=1.5)
            speeds = [abs(c.linear.x) + abs(c.angular.z) for c in watcher.cmds[cmds:]]
            if watcher.cmds:  # a controller that never commanded has not moved either
                last = watcher.cmds[-1]
                assert abs(last.linear.x) + abs(last.angular.z) < 1e-9, speeds
            first_stop = next((i for i, v in enumerate(speeds) if v < 1e-9), len(speeds))
            assert first_stop <= 3 and all(v < 1e-9 for v in speeds[first_stop:]), speeds
            # Every node is still there: a good goal now gets a good plan.
            n = len(watcher.plans)
            watcher.send_goal(1.9, 0.5)
            assert spin_until(executor, lambda: len(watcher.plans) > n, timeout=15)
            assert len(watcher.plans[-1]) >= 2
        assert proc.poll() is None
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.communicate(timeout=20)


def test_planner_restart_recovers_from_latched_topics(executor, tmp_path):
    watcher = PlanWatcher(executor)
    overrides = {'use_sim_time': True}
    planner_cmd = node_command('planner_node', str(PARAMS), overrides, directory=tmp_path)
    others = [n for n in NODES if n != 'planner_node']
    record_path = tmp_path / 'run.json'
    stack = subprocess.Popen(STACK + ['--nodes', *others, '--goal', '1.9', '0.5', '0',
                                      '--timeout', '70', '--record', str(record_path)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
    planner = subprocess.Popen(planner_cmd, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert spin_until(executor, lambda: watcher.plans, timeout=40), 'no first plan'
        planner.send_signal(signal.SIGKILL)
        planner.wait(timeout=10)
        planner = subprocess.Popen(planner_cmd, start_new_session=True,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # The new planner has the latched map and roadmap, so a goal gets a plan at once.
        # Until discovery has seen the new planner, a goal may reach nobody: resend it.
        n = len(watcher.plans)
        deadline = time.monotonic() + 30
        while len(watcher.plans) <= n and time.monotonic() < deadline:
            watcher.send_goal(1.9, 0.5)
            spin_until(executor, lambda: len(watcher.plans) > n, timeout=1.0)
        assert len(watcher.plans) > n, 'the restarted planner never planned'
        assert len(watcher.plans[-1]) >= 2
        code, out = stack.wait(timeout=80), stack.stdout.read()
    finally:
        for proc in (stack, planner):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
                proc.wait(timeout=20)
    check_arrival(RunRecord.load(str(record_path)), code, out)


def test_controller_stops_when_odometry_goes_silent(executor, tmp_path):
    watcher = PlanWatcher(executor)
    others = [n for n in NODES if n != 'sim_node']
    sim = subprocess.Popen(node_command('sim_node', str(PARAMS), {'yaml_filename': str(
        DEFAULT_MAP), 'start_pose': [-2.0, -0.5, 0.0]}, directory=tmp_path),
        start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stack = subprocess.Popen(STACK + ['--nodes', *others, '--goal', '1.9', '0.5', '0',
                                      '--timeout', '60'],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
    try:
        moving = lambda: any(abs(c.linear.x) > 0.05 for c in watcher.cmds[-5:])  # noqa: E731
        assert spin_until(executor, moving, timeout=45), 'the robot never started'
        sim.send_signal(signal.SIGKILL)
        sim.wait(timeout=10)
        # Odometry is gone (and with it sim time): the controller must command a stop.
        assert spin_until(executor, lambda: watcher.cmds and abs(
            watcher.cmds[-1].linear.x) < 1e-6 and abs(watcher.cmds[-1].angular.z) < 1e-6,
            timeout=10)
    finally:
        for proc in (stack, sim):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
                proc.communicate(timeout=20)


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which('ip') is None,
                    reason='network namespaces need root and iproute2')
def test_two_hosts_over_a_veth_pair(tmp_path):
    """Nodes split across two network namespaces: Fast DDS over UDP, as on two machines."""
    tag = uuid.uuid4().hex[:6]
    ns = [f'mdpA{tag}', f'mdpB{tag}']
    veth = [f'va{tag}', f'vb{tag}']
    addr = ['10.213.7.1', '10.213.7.2']

    def sh(*cmd):
        subprocess.run(cmd, check=True, capture_output=True, timeout=20)
    try:
        for n in ns:
            sh('ip', 'netns', 'add', n)
        sh('ip', 'link', 'add', veth[0], 'type', 'veth', 'peer', 'name', veth[1])
        for n, v, a in zip(ns, veth, addr):
            sh('ip', 'link', 'set', v, 'netns', n)
            sh('ip', 'netns', 'exec', n, 'ip', 'addr', 'add', f'{a}/24', 'dev', v)
            sh('ip', 'netns', 'exec', n, 'ip', 'link', 'set', v, 'up', 'multicast', 'on')
            sh('ip', 'netns', 'exec', n, 'ip', 'link', 'set', 'lo', 'up')
            sh('ip', 'netns', 'exec', n, 'ip', 'route', 'add', '224.0.0.0/4', 'dev', v)
        # UDP only (no shared memory between the "hosts"), discovery across the subnet.
        env = dict(os.environ, FASTDDS_BUILTIN_TRANSPORTS='UDPv4',
                   ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET')
        record_path = tmp_path / 'run.json'
        host_b = subprocess.Popen(
            ['ip', 'netns', 'exec', ns[1], *STACK, '--serve', '--timeout', '80',
             '--nodes', 'map_node', 'planner_node', 'decision_node'],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        host_a = subprocess.run(
            ['ip', 'netns', 'exec', ns[0], *STACK, '--timeout', '70', '--nodes', 'sim_node',
             'controller_node', '--goal', '0.55', '0.55', '0', '--record',
             str(record_path)], env=env, capture_output=True, text=True, timeout=90)
        host_b.send_signal(signal.SIGINT)
        out_b, _ = host_b.communicate(timeout=20)
        out = host_a.stdout + host_a.stderr + '\nhost B:\n' + out_b
        check_arrival(RunRecord.load(str(record_path)), host_a.returncode, out)
    finally:
        for n in ns:
            subprocess.run(['ip', 'netns', 'del', n], capture_output=True)
