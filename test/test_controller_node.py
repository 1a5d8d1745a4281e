"""controller_node: follows a route on sim time with sim_node, stops at the goal, on bad input."""

import math
import time

import numpy as np
import pytest

from conftest import DEFAULT_MAP, spin_until, wait_for_subscribers

START = [-2.0, -0.5, 0.0]  # free space on the TurtleBot3 sandbox, facing +x
GOAL = (-0.8, -0.5)  # 1.2 m straight ahead, at least 0.35 m from any wall on the way


def make_controller(executor, sim_time=True, **params):
    from rclpy.parameter import Parameter

    from mdp_planner.nodes.controller_node import ControllerNode
    values = dict(params)
    if sim_time:
        values['use_sim_time'] = True
    node = ControllerNode(parameter_overrides=[Parameter(k, value=v)
                                               for k, v in values.items()])
    executor.add_node(node)
    return node


def make_sim(executor):
    from rclpy.parameter import Parameter

    from mdp_planner.nodes.sim_node import SimNode
    values = dict(yaml_filename=str(DEFAULT_MAP), start_pose=START, real_time_factor=0.0,
                  max_real_time_factor=5.0, cmd_timeout=0.5)
    node = SimNode(parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
    executor.add_node(node)
    return node


class Probe:
    """Publishes routes (and, without sim_node, odometry and scans); records cmd_vel."""

    def __init__(self, executor):
        from geometry_msgs.msg import Twist
        from nav_msgs.msg import Odometry, Path
        from rclpy.node import Node
        from sensor_msgs.msg import LaserScan

        from mdp_planner.nodes.qos import LATCHED, RELIABLE, SENSOR
        self.node = Node('controller_probe')
        executor.add_node(self.node)
        self.executor = executor
        self.cmds, self.odom = [], []
        self.route_pub = self.node.create_publisher(Path, 'route', RELIABLE)
        self.plan_pub = self.node.create_publisher(Path, 'plan', LATCHED)
        self.odom_pub = self.node.create_publisher(Odometry, 'odom', RELIABLE)
        self.scan_pub = self.node.create_publisher(LaserScan, 'scan', SENSOR)
        self.node.create_subscription(Twist, 'cmd_vel', self.cmds.append, RELIABLE)
        self.node.create_subscription(Odometry, 'odom', self.odom.append, RELIABLE)
        self._odom, self._scan = Odometry, LaserScan

    def path(self, points):
        from mdp_planner.nodes.conversions import path_to_msg
        return path_to_msg(np.asarray(points, dtype=float).reshape(-1, 2), 'map',
                           self.node.get_clock().now().to_msg())

    def send_route(self, points):
        assert wait_for_subscribers(self.executor, self.route_pub)
        self.route_pub.publish(self.path(points))

    def send_odom(self, x, y, yaw, v=0.0):
        from mdp_planner.nodes.conversions import yaw_to_quaternion
        msg = self._odom()
        msg.header.frame_id = 'map'
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
        msg.pose.pose.orientation = yaw_to_quaternion(yaw)
        msg.twist.twist.linear.x = float(v)
        self.odom_pub.publish(msg)

    def send_scan(self, ranges=None, n=360):
        msg = self._scan()
        msg.header.frame_id = 'base_scan'
        msg.angle_min, msg.angle_increment = 0.0, 2 * math.pi / n
        msg.angle_max = msg.angle_increment * (n - 1)
        msg.range_min, msg.range_max = 0.12, 3.5
        msg.ranges = [float('inf')] * n if ranges is None else [float(r) for r in ranges]
        self.scan_pub.publish(msg)

    def pose(self):
        p = self.odom[-1].pose.pose.position
        return p.x, p.y

    def speed(self):
        t = self.odom[-1].twist.twist
        return abs(t.linear.x) + abs(t.angular.z)


def feed(probe, pose, until, timeout=5.0, scan=None):
    """Publish odometry at ``pose`` and a scan every spin until ``until()`` (wall timeout)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not until():
        probe.send_odom(*pose)
        probe.send_scan(scan)
        probe.executor.spin_once(timeout_sec=0.02)
    return until()


@pytest.mark.parametrize('controller', ['td3', 'pure_pursuit'])
def test_straight_route_arrives_and_stops(ros, executor, controller):
    sim = make_sim(executor)
    ctrl = make_controller(executor, controller_type=controller)
    assert ctrl.active == controller
    probe = Probe(executor)
    assert spin_until(executor, lambda: probe.odom and ctrl._scan is not None)
    probe.send_route([START[:2], GOAL])
    tol = ctrl.params['goal_tolerance']
    assert spin_until(executor, lambda: ctrl._arrived, timeout=30.0), probe.pose()
    n_cmds = len(probe.cmds)
    # Let the robot come to rest (acceleration limits) and check it stays stopped.
    spin_until(executor, lambda: False, timeout=1.0)
    x, y = probe.pose()
    assert math.hypot(x - GOAL[0], y - GOAL[1]) <= tol + 0.03, (x, y)
    assert probe.speed() < 1e-6
    assert probe.cmds[-1].linear.x == 0.0 and probe.cmds[-1].angular.z == 0.0
    zeros_after = [c for c in probe.cmds[n_cmds - 1:] if c.linear.x == 0.0]
    assert len(probe.cmds) - n_cmds <= 1 and len(zeros_after) == 1, 'one zero, then silence'
    assert sim.world.collisions == 0
    assert ctrl.last_step_s > 0.0


def test_empty_route_stops_the_robot(ros, executor):
    make_sim(executor)
    ctrl = make_controller(executor)
    probe = Probe(executor)
    assert spin_until(executor, lambda: probe.odom and ctrl._scan is not None)
    probe.send_route([START[:2], GOAL])
    assert spin_until(executor, lambda: probe.odom and probe.odom[-1].twist.twist.linear.x
                      > 0.1, timeout=10.0)
    probe.send_route([])
    assert spin_until(executor, lambda: probe.cmds and probe.cmds[-1].linear.x == 0.0)
    spin_until(executor, lambda: False, timeout=1.0)
    assert probe.speed() < 1e-6
    x, _ = probe.pose()
    assert x < GOAL[0] - 0.2, 'it stopped on the way, not at the goal'
    assert not ctrl._arrived and ctrl._tracker is None


def test_nan_odometry_and_silence_stop_it(ros, executor, capfd):
    ctrl = make_controller(executor, sim_time=False, odom_timeout=0.3)
    assert ctrl.active == 'td3'
    probe = Probe(executor)
    probe.send_route([[0.0, 0.0], [3.0, 0.0]])
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds and probe.cmds[-1].linear.x > 0)
    probe.send_odom(float('nan'), 0.0, 0.0)
    assert spin_until(executor, lambda: probe.cmds[-1].linear.x == 0)
    n = len(probe.cmds)
    spin_until(executor, lambda: False, timeout=0.5)
    assert len(probe.cmds) == n, 'one zero Twist, then nothing until odometry is good again'
    assert 'non-finite odometry' in capfd.readouterr().err
    # Good odometry again: it drives; then silence beyond odom_timeout stops it.
    assert feed(probe, (0.1, 0.0, 0.0), lambda: probe.cmds[-1].linear.x > 0)
    assert spin_until(executor, lambda: probe.cmds[-1].linear.x == 0.0, timeout=3.0)
    assert 'no recent odometry' in capfd.readouterr().err


def test_plan_is_followed_until_a_route_arrives(ros, executor):
    ctrl = make_controller(executor, sim_time=False, controller_type='pure_pursuit')
    probe = Probe(executor)
    probe.plan_pub.publish(probe.path([[0.0, 0.0], [0.0, 2.0]]))  # latched: to the left
    assert spin_until(executor, lambda: ctrl._tracker is not None)
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds and probe.cmds[-1].angular.z > 0)
    probe.send_route([[0.0, 0.0], [0.0, -2.0]])  # to the right
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds[-1].angular.z < 0)
    probe.plan_pub.publish(probe.path([[0.0, 0.0], [0.0, 2.0]]))
    spin_until(executor, lambda: False, timeout=0.3)
    assert np.allclose(ctrl._tracker.goal, [0.0, -2.0]), 'a route wins over later plans'


def test_safety_distance_stops_forward_motion(ros, executor):
    ctrl = make_controller(executor, sim_time=False, controller_type='pure_pursuit',
                           safety_distance=0.3)
    assert ctrl.params['safety_distance'] == 0.3
    probe = Probe(executor)
    probe.send_route([[0.0, 0.0], [3.0, 0.0]])
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds and probe.cmds[-1].linear.x > 0)
    close = np.full(360, np.inf)
    close[355:] = close[:5] = 0.25  # a wall 0.25 m straight ahead: it backs off slowly
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds[-1].linear.x < 0.0, scan=close)
    assert probe.cmds[-1].linear.x >= -0.1 * ctrl.params['max_linear_speed'] * 3
    assert ctrl._careful_until > 0.0, 'the path ahead is tracked on the short lookahead'
    boxed = close.copy()
    boxed[175:185] = 0.25  # and one behind: it stays where it is
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds[-1].linear.x == 0.0, scan=boxed)
    behind = np.full(360, np.inf)
    behind[175:185] = 0.2  # close behind does not matter when driving forward
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds[-1].linear.x > 0, scan=behind)


def test_recovers_from_a_safety_stop_beside_a_doorway(ros, executor):
    """Nose against a door jamb, the path through the door: back off, thread through."""
    ctrl = make_controller(executor, sim_time=False, controller_type='pure_pursuit')
    probe = Probe(executor)
    probe.send_route([[-1.0, 0.05], [3.0, 0.05]])  # the path runs 5 cm to the left
    jamb = np.full(360, np.inf)
    jamb[0:10] = 0.18  # the jamb straight ahead, a little to the left
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds and probe.cmds[-1].linear.x < 0,
                scan=jamb)
    assert probe.cmds[-1].angular.z > 0.0, 'turns toward the path while backing off'
    assert ctrl._careful_until > ctrl._tracker.progress
    # Clear of the jamb: on along the path, steering onto it.
    assert feed(probe, (-0.05, 0.0, 0.0), lambda: probe.cmds[-1].linear.x > 0.0)
    assert probe.cmds[-1].angular.z > 0.0
    # A wall grazing the front of the body's side (outside the travel cone) is a stop too.
    side = np.full(360, np.inf)
    side[300:305] = 0.122  # 55-60 deg to the right, 2 cm from the body
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds[-1].linear.x < 0.0, scan=side)


def test_missing_or_corrupt_model_falls_back_to_pure_pursuit(ros, executor, tmp_path, capfd):
    from rclpy.parameter import Parameter
    ctrl = make_controller(executor, sim_time=False, model_path=str(tmp_path / 'none.pt'))
    assert ctrl.active == 'pure_pursuit'
    assert 'does not exist' in capfd.readouterr().err
    bad = tmp_path / 'bad.pt'
    bad.write_bytes(b'\x00garbage')
    result = ctrl.set_parameters([Parameter('model_path', value=str(bad))])[0]
    assert result.successful and ctrl.active == 'pure_pursuit'
    assert 'corrupt' in capfd.readouterr().err
    ctrl.set_parameters([Parameter('model_path', value='')])
    assert ctrl.active == 'td3', 'the shipped model loads'
    assert not ctrl.set_parameters([Parameter('controller_type', value='mpc')])[0].successful
    assert not ctrl.set_parameters([Parameter('goal_tolerance', value=-1.0)])[0].successful
    # The actor on a 360-beam scan gives a command within the limits (its speed: benchmarks).
    from sensor_msgs.msg import LaserScan
    scan = LaserScan(angle_min=0.0, angle_increment=2 * math.pi / 360, range_min=0.12,
                     range_max=3.5, ranges=list(np.linspace(0.5, 3.0, 360)))
    ctrl._scan, ctrl._vel = scan, (0.1, 0.2)
    v, omega = ctrl._td3_command((0.5, 0.1))
    assert 0.0 <= v <= 0.22 and abs(omega) <= 2.84


def test_observation_equals_the_training_environment_s(ros, executor):
    """Same scan, target and velocities: the node's vector is the training env's, bit for bit.

    The node takes its observation settings from the shipped model's metadata and the
    scan from a LaserScan as sim_node publishes it (float32 ranges, angles rebuilt from
    angle_min and angle_increment); the env is train's RouteFollowEnv.
    """
    import array

    from sensor_msgs.msg import LaserScan

    from mdp_planner.core.pure_pursuit import to_robot_frame
    from mdp_planner.tools.train import make_env
    ctrl = make_controller(executor, sim_time=False)
    assert ctrl.active == 'td3'
    env = make_env('cluttered')
    obs, _ = env.reset(seed=4)
    lidar = env.nav.lidar
    rng = np.random.default_rng(0)
    moving = 0
    for step in range(40):
        world = env.nav.world
        ranges = world.scan()
        ctrl._scan = LaserScan(angle_min=float(lidar.angle_min),
                               angle_increment=float(lidar.angle_increment),
                               range_min=float(lidar.range_min),
                               range_max=float(lidar.range_max),
                               ranges=array.array('f', ranges.tobytes()))
        ctrl._vel = (world.v, world.omega)
        pose = (world.x, world.y, world.yaw)
        target = env.tracker.point_at(env.tracker.progress + ctrl.params['lookahead'])
        assert np.array_equal(ctrl.observation(to_robot_frame(target, pose)), obs), step
        moving += abs(world.v) > 0.05 and abs(world.omega) > 0.05
        obs, _, terminated, truncated, _ = env.step(rng.uniform([0.0, -1.0], [1.0, 1.0]))
        if terminated or truncated:
            break
    assert step >= 10 and moving >= 5
    assert ctrl.params['lookahead'] == env.lookahead == ctrl.obs_config.lookahead
