"""controller_node: follows a route on sim time with sim_node, stops at the goal, on bad input."""

import math
import time

import numpy as np
import pytest

from conftest import DEFAULT_MAP, spin_until, wait_for_subscribers
from test_frames import pose_message

START = [-2.0, -0.5, 0.0]  # free space on the TurtleBot3 sandbox, facing +x
GOAL = (-0.8, -0.5)  # 1.2 m straight ahead, at least 0.35 m from any wall on the way


def make_controller(executor, sim_time=True, **params):
    from rclpy.parameter import Parameter

    from mdp_planner.nodes.controller_node import ControllerNode
    values = dict(pose_source='topic', **params)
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


def scan_message(ranges=None, n=360, **fields):
    """A full-circle scan of ``n`` beams; ``fields`` override LaserScan fields (angle_min...)."""
    from sensor_msgs.msg import LaserScan
    msg = LaserScan()
    msg.header.frame_id = 'base_scan'
    msg.angle_min, msg.angle_increment = 0.0, 2 * math.pi / n
    msg.angle_max = msg.angle_increment * (n - 1)
    msg.range_min, msg.range_max = 0.12, 3.5
    msg.ranges = [float('inf')] * n if ranges is None else [float(r) for r in ranges]
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg


class Probe:
    """Publishes routes (and, without sim_node, odometry, amcl_pose and scans); records cmd_vel.

    Without sim_node it is the robot: odometry in ``odom`` and the same pose on
    ``amcl_pose`` in ``map`` (map -> odom the identity).
    """

    def __init__(self, executor):
        from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
        from nav_msgs.msg import Odometry, Path
        from rclpy.node import Node
        from sensor_msgs.msg import LaserScan

        from mdp_planner.nodes.qos import LATCHED, RELIABLE, SENSOR
        self.node = Node('controller_probe')
        executor.add_node(self.node)
        self.executor = executor
        self.cmds, self.odom, self.poses = [], [], []
        self.route_pub = self.node.create_publisher(Path, 'route', LATCHED)
        self.plan_pub = self.node.create_publisher(Path, 'plan', LATCHED)
        self.odom_pub = self.node.create_publisher(Odometry, 'odom', RELIABLE)
        self.scan_pub = self.node.create_publisher(LaserScan, 'scan', SENSOR)
        self.node.create_subscription(Twist, 'cmd_vel', self.cmds.append, RELIABLE)
        self.amcl_pub = self.node.create_publisher(PoseWithCovarianceStamped, 'amcl_pose',
                                                   LATCHED)
        self.node.create_subscription(Odometry, 'odom', self.odom.append, RELIABLE)
        self.node.create_subscription(PoseWithCovarianceStamped, 'amcl_pose', self.poses.append,
                                      LATCHED)
        self._odom, self._amcl = Odometry, PoseWithCovarianceStamped

    def path(self, points):
        from mdp_planner.nodes.conversions import path_to_msg
        return path_to_msg(np.asarray(points, dtype=float).reshape(-1, 2), 'map',
                           self.node.get_clock().now().to_msg())

    def send_route(self, points):
        assert wait_for_subscribers(self.executor, self.route_pub)
        self.route_pub.publish(self.path(points))

    def send_odom(self, x, y, yaw, v=0.0):
        stamp = self.node.get_clock().now().to_msg()
        msg = pose_message(self._odom, 'odom', x, y, yaw, stamp)
        msg.twist.twist.linear.x = float(v)
        self.odom_pub.publish(msg)
        if math.isfinite(x) and math.isfinite(y):
            self.amcl_pub.publish(pose_message(self._amcl, 'map', x, y, yaw, stamp))

    def send_scan(self, ranges=None, n=360, **fields):
        self.scan_pub.publish(scan_message(ranges, n, **fields))

    def pose(self):
        """The robot's map-frame (x, y) [m]: the latest amcl_pose."""
        p = self.poses[-1].pose.pose.position
        return p.x, p.y

    def speed(self):
        t = self.odom[-1].twist.twist
        return abs(t.linear.x) + abs(t.angular.z)


def feed(probe, pose, until, timeout=5.0, scan=None, scan_fields=None, scans=True):
    """Publish odometry at ``pose`` and a scan every spin until ``until()`` (wall timeout).

    ``scan_fields`` override fields of each scan; ``scans=False`` sends odometry only.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not until():
        probe.send_odom(*pose)
        if scans:
            probe.send_scan(scan, **(scan_fields or {}))
        probe.executor.spin_once(timeout_sec=0.02)
    return until()


def all_finite_within(cmds, max_linear=0.22, max_angular=2.84):
    """Every command finite, |v| <= max_linear [m/s] and |omega| <= max_angular [rad/s]."""
    return all(math.isfinite(c.linear.x) and math.isfinite(c.angular.z)
               and abs(c.linear.x) <= max_linear and abs(c.angular.z) <= max_angular
               and c.linear.y == c.linear.z == c.angular.x == c.angular.y == 0.0
               for c in cmds)


@pytest.mark.parametrize('controller', ['td3', 'pure_pursuit'])
def test_straight_route_arrives_and_stops(ros, executor, controller):
    sim = make_sim(executor)
    ctrl = make_controller(executor, controller_type=controller)
    assert ctrl.active == controller
    probe = Probe(executor)
    assert spin_until(executor, lambda: probe.odom and probe.poses
                      and ctrl.count_publishers('scan') > 0)
    probe.send_route([START[:2], GOAL])
    tol = ctrl.params['goal_tolerance']
    assert spin_until(executor, lambda: ctrl.local.arrived, timeout=30.0), probe.pose()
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
    # Arrived, the node idles: no control steps, no watchdog, readings left queued.
    assert ctrl._timer.is_canceled() and ctrl._watchdog.is_canceled()
    probe.send_route([GOAL, (GOAL[0] - 0.3, GOAL[1])])
    assert spin_until(executor, lambda: not ctrl._timer.is_canceled()
                      and len(probe.cmds) > n_cmds + 1 and probe.cmds[-1].linear.x != 0.0)


def test_empty_route_stops_the_robot(ros, executor):
    make_sim(executor)
    ctrl = make_controller(executor)
    probe = Probe(executor)
    assert spin_until(executor, lambda: probe.odom and probe.poses
                      and ctrl.count_publishers('scan') > 0)
    probe.send_route([START[:2], GOAL])
    assert spin_until(executor, lambda: probe.odom and probe.odom[-1].twist.twist.linear.x
                      > 0.1, timeout=10.0)
    probe.send_route([])
    assert spin_until(executor, lambda: probe.cmds and probe.cmds[-1].linear.x == 0.0)
    spin_until(executor, lambda: False, timeout=1.0)
    assert probe.speed() < 1e-6
    x, _ = probe.pose()
    assert x < GOAL[0] - 0.2, 'it stopped on the way, not at the goal'
    assert not ctrl.local.arrived and ctrl.local.tracker is None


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
    assert 'dropped odom: non-finite position' in capfd.readouterr().err
    # Good odometry again: it drives; then silence beyond odom_timeout stops it.
    assert feed(probe, (0.1, 0.0, 0.0), lambda: probe.cmds[-1].linear.x > 0)
    assert spin_until(executor, lambda: probe.cmds[-1].linear.x == 0.0, timeout=3.0)
    assert 'no recent odometry' in capfd.readouterr().err


def test_plan_is_followed_until_a_route_arrives(ros, executor):
    ctrl = make_controller(executor, sim_time=False, controller_type='pure_pursuit')
    probe = Probe(executor)
    probe.plan_pub.publish(probe.path([[0.0, 0.0], [0.0, 2.0]]))  # latched: to the left
    assert spin_until(executor, lambda: ctrl.local.tracker is not None)
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds and probe.cmds[-1].angular.z > 0)
    probe.send_route([[0.0, 0.0], [0.0, -2.0]])  # to the right
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds[-1].angular.z < 0)
    probe.plan_pub.publish(probe.path([[0.0, 0.0], [0.0, 2.0]]))
    spin_until(executor, lambda: False, timeout=0.3)
    assert np.allclose(ctrl.local.tracker.goal, [0.0, -2.0]), 'a route wins over later plans'


def test_is_ready_once_its_inputs_and_cmd_vel_have_matched(ros, executor):
    from std_srvs.srv import Trigger
    ctrl = make_controller(executor, sim_time=False, controller_type='pure_pursuit')
    asker = ctrl.create_client(Trigger, 'controller_node/is_ready')

    def ask():
        assert spin_until(executor, asker.service_is_ready)
        future = asker.call_async(Trigger.Request())
        assert spin_until(executor, future.done)
        return future.result()
    alone = ask()
    assert not alone.success
    for what in ('route or plan', '/odom', '/scan', '/cmd_vel'):
        assert what in alone.message
    assert ctrl.unmatched() == ['route or plan', '/odom', '/scan', '/cmd_vel']
    probe = Probe(executor)     # plan, route, odom, scan publishers and a cmd_vel subscriber
    assert spin_until(executor, lambda: not ctrl.unmatched())
    assert probe.route_pub.get_subscription_count() == 1   # the match, seen from the probe
    answer = ask()
    assert answer.success and answer.message == 'ready'


def test_a_controller_matched_late_gets_the_route_in_force(ros, executor):
    # CI: under load the controller matched decision_node's route publisher after the
    # last route went out, and drove the plan into the blocker. The route is latched.
    probe = Probe(executor)
    probe.plan_pub.publish(probe.path([[0.0, 0.0], [0.0, 2.0]]))
    probe.route_pub.publish(probe.path([[0.0, 0.0], [0.0, -2.0]]))
    ctrl = make_controller(executor, sim_time=False, controller_type='pure_pursuit')
    assert spin_until(executor, lambda: ctrl.local.tracker is not None
                      and np.allclose(ctrl.local.tracker.goal, [0.0, -2.0]))


def test_after_an_empty_plan_a_route_heard_before_its_plan_is_followed(ros, executor):
    # Plan and route come from two nodes on two topics: the route for a new plan can be
    # taken first. One made before the empty plan (the cleared goal's) stays ignored.
    ctrl = make_controller(executor, sim_time=False, controller_type='pure_pursuit')
    probe = Probe(executor)
    stale = probe.path([[0.0, 0.0], [0.0, -2.0]])
    probe.send_route([[0.0, 0.0], [0.0, -2.0]])
    assert spin_until(executor, lambda: ctrl.local.tracker is not None)
    probe.plan_pub.publish(probe.path([]))             # the goal is cleared
    assert spin_until(executor, lambda: ctrl.local.tracker is None)
    probe.route_pub.publish(stale)                      # late: the cleared goal's route
    plan = probe.path([[0.0, 0.0], [2.0, 0.0]])
    route = probe.path([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])   # made after the plan
    probe.route_pub.publish(route)
    spin_until(executor, lambda: False, timeout=0.3)
    assert ctrl.local.tracker is None, 'a route followed while the plan is empty'
    probe.plan_pub.publish(plan)
    assert spin_until(executor, lambda: ctrl.local.tracker is not None)
    assert np.allclose(ctrl.local.tracker.points, [[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
    # A route made before the plan it meets is not that plan's.
    probe.plan_pub.publish(probe.path([]))
    assert spin_until(executor, lambda: ctrl.local.tracker is None)
    older = probe.path([[0.0, 0.0], [0.0, 2.0]])
    newer_plan = probe.path([[0.0, 0.0], [-2.0, 0.0]])
    probe.route_pub.publish(older)
    spin_until(executor, lambda: False, timeout=0.3)
    probe.plan_pub.publish(newer_plan)
    spin_until(executor, lambda: False, timeout=0.3)
    assert ctrl.local.tracker is None or not np.allclose(ctrl.local.tracker.goal, [0.0, 2.0])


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
    assert ctrl.local.careful_until > 0.0, 'the path ahead is tracked on the short lookahead'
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
    assert ctrl.local.careful_until > ctrl.local.tracker.progress
    # Clear of the jamb: on along the path, steering onto it.
    assert feed(probe, (-0.05, 0.0, 0.0), lambda: probe.cmds[-1].linear.x > 0.0)
    assert probe.cmds[-1].angular.z > 0.0
    # A wall grazing the front of the body's side (outside the travel cone) is a stop too.
    side = np.full(360, np.inf)
    side[300:305] = 0.122  # 55-60 deg to the right, 2 cm from the body
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds[-1].linear.x < 0.0, scan=side)


def test_boxed_in_by_a_corner_at_its_side_it_turns_away(ros, executor):
    """A wall corner grazes the body's left side, readings in the front and rear halves.

    Forward and back are both stopped; with the path straight ahead, turning toward it
    would not move the robot at all (it stood there for ever, warehouse 2026-12-22), so it
    turns in place to the right, carrying the corner toward its rear.
    """
    make_controller(executor, sim_time=False, controller_type='pure_pursuit')
    probe = Probe(executor)
    probe.send_route([[0.0, 0.0], [3.0, 0.0]])
    corner = np.full(360, np.inf)
    corner[80:101] = 0.122  # 80-100 deg to the left, 2 cm from the body
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds and probe.cmds[-1].angular.z < 0.0,
                scan=corner), [(c.linear.x, c.angular.z) for c in probe.cmds[-3:]]
    assert probe.cmds[-1].linear.x == 0.0
    mirrored = np.roll(corner[::-1], 1)  # the same corner on the right: it turns left
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds[-1].angular.z > 0.0, scan=mirrored)
    assert probe.cmds[-1].linear.x == 0.0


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
    ctrl._scan = scan
    ranges, layout = ctrl._scan_arrays()
    v, omega = ctrl.local.policy_command(ranges, layout, (0.5, 0.1), (0.1, 0.2))
    assert 0.0 <= v <= 0.22 and abs(omega) <= 2.84


def test_observation_equals_the_training_environment_s(ros, executor):
    """Same scan, target and velocities: the node's vector is the training env's, bit for bit.

    The node takes its observation settings from the shipped model's metadata and the
    scan from a LaserScan as sim_node publishes it (float32 ranges, angles rebuilt from
    angle_min and angle_increment); the env is train's RouteFollowEnv.
    """
    import array

    from sensor_msgs.msg import LaserScan

    from mdp_planner.core.local_control import ScanLayout, regulated_lookahead
    from mdp_planner.core.pure_pursuit import to_robot_frame
    from mdp_planner.tools.train import make_env
    ctrl = make_controller(executor, sim_time=False)
    assert ctrl.active == 'td3'
    env = make_env('cluttered')
    obs, _ = env.reset(seed=4)
    lidar = env.nav.lidar
    layout = ScanLayout(lidar.angles, lidar.range_min)
    rng = np.random.default_rng(0)
    moving = shortened = 0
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
        # The target rule is the node's: its lookahead, shorter near obstacles ahead.
        lookahead = regulated_lookahead(ranges.astype(np.float64), layout, ctrl.local.settings)
        shortened += lookahead < ctrl.params['lookahead']
        target = env.tracker.point_at(env.tracker.progress + lookahead)
        assert np.array_equal(ctrl.observation(to_robot_frame(target, pose)), obs), step
        moving += abs(world.v) > 0.05 and abs(world.omega) > 0.05
        obs, _, terminated, truncated, _ = env.step(rng.uniform([0.0, -1.0], [1.0, 1.0]))
        if terminated or truncated:
            break
    assert step >= 10 and moving >= 5
    assert 5 <= shortened <= step, 'both targets: at the lookahead and closer'
    assert ctrl.params['lookahead'] == env.lookahead == ctrl.local.obs_config.lookahead


ORIGIN = (0.0, 0.0, 0.0)  # [m, m, rad] the robot's pose in the tests without sim_node


def driving(executor, controller, **params):
    """A controller on the wall clock, driving a probe's 3 m route from ORIGIN: (ctrl, probe)."""
    ctrl = make_controller(executor, sim_time=False, controller_type=controller, **params)
    assert ctrl.active == controller
    probe = Probe(executor)
    probe.send_route([[0.0, 0.0], [3.0, 0.0]])
    assert feed(probe, ORIGIN, lambda: probe.cmds and probe.cmds[-1].linear.x > 0)
    return ctrl, probe


BAD_SCANS = [{'angle_min': math.nan}, {'angle_min': -math.inf}, {'angle_increment': math.inf},
             {'angle_increment': math.nan}, {'angle_increment': 1e308}, {'angle_increment': 0.0},
             {'range_min': math.nan}, {'range_min': -1.0}, {'range_max': math.inf},
             {'ranges': []}]


@pytest.mark.parametrize('controller', ['td3', 'pure_pursuit'])
def test_malformed_scans_are_dropped_and_it_keeps_driving(ros, executor, capfd, controller):
    """A scan with non-finite or impossible geometry is dropped with a reason (issue 16.1)."""
    _, probe = driving(executor, controller, scan_timeout=0.4)
    pose = ORIGIN
    for fields in BAD_SCANS:
        probe.send_scan(**fields)
        feed(probe, pose, lambda: False, timeout=0.2, scans=False)  # control steps run
        n = len(probe.cmds)
        assert feed(probe, pose, lambda: len(probe.cmds) > n + 1
                    and probe.cmds[-1].linear.x > 0), fields
    err = capfd.readouterr().err
    assert 'dropped scan: non-finite angles' in err and 'dropped scan: range limits' in err
    # The node's boundary check rejects each (the log shows a cause once per period).
    from mdp_planner.nodes.validation import check_laser_scan
    assert check_laser_scan(scan_message()) is None
    reasons = [check_laser_scan(scan_message(**fields)) for fields in BAD_SCANS]
    assert all(reasons), reasons
    # Only malformed scans from now on: as good as none, the robot stops.
    assert feed(probe, pose, lambda: probe.cmds[-1].linear.x == 0.0, timeout=3.0,
                scan_fields={'angle_min': math.nan})
    assert all_finite_within(probe.cmds)


@pytest.mark.parametrize('controller', ['td3', 'pure_pursuit'])
def test_silent_lidar_stops_every_controller(ros, executor, capfd, controller):
    """Scans stop, odometry goes on: no forward motion on a stale scan (issue 16.3)."""
    _, probe = driving(executor, controller, scan_timeout=0.3)
    pose = ORIGIN
    assert feed(probe, pose, lambda: probe.cmds[-1].linear.x == 0.0, timeout=3.0, scans=False)
    n = len(probe.cmds)
    feed(probe, pose, lambda: False, timeout=0.5, scans=False)
    assert len(probe.cmds) == n, 'one zero Twist, then silence while the lidar is dead'
    assert 'no recent scan' in capfd.readouterr().err
    assert feed(probe, pose, lambda: probe.cmds[-1].linear.x > 0), 'scans again: it drives'


@pytest.mark.parametrize('controller', ['td3', 'pure_pursuit'])
def test_huge_coordinates_are_rejected_and_commands_stay_finite(ros, executor, capfd,
                                                                controller):
    """Finite but huge route points or odometry never reach the arithmetic (issue 16.2)."""
    ctrl = make_controller(executor, sim_time=False, controller_type=controller)
    probe = Probe(executor)
    pose = ORIGIN
    probe.plan_pub.publish(probe.path([[0.0, 0.0], [0.0, -1e300]]))
    feed(probe, pose, lambda: False, timeout=0.5)
    probe.send_route([[1e308, 1e308], [-1e308, -1e308]])
    feed(probe, pose, lambda: False, timeout=0.5)
    assert ctrl.local.tracker is None and all_finite_within(probe.cmds)
    err = capfd.readouterr().err
    assert 'dropped plan: position out of range' in err
    assert 'dropped route: position out of range' in err
    probe.send_route([[0.0, 0.0], [3.0, 0.0]])
    assert feed(probe, pose, lambda: probe.cmds and probe.cmds[-1].linear.x > 0)
    probe.send_route([[0.0, 0.0], [1e8, 0.0]])  # never half-applied: the old route stays
    feed(probe, pose, lambda: False, timeout=0.3)
    assert np.allclose(ctrl.local.tracker.goal, [3.0, 0.0])
    assert feed(probe, (1e308, -1e308, 0.0), lambda: probe.cmds[-1].linear.x == 0.0)
    assert 'dropped odom: position out of range' in capfd.readouterr().err
    assert np.allclose(ctrl.local.tracker.goal, [3.0, 0.0])
    assert feed(probe, pose, lambda: probe.cmds[-1].linear.x > 0)
    assert all_finite_within(probe.cmds)


def test_last_guard_stops_on_a_non_finite_or_failing_control_step(ros, executor, capfd,
                                                                  monkeypatch):
    """Whatever the controller computes, what goes out is finite and within the limits."""
    ctrl, probe = driving(executor, 'pure_pursuit')
    pose = ORIGIN
    monkeypatch.setattr(ctrl.local.pursuit, 'command', lambda pose: (0.1, math.nan))
    assert feed(probe, pose, lambda: probe.cmds[-1].linear.x == 0.0)
    assert 'non-finite command' in capfd.readouterr().err
    monkeypatch.setattr(ctrl.local.pursuit, 'command', lambda pose: (9.0, -90.0))
    assert feed(probe, pose, lambda: probe.cmds[-1].linear.x > 0)
    assert probe.cmds[-1].linear.x == 0.22 and probe.cmds[-1].angular.z == -2.84

    def fail(pose):
        raise ZeroDivisionError('float division by zero')
    monkeypatch.setattr(ctrl.local.pursuit, 'command', fail)
    assert feed(probe, pose, lambda: probe.cmds[-1].linear.x == 0.0)
    assert 'control step failed: ZeroDivisionError' in capfd.readouterr().err
    monkeypatch.undo()
    assert feed(probe, pose, lambda: probe.cmds[-1].linear.x > 0)
    assert all_finite_within(probe.cmds)


def crafted_models(folder):
    """Well-formed torch files of the shipped model with one part malformed: name -> path."""
    import copy

    import torch

    from mdp_planner import package_paths
    from mdp_planner.core.td3 import read_model_file
    good = read_model_file(str(package_paths.shipped_model()))

    def hp(change):
        return lambda s: s['hyperparameters'].update(change)

    changes = {
        'no_action_noise': lambda s: s['hyperparameters'].pop('action_noise'),
        'hyperparameters_list': lambda s: s.update(hyperparameters=[1, 2, 3]),
        'unknown_hyperparameter': hp({'bogus': 1}),
        'noise_a_number': hp({'action_noise': 3}),
        'net_arch_strings': hp({'net_arch': ['wide']}),
        'net_arch_vast': hp({'net_arch': [10 ** 7, 10 ** 7]}),  # 400 TB if built
        'space_a_string': lambda s: s.update(observation_space='box'),
        'timesteps_text': lambda s: s.update(num_timesteps='many'),
        'timesteps_inf': lambda s: s.update(num_timesteps=math.inf),
        'space_scalar': lambda s: s.update(observation_space={
            'low': torch.tensor(0.0), 'high': torch.tensor(1.0), 'dtype': 'float32'}),
        'actor_nan': lambda s: next(iter(s['actor'].values())).fill_(math.nan),
        'actor_a_list': lambda s: s.update(actor=[1.0]),
        'metadata_a_number': lambda s: s.update(metadata=5),
    }
    node_level = {  # a model that loads, with observation settings a node cannot run
        'obs_sectors_text': {'n_sectors': 'x'},
        'obs_zero_distance': {'max_target_distance': 0.0},
        'obs_nan_range': {'range_max': math.nan},
        'obs_a_list': [1, 2],
    }
    paths = {}
    for name, change in changes.items():
        state = copy.deepcopy(good)
        change(state)
        paths[name] = folder / f'{name}.pt'
        torch.save(state, paths[name])
    for name, obs in node_level.items():
        state = copy.deepcopy(good)
        state['metadata']['obs'] = obs
        paths[name] = folder / f'{name}.pt'
        torch.save(state, paths[name])
    # The same for actor files (.npz): one the loader refuses, ones the node cannot run.
    from mdp_planner.core.policy import ActorPolicy
    actor = ActorPolicy.load(str(package_paths.shipped_actor()))
    for name, obs in node_level.items():
        actor.metadata = dict(actor.metadata, obs=obs)
        paths[f'{name}_npz'] = folder / f'{name}.npz'
        actor.save(str(paths[f'{name}_npz']))
    actor.layers[0][0][0, 0] = math.nan
    paths['actor_nan_npz'] = folder / 'actor_nan.npz'
    actor.save(str(paths['actor_nan_npz']))
    return paths, set(changes)


def test_crafted_model_files_fall_back_to_pure_pursuit(ros, executor, tmp_path, capfd):
    """Each malformed but loadable .pt or .npz: ModelLoadError or a refusal, pure pursuit."""
    from rclpy.parameter import Parameter

    from mdp_planner.core.td3 import TD3, ModelLoadError
    paths, loader_level = crafted_models(tmp_path)
    for name in loader_level:
        with pytest.raises(ModelLoadError):
            TD3.load(str(paths[name]))
    ctrl = make_controller(executor, sim_time=False)
    assert ctrl.active == 'td3'
    for name, path in paths.items():
        result = ctrl.set_parameters([Parameter('model_path', value=str(path))])[0]
        assert result.successful and ctrl.active == 'pure_pursuit', name
        assert ctrl.model is None
        assert 'falling back to pure pursuit' in capfd.readouterr().err, name
        ctrl.set_parameters([Parameter('model_path', value='')])
        assert ctrl.active == 'td3', 'the shipped model loads again'
    ctrl.set_parameters([Parameter('model_path', value=str(paths['obs_nan_range']))])
    probe = Probe(executor)
    probe.send_route([[0.0, 0.0], [3.0, 0.0]])
    assert feed(probe, (0.0, 0.0, 0.0), lambda: probe.cmds and probe.cmds[-1].linear.x > 0)


NO_TORCH = '''
import sys


class HideTorch:
    """Make ``import torch`` fail as it does where torch is not installed."""

    def find_spec(self, name, path=None, target=None):
        if name == 'torch' or name.startswith('torch.'):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, HideTorch())
'''


@pytest.mark.parametrize('model', ['shipped', 'torch_file'])
def test_without_torch_the_shipped_actor_drives(ros, executor, tmp_path, model):
    """No torch installed: the shipped actor (numpy) still drives; a .pt model falls back.

    Issue 14.8 asked for the fallback; the shipped .npz actor needs no torch at all.
    """
    import os
    import subprocess
    import sys

    from mdp_planner import package_paths
    (tmp_path / 'sitecustomize.py').write_text(NO_TORCH)
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(p for p in (str(tmp_path), env.get('PYTHONPATH'))
                                        if p)
    check = subprocess.run([sys.executable, '-c', 'import torch'], env=env,
                           capture_output=True, text=True)
    assert check.returncode != 0 and 'ModuleNotFoundError' in check.stderr
    args = ['-p', 'controller_type:=td3']
    if model == 'torch_file':
        args += ['-p', f'model_path:={package_paths.shipped_model()}']
    log = tmp_path / 'controller.log'
    with open(log, 'w') as out:
        proc = subprocess.Popen([sys.executable, '-m', 'mdp_planner.nodes.controller_node',
                                 '--ros-args', *args],
                                env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        probe = Probe(executor)
        assert spin_until(executor, lambda: probe.route_pub.get_subscription_count() > 0,
                          timeout=30.0), log.read_text()
        probe.send_route([[0.0, 0.0], [3.0, 0.0]])
        moving = feed(probe, ORIGIN, timeout=15.0,
                      until=lambda: probe.cmds and probe.cmds[-1].linear.x > 0)
        assert proc.poll() is None, log.read_text()
        assert moving, log.read_text()
    finally:
        proc.terminate()
        proc.wait(timeout=10.0)
    text = log.read_text()
    if model == 'shipped':
        assert 'controller: TD3 model' in text and 'local_controller_td3.npz' in text, text
        assert 'falling back' not in text, text
    else:
        assert 'needs torch' in text and 'falling back to pure pursuit' in text, text
    assert all_finite_within(probe.cmds)
