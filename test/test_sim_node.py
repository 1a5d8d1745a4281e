"""sim_node on sim time: cmd_vel in, odom/scan/clock/collisions out, watchdog, blockers, reset.

Where the robot is comes from ``amcl_pose`` (the sim's localisation stand-in, ground truth
in the map frame, 5 Hz: read at rest); ``odom`` is in the odom frame (test_frames.py checks
the frames, TF and drift).
"""

import math
import time

import numpy as np
import pytest

from conftest import DEFAULT_MAP, PARAMS, spin_until, wait_for_subscribers

START = [-2.0, -0.5, 0.0]  # free space on the TurtleBot3 sandbox, facing +x


class Probe:
    """The other side of sim_node: publishes commands and blockers, keeps what comes back."""

    def __init__(self, ros, executor):
        from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped, Twist
        from nav_msgs.msg import Odometry
        from rclpy.node import Node
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import LaserScan
        from std_msgs.msg import UInt32
        from std_srvs.srv import Empty

        from mdp_planner.nodes.qos import LATCHED, RELIABLE, SENSOR
        self.node = Node('sim_probe')
        executor.add_node(self.node)
        self.executor = executor
        self.odom, self.scans, self.clock, self.collisions = [], [], [], []
        self.poses = []  # amcl_pose
        self.cmd_pub = self.node.create_publisher(Twist, 'cmd_vel', RELIABLE)
        self.blocker_pub = self.node.create_publisher(PoseArray, 'blockers', RELIABLE)
        self.node.create_subscription(Odometry, 'odom', self.odom.append, RELIABLE)
        self.node.create_subscription(PoseWithCovarianceStamped, 'amcl_pose', self.poses.append,
                                      LATCHED)
        self.node.create_subscription(LaserScan, 'scan', self.scans.append, SENSOR)
        self.node.create_subscription(Clock, 'clock', self.clock.append, RELIABLE)
        self.node.create_subscription(UInt32, 'collisions', self.collisions.append, RELIABLE)
        self.reset_client = self.node.create_client(Empty, 'reset')
        self._twist = Twist
        self._empty = Empty

    def send(self, v, omega):
        msg = self._twist()
        msg.linear.x, msg.angular.z = float(v), float(omega)
        self.cmd_pub.publish(msg)

    def x(self):
        """The robot's x [m] in the map frame (the latest amcl_pose)."""
        return self.poses[-1].pose.pose.position.x

    def sim_time(self):
        t = self.clock[-1].clock
        return t.sec + 1e-9 * t.nanosec

    def pose_time(self):
        """Stamp [s] of the latest amcl_pose (the pose :meth:`x` reads)."""
        t = self.poses[-1].header.stamp
        return t.sec + 1e-9 * t.nanosec

    def odom_time(self):
        """Stamp [s] of the newest odometry (messages may lag the clock a little)."""
        t = self.odom[-1].header.stamp
        return t.sec + 1e-9 * t.nanosec

    def drive(self, v, omega, until, timeout=15.0):
        """Publish the command every spin until ``until()`` holds (wall ``timeout``)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not until():
            self.send(v, omega)
            self.executor.spin_once(timeout_sec=0.01)
        return until()

    def reset(self):
        assert self.reset_client.wait_for_service(timeout_sec=5.0)
        future = self.reset_client.call_async(self._empty.Request())
        assert spin_until(self.executor, future.done, timeout=5.0)


def make_sim(executor, **params):
    from rclpy.parameter import Parameter

    from mdp_planner.nodes.sim_node import SimNode
    # As fast as possible, capped so that this one test executor keeps up with the topics.
    # The exact (planar) geometry: positions are checked to 1e-6 m, and at 10x real time
    # with pybullet this one executor's commands reached the sim more than cmd_timeout of
    # sim time apart (the robot slowed mid-drive; the stack paces at 3x and holds a step
    # for a late command: max_command_age). The stack's drives run pybullet.
    values = dict(yaml_filename=str(DEFAULT_MAP), start_pose=START, real_time_factor=0.0,
                  max_real_time_factor=10.0, cmd_timeout=0.5, engine='planar')
    values.update(params)
    node = SimNode(parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
    executor.add_node(node)
    return node


def test_drive_clock_watchdog_and_bad_commands(ros, executor, capfd):
    sim = make_sim(executor)
    probe = Probe(ros, executor)
    assert wait_for_subscribers(executor, probe.cmd_pub)
    assert spin_until(executor, lambda: probe.odom and probe.scans and probe.clock
                      and probe.poses)
    odom, scan = probe.odom[-1], probe.scans[-1]
    assert odom.header.frame_id == 'odom' and odom.child_frame_id == 'base_link'
    assert probe.poses[-1].header.frame_id == 'map'
    assert scan.header.frame_id == 'base_scan' and len(scan.ranges) == 360
    assert scan.range_min == pytest.approx(0.12) and scan.range_max == pytest.approx(3.5)
    assert scan.angle_increment == pytest.approx(2 * math.pi / 360)
    assert odom.pose.pose.position.x == 0.0  # odometry starts at zero, as on a real base
    assert probe.x() == pytest.approx(START[0], abs=1e-6)

    # As fast as possible: sim time runs well ahead of wall time.
    wall0, sim0 = time.monotonic(), probe.sim_time()
    spin_until(executor, lambda: False, timeout=1.0)
    assert (probe.sim_time() - sim0) / (time.monotonic() - wall0) > 3.0

    # cmd_vel moves the robot, clamped to 0.22 m/s.
    x0, t0, tp0 = probe.x(), probe.odom_time(), probe.pose_time()
    assert probe.drive(1.0, 0.0, lambda: probe.odom_time() > t0 + 2.0)
    v = probe.odom[-1].twist.twist.linear.x
    assert v == pytest.approx(0.22, abs=1e-6)
    # Over the poses' own stamps: the latest amcl_pose can be newer than the latest odom.
    travelled = probe.x() - x0
    assert 0.3 < travelled <= 0.22 * (probe.pose_time() - tp0) + 1e-3

    # Silence: the watchdog (0.5 s) stops the robot; commands still queued in the
    # executor when we fell silent may count for a little more sim time.
    spin_until(executor, lambda: False, timeout=0.5)  # drain what is still queued
    assert probe.odom[-1].twist.twist.linear.x == 0.0
    x_stop = probe.x()
    t3 = probe.odom_time()
    assert spin_until(executor, lambda: probe.odom_time() > t3 + 1.0)
    assert probe.x() == x_stop

    # NaN and inf are ignored with a warning; the robot stays put.
    t2 = probe.odom_time()
    probe.drive(float('nan'), 0.0, lambda: probe.odom_time() > t2 + 0.5)
    probe.drive(0.1, float('inf'), lambda: probe.odom_time() > t2 + 1.0)
    assert probe.x() == pytest.approx(x_stop, abs=1e-9)
    assert 'non-finite cmd_vel' in capfd.readouterr().err
    assert sim.world.collisions == 0


def test_blockers_collisions_and_reset(ros, executor):
    from geometry_msgs.msg import Pose, PoseArray
    sim = make_sim(executor, blocker_size=0.2)
    probe = Probe(ros, executor)
    assert wait_for_subscribers(executor, probe.blocker_pub)
    assert spin_until(executor, lambda: probe.scans and probe.collisions and probe.poses)
    ahead = probe.scans[-1].ranges[0]
    assert ahead > 1.2
    msg = PoseArray()
    msg.header.frame_id = 'map'
    pose = Pose()
    pose.position.x, pose.position.y, pose.orientation.w = START[0] + 1.0, START[1], 1.0
    msg.poses = [pose]
    probe.blocker_pub.publish(msg)
    # The box's near face is 0.9 m ahead of the lidar.
    assert spin_until(executor, lambda: abs(probe.scans[-1].ranges[0] - 0.9) < 0.01)
    assert probe.collisions[-1].data == 0

    # Full speed into the blocker: it stops at the face, the count rises.
    face = START[0] + 0.9 - sim.world.robot.radius
    assert probe.drive(0.22, 0.0, lambda: probe.collisions[-1].data >= 1)
    t = probe.odom_time()
    probe.drive(0.22, 0.0, lambda: probe.odom_time() > t + 1.0)
    assert face - 2e-3 <= probe.x() <= face + 1e-6
    assert probe.collisions[-1].data == 1

    # reset: back at the start, the running count kept.
    spin_until(executor, lambda: False, timeout=0.5)  # drain the commands still queued
    probe.reset()
    assert spin_until(executor, lambda: abs(probe.x() - START[0]) < 1e-6)
    assert probe.odom[-1].twist.twist.linear.x == 0.0
    assert probe.collisions[-1].data == 1

    # An empty PoseArray removes the blockers.
    probe.blocker_pub.publish(PoseArray())
    assert spin_until(executor, lambda: probe.scans[-1].ranges[0] == pytest.approx(ahead))


def test_map_topic_and_parameter_checks(ros, executor, tmp_path):
    from rclpy.parameter import Parameter

    from mdp_planner.core.occupancy import OccupancyGrid
    from mdp_planner.nodes.conversions import grid_to_msg
    from mdp_planner.nodes.qos import LATCHED
    from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
    sim = make_sim(executor, yaml_filename='', real_time_factor=1.0, start_pose=[1.0, 1.0, 0.0])
    probe = Probe(ros, executor)
    spin_until(executor, lambda: False, timeout=0.3)
    assert not probe.odom  # no map yet: nothing runs
    data = np.zeros((60, 60), dtype=np.int8)
    data[:, 50:] = 100  # a wall from x = 2 m: 1 m ahead of (1, 1)
    grid = OccupancyGrid(data, 0.05, (-0.5, -0.5, 0.0))
    map_pub = probe.node.create_publisher(OccupancyGridMsg, 'map', LATCHED)
    map_pub.publish(grid_to_msg(grid, 'map', probe.node.get_clock().now().to_msg()))
    assert spin_until(executor, lambda: probe.scans and probe.clock)
    assert probe.scans[-1].ranges[0] == pytest.approx(1.0, abs=0.05)

    # real_time_factor 1: sim time follows wall time.
    wall0, sim0 = time.monotonic(), probe.sim_time()
    spin_until(executor, lambda: False, timeout=1.0)
    rate = (probe.sim_time() - sim0) / (time.monotonic() - wall0)
    assert 0.7 < rate < 1.1

    # Invalid values are rejected with a reason; nothing changes.
    for name, value in (('range_min', 5.0), ('start_pose', [0.0, float('nan'), 0.0]),
                        ('start_pose', [1.0, 2.0]), ('engine', 'ode'),
                        ('yaml_filename', str(tmp_path / 'missing.yaml'))):
        result = sim.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and result.reason
    assert sim.params['range_min'] == pytest.approx(0.12)
    # A valid runtime change takes effect: a shorter lidar range no longer sees the wall.
    assert sim.set_parameters([Parameter('range_max', value=0.8)])[0].successful
    assert spin_until(executor, lambda: math.isinf(probe.scans[-1].ranges[0]))


def test_a_moving_robot_waits_for_a_fresh_command(ros, executor):
    # max_command_age: with one moving command and then silence, sim time holds (up to
    # cmd_timeout of wall time) instead of running on far ahead of the controller, then
    # runs on and the watchdog stops the robot.
    sim = make_sim(executor, max_command_age=0.2, cmd_timeout=1.5, max_real_time_factor=0.0)
    probe = Probe(ros, executor)
    assert wait_for_subscribers(executor, probe.cmd_pub)
    assert spin_until(executor, lambda: probe.odom and probe.clock and probe.poses)
    # Stopped, nothing is waited for: sim time runs ahead as fast as possible (how fast
    # depends on the machine; more than the held case's bound below is what matters).
    sim0 = probe.sim_time()
    spin_until(executor, lambda: False, timeout=0.5)
    assert probe.sim_time() - sim0 > 0.3
    probe.send(0.1, 0.0)
    # Until the command arrives the simulation runs on as fast as it can; from the sim
    # time it arrived at, it may run max_command_age (and a step) ahead, no more.
    assert spin_until(executor, lambda: sim._cmd_ns is not None)
    sent = sim._cmd_ns * 1e-9
    spin_until(executor, lambda: False, timeout=0.8)
    held = sim.sim_time - sent
    assert held < 0.25, f'sim ran {held:.2f} s ahead of a 0.2 s-old command'
    # A fresh command releases the hold.
    probe.send(0.1, 0.0)
    spin_until(executor, lambda: False, timeout=0.3)
    assert sim.sim_time - sent > held
    # The controller is gone: after cmd_timeout of wall time the simulation runs on,
    # and the robot is stopped by the watchdog.
    spin_until(executor, lambda: False, timeout=2.5)
    t = sim.sim_time
    spin_until(executor, lambda: False, timeout=0.5)
    assert sim.sim_time - t > 0.3
    assert spin_until(executor, lambda: probe.odom[-1].twist.twist.linear.x == 0.0)


def test_robot_section_and_start_default_are_shared(ros, executor):
    """params.yaml names each robot quantity once (/**); sim and controller both read it."""
    import yaml
    from rclpy.parameter import Parameter

    from mdp_planner.core.occupancy import OccupancyGrid
    from mdp_planner.nodes.controller_node import ControllerNode
    from mdp_planner.nodes.sim_node import SimNode
    from mdp_planner.package_paths import DEFAULT_START_POSE
    shared = yaml.safe_load(PARAMS.read_text())['/**']['ros__parameters']
    robot = {k: shared[k] for k in ('footprint_radius', 'max_linear_speed', 'max_angular_speed',
                                    'max_angular_accel')}
    args = ['--ros-args', '--params-file', str(PARAMS)]
    sim = SimNode(cli_args=args, parameter_overrides=[
        Parameter('yaml_filename', value=str(DEFAULT_MAP))])
    ctrl = ControllerNode(cli_args=args)
    executor.add_node(sim)
    executor.add_node(ctrl)
    for node in (sim, ctrl):
        assert {k: node.params[k] for k in robot} == pytest.approx(robot)
    assert sim.params['max_linear_accel'] == shared['max_linear_accel']
    assert spin_until(executor, lambda: sim.world is not None)
    r = sim.world.robot
    assert (r.radius, r.max_linear, r.max_angular, r.max_angular_accel) == pytest.approx(
        tuple(robot.values()))
    # No start in the file: the nodes' one default, free space on the embedded map.
    assert sim.params['start_pose'] == pytest.approx(DEFAULT_START_POSE)
    grid = OccupancyGrid.from_yaml(str(DEFAULT_MAP))
    assert grid.clearance(False)[tuple(grid.world_to_cell(
        np.array([DEFAULT_START_POSE[:2]]))[0, ::-1])] > shared['robot_radius']
    # A renamed quantity changes the simulated robot at run time.
    assert sim.set_parameters([Parameter('max_linear_speed', value=0.3)])[0].successful
    assert spin_until(executor, lambda: sim.world.robot.max_linear == 0.3)


def test_walkers_parameter_topic_and_poses(ros, executor, capfd):
    from geometry_msgs.msg import PoseArray
    from rclpy.parameter import Parameter
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from mdp_planner.nodes.conversions import pose_xy_yaw
    from mdp_planner.nodes.qos import RELIABLE
    # A walker pacing across the robot's line 1 m ahead, between y = -0.9 and -0.1.
    crossing = [START[0] + 1.0, -0.9, START[0] + 1.0, -0.1, 0.4]
    sim = make_sim(executor, walkers=crossing)
    probe = Probe(ros, executor)
    walker_msgs = []
    probe.node.create_subscription(PoseArray, 'walker_poses', walker_msgs.append, RELIABLE)
    walker_pub = probe.node.create_publisher(Float64MultiArray, 'walkers', RELIABLE)
    assert wait_for_subscribers(executor, walker_pub)
    # walker_poses (map frame, with each scan) follow the pacing on sim time exactly.
    assert spin_until(executor, lambda: len(walker_msgs) >= 15)
    for msg in walker_msgs:
        assert msg.header.frame_id == 'map' and len(msg.poses) == 1
        t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        u = (0.4 * t) % 1.6
        x, y, yaw = pose_xy_yaw(msg.poses[0])
        assert (x, y) == pytest.approx((crossing[0], -0.9 + (u if u <= 0.8 else 1.6 - u)),
                                       abs=1e-6)
        assert yaw == pytest.approx(math.pi / 2 if u < 0.8 else -math.pi / 2)
    # The lidar sees it: straight ahead reads 1 m - 0.25 m as it crosses the line.
    assert spin_until(executor, lambda: abs(probe.scans[-1].ranges[0] - 0.75) < 0.01)

    # Invalid lists are rejected with a reason; nothing changes.
    for bad in ([0.0, 0.0, 1.0, 1.0], crossing[:4] + [0.0], crossing[:4] + [2.5],
                crossing[:4] + [float('nan')]):
        result = sim.set_parameters([Parameter('walkers', value=bad)])[0]
        assert not result.successful and 'walkers' in result.reason
    assert sim.world.walkers.ravel().tolist() == crossing

    # The topic: one walker standing 0.8 m ahead of the robot replaces the crossing one;
    # a malformed message is ignored with an error.
    bad = Float64MultiArray(data=[1.0, 2.0, 3.0])
    walker_pub.publish(bad)
    standing = [START[0] + 0.8, START[1], START[0] + 0.8, START[1], 1.0]
    msg = Float64MultiArray(data=standing)
    msg.layout.dim = [MultiArrayDimension(label='walkers', size=1, stride=5),
                      MultiArrayDimension(label='fields', size=5, stride=5)]
    walker_pub.publish(msg)
    assert spin_until(executor, lambda: abs(probe.scans[-1].ranges[0] - 0.55) < 1e-3)
    assert 'ignoring walkers' in capfd.readouterr().err
    # Driving into it is one contact, stopped at its surface.
    assert probe.drive(0.22, 0.0, lambda: probe.collisions and probe.collisions[-1].data >= 1)
    spin_until(executor, lambda: False, timeout=0.5)
    assert probe.collisions[-1].data == 1
    assert probe.x() == pytest.approx(standing[0] - 0.25 - sim.world.robot.radius, abs=2e-3)

    # An empty parameter list removes the walkers: one empty walker_poses says so.
    assert sim.set_parameters([Parameter('walkers', value=[])])[0].successful
    assert spin_until(executor, lambda: not walker_msgs[-1].poses)
    assert spin_until(executor, lambda: probe.scans[-1].ranges[0] > 1.0)
