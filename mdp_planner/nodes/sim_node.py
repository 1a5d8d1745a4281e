"""sim_node: the simulated robot (World) standing in for a TurtleBot3, on its own sim clock.

Takes ``cmd_vel`` (clamped to the limits, non-finite ignored, stopped after
``cmd_timeout`` s of silence), ``blockers`` (PoseArray: square boxes), ``walkers``
(Float64MultiArray: people walking back and forth, ``data`` laid out as the parameter of
that name, [x0, y0, x1, y1, speed] per walker in ``frame_id``; ``layout`` empty or
[walkers, 5]; replaces all walkers) and, when ``yaml_filename`` is empty, the latched
``map``. Behaves like a real base (REP 105, ``map -> odom -> base_link -> base_scan``):
``odom`` is wheel odometry in ``odom_frame_id`` (starting at zero, with seeded drift when
``odom_drift_*`` are set), ``scan`` is in ``scan_frame_id`` (+inf = no return, REP 117),
``/tf`` carries ``odom -> base_link`` with each odom and ``/tf_static`` ``base_link ->
base_scan``. With ``localization`` on it also stands in for AMCL: ``amcl_pose`` (ground
truth in ``frame_id``) and ``map -> odom`` at ``pose_rate``. It also publishes ``clock``,
``collisions`` and, with each scan, ``walker_poses`` (PoseArray in ``frame_id``); the
``reset`` service puts the robot back at ``start_pose`` and the walkers at their first
points. The physics thread steps at ``physics_rate``, paced by ``real_time_factor``;
every stamp is sim time.
"""

from __future__ import annotations

import array
import math
import threading
import time

import numpy as np
from geometry_msgs.msg import Pose, PoseArray, PoseWithCovarianceStamped, TransformStamped, Twist
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.msg import Odometry
from rclpy._rclpy_pybind11 import RCLError
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float64MultiArray, UInt32
from std_srvs.srv import Empty

from mdp_planner.core.occupancy import MapLoadError, OccupancyGrid
from mdp_planner.package_paths import DEFAULT_START_POSE
from mdp_planner.nodes.conversions import msg_to_grid, pose_xy_yaw, yaw_to_quaternion
from mdp_planner.nodes.lifecycle import ManagedNode
from mdp_planner.nodes.localization import compose, inverse
from mdp_planner.nodes.parameters import Param, ParameterSet
from mdp_planner.nodes.qos import LATCHED, RELIABLE, SENSOR
from mdp_planner.nodes.spin import spin_node
from mdp_planner.nodes.validation import check_frame
from mdp_planner.sim.walkers import MAX_WALKER_SPEED, check_walkers
from mdp_planner.sim.world import TWO_PI, LidarConfig, RobotConfig, World

try:  # a distro's, or built at install time (mdp_planner/tools/build_interfaces.py)
    from tf2_msgs.msg import TFMessage
except ImportError as exc:
    TFMessage = None
    TF2_MSGS_ERROR = str(exc)

#: parameters whose change rebuilds the world (robot pose kept)
WORLD_PARAMS = {'allow_unknown', 'physics_rate', 'footprint_radius', 'max_linear_speed',
                'max_angular_speed', 'max_linear_accel', 'max_angular_accel',
                'scan_beams', 'range_min', 'range_max', 'scan_angle_min', 'scan_fov',
                'scan_noise_std', 'seed', 'engine'}
ROBOT = RobotConfig()  # the parameters' defaults (TurtleBot3 Burger)
MAX_LAG = 0.25  # [s] wall time the loop may fall behind its pace before it stops catching up
FIX_STD_XY = 0.02   # [m] standard deviation amcl_pose reports (the fix itself is exact)
FIX_STD_YAW = 0.02  # [rad]
# tf2_ros's broadcaster profiles: /tf reliable, 100 deep; /tf_static latched.
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
TF_STATIC_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _check_pose(value):
    if len(value) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v)
                                  for v in value):
        return 'must be three finite numbers [x, y, yaw]'
    return None


def _stamp(ns: int):
    return Time(nanoseconds=ns).to_msg()


class DriftingOdometry:
    """Wheel odometry of a base whose calibration is slightly off, integrated from zero.

    Each physics step the true motion in the robot frame is scaled by ``1 + k_linear``
    (translation) and ``1 + k_angular`` (rotation): a wheel radius off by ``linear``
    (fraction of the distance driven) and a wheel base off by ``angular`` (rad per rad
    turned), the systematic errors that dominate real odometry. ``seed`` picks the signs.
    With both zero the odometry is the true motion since start-up, exactly.
    """

    def __init__(self, linear: float = 0.0, angular: float = 0.0, seed: int = 0,
                 pose=(0.0, 0.0, 0.0)):
        signs = np.random.default_rng(seed).choice((-1.0, 1.0), size=2)
        self.k_linear, self.k_angular = linear * signs[0], angular * signs[1]
        self.pose = tuple(float(v) for v in pose)  # (x [m], y [m], yaw [rad]) in odom

    def step(self, before, after):
        """Integrate the true motion from pose ``before`` to ``after`` (map frame)."""
        dx, dy, dyaw = compose(inverse(before), after)
        s = 1.0 + self.k_linear
        self.pose = compose(self.pose, (s * dx, s * dy, (1.0 + self.k_angular) * dyaw))

    def twist(self, v: float, omega: float):
        """What the encoders report for the true ``(v [m/s], omega [rad/s])``."""
        return v * (1.0 + self.k_linear), omega * (1.0 + self.k_angular)


class SimNode(ManagedNode):
    """Run the World, take velocity commands, publish odometry, scans, clock and contacts."""

    def __init__(self, **kwargs):
        super().__init__('sim_node', **kwargs)
        self._lock = threading.Lock()
        # Wakes a step held for a fresh command (max_command_age): a command, a reset, a
        # world rebuild or shutdown.
        self._wake = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._running = threading.Event()  # set while active: the physics thread steps
        self._world = None
        self._thread = None
        self._sim_ns = 0  # sim time runs on across a cleanup: no clock goes back
        self.params = ParameterSet(self, [
            Param('yaml_filename', '', 'Nav2 map_server YAML of the world; empty = take the '
                  '"map" topic', check=self._check_map),
            Param('allow_unknown', False, 'Unknown cells are free space (default: walls)'),
            Param('frame_id', 'map', 'The map frame: start_pose, blockers, walkers, '
                  'amcl_pose and the parent of map -> odom', check=check_frame),
            Param('odom_frame_id', 'odom', 'Frame of the odometry (REP 105)', check=check_frame),
            Param('base_frame_id', 'base_link', 'The robot frame: child of odom',
                  check=check_frame),
            Param('scan_frame_id', 'base_scan', 'Frame of the scans (at the base centre: '
                  'base_link -> base_scan on /tf_static is the identity)', check=check_frame),
            Param('odom_drift_linear', 0.0, 'Odometry scale error in translation (fraction '
                  'of the distance driven; sign from seed)', low=0.0, high=0.5),
            Param('odom_drift_angular', 0.0, 'Odometry scale error in rotation (rad per rad '
                  'turned; sign from seed)', low=0.0, high=0.5),
            Param('localization', True, 'Stand in for AMCL: publish amcl_pose and map -> '
                  'odom from ground truth (off when a real localisation runs)'),
            Param('pose_rate', 5.0, 'amcl_pose and map -> odom per sim second [Hz] (on odom '
                  'ticks, so at most odom_rate)', low=0.1, high=1000.0),
            Param('transform_tolerance', 0.0, 'map -> odom is stamped this far in the future '
                  "[s], as AMCL's transform_tolerance, so that TF lookups of map -> base_link "
                  'at the latest odometry need no extrapolation', low=0.0, high=10.0),
            Param('publish_tf', True, 'Publish /tf and /tf_static (needs tf2_msgs)'),
            Param('start_pose', list(DEFAULT_START_POSE), 'Start pose [x m, y m, yaw rad] '
                  'in the map frame (at start-up and on the reset service)', check=_check_pose),
            Param('real_time_factor', 1.0, 'Sim seconds per wall second; 0 = as fast as '
                  'possible', low=0.0, high=10000.0),
            Param('max_real_time_factor', 0.0, 'Cap of the as-fast-as-possible mode (sim '
                  'seconds per wall second); 0 = no cap', low=0.0, high=10000.0),
            Param('physics_rate', 100.0, 'Physics steps per sim second [Hz]',
                  low=10.0, high=10000.0),
            Param('odom_rate', 50.0, 'odom messages per sim second [Hz]', low=0.1, high=1000.0),
            Param('scan_rate', 10.0, 'scan messages per sim second [Hz]', low=0.1, high=1000.0),
            Param('clock_rate', 100.0, 'clock messages per sim second [Hz]',
                  low=1.0, high=10000.0),
            Param('cmd_timeout', 0.5, 'Sim seconds without cmd_vel before the robot stops',
                  low=0.01, high=3600.0),
            Param('max_command_age', 0.0, 'While the robot is commanded to move, the '
                  'simulation holds (up to cmd_timeout of wall time) until a cmd_vel younger '
                  'than this many sim seconds arrives, so a controller slowed down by a busy '
                  'machine still steers as often per sim second as it would in real time; '
                  '0 = never hold [s]', low=0.0, high=3600.0),
            Param('footprint_radius', ROBOT.radius, 'Robot body radius [m] (collision '
                  'cylinder)', low=0.01, high=5.0),
            Param('max_linear_speed', ROBOT.max_linear, 'Linear velocity limit [m/s]',
                  low=0.0, high=10.0),
            Param('max_angular_speed', ROBOT.max_angular, 'Angular velocity limit [rad/s]',
                  low=0.0, high=50.0),
            Param('max_linear_accel', ROBOT.max_linear_accel, 'Linear acceleration limit '
                  '[m/s^2]', low=0.01, high=100.0),
            Param('max_angular_accel', ROBOT.max_angular_accel, 'Angular acceleration limit '
                  '[rad/s^2]', low=0.01, high=500.0),
            Param('scan_beams', 360, 'Lidar beams per scan', low=1, high=100000),
            Param('range_min', 0.12, 'Lidar minimum range [m]', low=0.0, high=100.0),
            Param('range_max', 3.5, 'Lidar maximum range [m]', low=0.01, high=1000.0),
            Param('scan_angle_min', 0.0, 'Angle of the first beam [rad] from the heading, '
                  'counter-clockwise', low=-TWO_PI, high=TWO_PI),
            Param('scan_fov', TWO_PI, 'Lidar field of view [rad]', low=1e-3, high=TWO_PI),
            Param('scan_noise_std', 0.0, 'Gaussian range noise [m] (seeded)', low=0.0, high=1.0),
            Param('blocker_size', 0.3, 'Side of the square blocker boxes [m]',
                  low=0.01, high=100.0),
            Param('walkers', [], 'People walking back and forth: a flat list of [x0, y0, '
                  'x1, y1, speed] per walker (end points [m] in frame_id, speed in (0, '
                  f'{MAX_WALKER_SPEED:g}] m/s); each is an upright cylinder of radius 0.25 m '
                  'that starts at its first point and waits while the robot is in its way',
                  check=check_walkers),
            Param('seed', 0, 'Seed of the lidar noise and of the odometry drift signs',
                  low=0, high=2**31 - 1),
            Param('engine', 'bullet', 'Geometry engine: pybullet (bullet) or exact numpy '
                  '(planar: faster, for training)', choices=('bullet', 'planar')),
        ], on_change=self.when_configured(self._on_params_changed),
            cross_check=lambda v: None if v['range_min'] < v['range_max']
            else 'range_min must be below range_max')
        self.autostart()

    def configure(self):
        """Load the map file, make the topics and start the (paused) physics thread."""
        self.params.validate(['yaml_filename'])  # deferred while unconfigured
        self._grid = None
        self._rebuild = False  # the world must be rebuilt (map or world parameter changed)
        self._pending_grid = None
        self._reset_pending = False
        self._blocker_poses = []
        self._blockers_dirty = False
        self._walker_specs = list(self.params['walkers'])  # [x0, y0, x1, y1, speed, ...]
        self._walkers_dirty = False
        self._cmd = (0.0, 0.0)
        self._cmd_ns = None  # sim time of the last good command
        self._gave_up_ns = None  # the command the loop stopped waiting to be replaced
        self._collision_base = 0  # contacts of the worlds before the current one
        self.odom_pub = self.create_lifecycle_publisher(Odometry, 'odom', RELIABLE)
        # amcl_pose as AMCL publishes it: reliable, latched, one deep.
        self.pose_pub = self.create_lifecycle_publisher(PoseWithCovarianceStamped, 'amcl_pose',
                                                        LATCHED)
        self._odometry = self._make_odometry((0.0, 0.0, 0.0))
        self._fix_now = False  # publish amcl_pose and map -> odom at the next odom tick
        self.tf_pub = self.tf_static_pub = None
        if self.params['publish_tf'] and TFMessage is None:
            self.get_logger().error(f'tf2_msgs cannot be imported ({TF2_MSGS_ERROR}): running '
                                    'without /tf and /tf_static (rerun `make`, or source a '
                                    'ROS 2 distro)')
        elif self.params['publish_tf']:
            # Absolute, as tf2 listens (Nav2's multi-robot launch remaps /tf:=tf per robot).
            self.tf_pub = self.create_lifecycle_publisher(TFMessage, '/tf', TF_QOS)
            self.tf_static_pub = self.create_lifecycle_publisher(TFMessage, '/tf_static',
                                                                 TF_STATIC_QOS)
        self.scan_pub = self.create_lifecycle_publisher(LaserScan, 'scan', SENSOR)
        # Absolute: every use_sim_time node listens on /clock, whatever its namespace.
        self.clock_pub = self.create_lifecycle_publisher(Clock, '/clock', RELIABLE)
        self.collisions_pub = self.create_lifecycle_publisher(UInt32, 'collisions', RELIABLE)
        self.walker_pub = self.create_lifecycle_publisher(PoseArray, 'walker_poses', RELIABLE)
        self.create_subscription(Twist, 'cmd_vel', self.cmd_callback, RELIABLE)
        self.create_subscription(PoseArray, 'blockers', self.blockers_callback, RELIABLE)
        self.create_subscription(Float64MultiArray, 'walkers', self.walkers_callback, RELIABLE)
        self.create_subscription(OccupancyGridMsg, 'map', self.map_callback, LATCHED)
        self.create_service(Empty, 'reset', self.reset_callback)
        self._load_yaml()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_until_shutdown, name='sim', daemon=True)
        self._thread.start()

    def activate(self):
        """Publish /tf_static and the pose fix, then step (time runs from here)."""
        if self.tf_static_pub is not None:
            self._publish_static_tf()
        with self._lock:
            self._fix_now = True
        self._running.set()

    def deactivate(self):
        """Pause: the physics thread stops stepping, sim time (and /clock) stands still."""
        self._running.clear()

    def cleanup(self):
        """Stop the physics thread and close the world."""
        self._running.clear()
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self._thread = None
        with self._lock:
            if self._world is not None:
                self._world.close()
            self._world = None

    # ------------------------------------------------------------------ parameters
    def _check_map(self, path: str):
        if not path.strip() or self.lifecycle_state == 'unconfigured':
            return None  # configure checks it
        try:
            self._checked = (path, OccupancyGrid.from_yaml(path))
        except (MapLoadError, OSError) as exc:
            return str(exc)
        return None

    def _load_yaml(self):
        path = self.params['yaml_filename']
        if not path.strip():
            self.get_logger().info('no yaml_filename: waiting for the "map" topic')
            return
        checked = getattr(self, '_checked', None)
        try:
            grid = checked[1] if checked and checked[0] == path else OccupancyGrid.from_yaml(
                path)
        except (MapLoadError, OSError) as exc:
            self.get_logger().error(f'cannot load map: {exc}')
            return
        self._checked = None
        self._set_grid(grid, f'map {path}')

    def _set_grid(self, grid: OccupancyGrid, what: str):
        with self._lock:
            self._pending_grid = (grid, what)
            self._rebuild = True
            self._wake.notify_all()

    def _make_odometry(self, pose) -> DriftingOdometry:
        p = self.params
        return DriftingOdometry(p['odom_drift_linear'], p['odom_drift_angular'], p['seed'],
                                pose)

    def _on_params_changed(self, names: set):
        if names & {'odom_drift_linear', 'odom_drift_angular', 'seed'}:
            with self._lock:
                self._odometry = self._make_odometry(self._odometry.pose)
        if names & {'base_frame_id', 'scan_frame_id'} and self.tf_static_pub is not None:
            self._publish_static_tf()
        if 'yaml_filename' in names:
            self._load_yaml()
        if names & WORLD_PARAMS:
            with self._lock:
                self._rebuild = True
                self._wake.notify_all()
        if 'blocker_size' in names:
            with self._lock:
                self._blockers_dirty = True
        if 'walkers' in names:
            self._set_walkers(self.params['walkers'])

    def _set_walkers(self, flat):
        with self._lock:
            self._walker_specs = [float(v) for v in flat]
            self._walkers_dirty = True
        self.get_logger().info(f'{len(flat) // 5} walkers')

    # ------------------------------------------------------------------ inputs
    def cmd_callback(self, msg: Twist):
        v, omega = msg.linear.x, msg.angular.z
        if not (math.isfinite(v) and math.isfinite(omega)):
            self.get_logger().warning(f'ignoring a non-finite cmd_vel (v={v}, omega={omega})',
                                      throttle_duration_sec=1.0)
            return
        with self._lock:
            self._cmd = (v, omega)
            self._cmd_ns = self._sim_ns
            self._wake.notify_all()

    def blockers_callback(self, msg: PoseArray):
        frame = msg.header.frame_id
        if frame and frame != self.params['frame_id']:
            self.get_logger().error(f'ignoring blockers in frame "{frame}": expected '
                                    f'"{self.params["frame_id"]}"')
            return
        poses = []
        for pose in msg.poses:
            x, y, yaw = pose_xy_yaw(pose)
            if not all(math.isfinite(v) for v in (x, y, yaw)):
                self.get_logger().error(f'ignoring a blocker at a non-finite pose ({x}, {y})')
                continue
            poses.append((x, y, yaw))
        with self._lock:
            self._blocker_poses = poses
            self._blockers_dirty = True
        self.get_logger().info(f'{len(poses)} blockers')

    def walkers_callback(self, msg: Float64MultiArray):
        data = list(msg.data)
        dims = [d.size for d in msg.layout.dim]
        error = check_walkers(data)
        if not error and dims and dims != [len(data) // 5, 5]:
            error = f'layout must be [walkers, 5], got {dims}'
        if error:
            self.get_logger().error(f'ignoring walkers: {error}', throttle_duration_sec=1.0)
            return
        self._set_walkers(data)

    def map_callback(self, msg: OccupancyGridMsg):
        if self.params['yaml_filename'].strip():
            return  # a map file was given: it wins over the topic
        try:
            grid = msg_to_grid(msg)
        except ValueError as exc:
            self.get_logger().error(f'ignoring a bad map message: {exc}')
            return
        self._set_grid(grid, 'the "map" topic')

    def reset_callback(self, request, response):
        with self._lock:
            self._reset_pending = True
            self._wake.notify_all()
        return response

    # ------------------------------------------------------------------ simulation
    def _make_world(self, grid: OccupancyGrid, old) -> World:
        p = self.params
        robot = RobotConfig(radius=p['footprint_radius'], max_linear=p['max_linear_speed'],
                            max_angular=p['max_angular_speed'],
                            max_linear_accel=p['max_linear_accel'],
                            max_angular_accel=p['max_angular_accel'])
        lidar = LidarConfig(beams=p['scan_beams'], range_min=p['range_min'],
                            range_max=p['range_max'], angle_min=p['scan_angle_min'],
                            fov=p['scan_fov'], noise_std=p['scan_noise_std'])
        world = World(grid, robot, lidar, physics_dt=1.0 / p['physics_rate'],
                      allow_unknown=p['allow_unknown'], seed=p['seed'], engine=p['engine'])
        world.reset(old.pose if old is not None else p['start_pose'])
        specs = self._walker_specs
        # A rebuild for a changed parameter keeps the walkers where they were.
        keep = old is not None and np.array_equal(old.walkers.ravel(), specs)
        world.set_walkers(specs, old.walker_travelled if keep else None)
        return world

    def _prepare(self):
        """Apply what the callbacks asked for; returns the world (None without a map)."""
        with self._lock:
            rebuild, pending = self._rebuild, self._pending_grid
            self._rebuild, self._pending_grid = False, None
        if rebuild:
            if pending is not None:
                self._grid, what = pending
            if self._grid is not None:
                t0 = time.perf_counter()
                keep = self._world if pending is None else None
                try:
                    world = self._make_world(self._grid, keep)
                except ValueError as exc:
                    self.get_logger().error(f'cannot build the world: {exc}')
                    return self._world
                with self._lock:
                    if self._world is not None:
                        self._collision_base += self._world.collisions
                        self._world.close()
                    self._world = world
                    self._blockers_dirty = True
                    self._fix_now = True
                if pending is not None:
                    self.get_logger().info(
                        f'world from {what}: {world.static_bodies} static bodies for '
                        f'{int((self._grid.blocked(world.allow_unknown)).sum())} blocked '
                        f'cells, built in {1e3 * (time.perf_counter() - t0):.0f} ms')
                if world.clearance() < 0.0:
                    self.get_logger().error(f'the robot at {world.pose} overlaps an obstacle')
        with self._lock:
            world = self._world
            if world is None:
                return None
            if self._blockers_dirty:
                size = self.params['blocker_size']
                world.set_blockers(self._blocker_poses, size=(size, size))
                self._blockers_dirty = False
            if self._walkers_dirty:
                world.set_walkers(self._walker_specs)
                self._walkers_dirty = False
            if self._reset_pending:
                self._reset_pending = False
                self._collision_base += world.collisions
                world.reset(self.params['start_pose'])
                self._cmd, self._cmd_ns = (0.0, 0.0), None
                self._fix_now = True  # the wheels did not see the move: localisation did
                self.get_logger().info(f'reset to {self.params["start_pose"]}')
        return world

    def _run_until_shutdown(self):
        try:
            self._run()
        except RCLError:
            if self.context.ok():
                raise
            # Ctrl-C or a killed stack: the context went away under a publish. Nothing to say.

    def _run(self):
        next_pub = {'odom': 0, 'scan': 0, 'clock': 0, 'collisions': 0}
        next_fix = 0  # sim ns of the next amcl_pose and map -> odom
        anchor = None  # (wall s, sim ns) the pacing is measured from
        pace = None
        last_count = -1
        walkers_shown = False  # the last walker_poses had walkers (one empty one follows)
        last_yield = time.monotonic()
        while not self._stop.is_set():
            try:
                world = self._prepare()
            except Exception as exc:  # noqa: BLE001 - the loop must survive anything
                self.get_logger().error(f'simulation setup failed: {exc}')
                world = None
            if world is None or not self._running.is_set():  # no map yet, or inactive
                self._stop.wait(0.05)
                anchor = None
                continue
            p = self.params.values
            if self._await_command(p):
                anchor = None  # the hold is not lag: pace on from here, no catching up
            dt_ns = int(round(world.physics_dt * 1e9))
            with self._lock:
                if self._cmd_ns is None or self._sim_ns - self._cmd_ns > p['cmd_timeout'] * 1e9:
                    world.set_command(0.0, 0.0)
                else:
                    world.set_command(*self._cmd)
                before = world.pose
                world.step()
                pose, vel = world.pose, world.velocity
                self._odometry.step(before, pose)
                odom_pose, odom_twist = self._odometry.pose, self._odometry.twist(*vel)
                self._sim_ns += dt_ns
                now = self._sim_ns
                due = {k: now >= t for k, t in next_pub.items()}
                fix = due['odom'] and p['localization'] and (now >= next_fix or self._fix_now)
                if fix:
                    self._fix_now = False
                ranges = world.scan() if due['scan'] else None
                walkers = (world.walker_poses if due['scan'] and (
                    walkers_shown or len(world.walkers)) else None)
                count = self._collision_base + world.collisions
                lidar = world.lidar
            for key, rate in (('odom', p['odom_rate']), ('scan', p['scan_rate']),
                              ('clock', p['clock_rate']), ('collisions', 1.0)):
                if due[key]:
                    next_pub[key] = max(next_pub[key] + int(1e9 / rate), now)
            if due['clock']:
                self.clock_pub.publish(Clock(clock=_stamp(now)))
            if fix:
                next_fix = max(next_fix + int(1e9 / p['pose_rate']), now)
            if due['odom']:
                self._publish_odometry(now, pose, odom_pose, odom_twist, fix)
            if ranges is not None:
                self.scan_pub.publish(self._scan(now, ranges, lidar))
            if walkers is not None:
                self.walker_pub.publish(self._walker_poses(now, walkers))
                walkers_shown = len(walkers) > 0
            if due['collisions'] or count != last_count:
                self.collisions_pub.publish(UInt32(data=count))
                last_count = count
            # Pacing: sleep to the wall time this sim time is due at.
            factor = p['real_time_factor'] or p['max_real_time_factor']
            wall = time.monotonic()
            if factor != pace or anchor is None:
                anchor, pace = (wall, now), factor
            if factor > 0.0:
                due_wall = anchor[0] + (now - anchor[1]) * 1e-9 / factor
                if due_wall > wall:
                    time.sleep(due_wall - wall)
                elif wall - due_wall > MAX_LAG:
                    anchor = (wall, now)  # too slow for this pace: do not try to catch up
            elif wall - last_yield > 2e-3:
                time.sleep(0)  # let the executor threads have the interpreter
                last_yield = wall

    def _await_command(self, p) -> bool:
        """Hold the next step while the robot moves on a command older than max_command_age.

        On a loaded machine the controller can fall behind a simulation paced by wall time,
        and the robot then drives on stale commands for many sim steps. A controller that
        stops publishing altogether is waited for once, for cmd_timeout of wall time; then
        the simulation runs on and its cmd_timeout watchdog stops the robot. Returns
        whether the step was held.
        """
        age = p['max_command_age']
        if age <= 0.0:
            return False
        with self._wake:
            cmd_ns = self._cmd_ns
            if cmd_ns is None or self._cmd == (0.0, 0.0) or cmd_ns == self._gave_up_ns:
                return False
            if not age * 1e9 < self._sim_ns - cmd_ns <= p['cmd_timeout'] * 1e9:
                return False  # fresh enough, or the watchdog has stopped the robot already
            if self._wake.wait_for(lambda: (self._cmd_ns != cmd_ns or self._reset_pending
                                            or self._rebuild or self._stop.is_set()),
                                   timeout=p['cmd_timeout']):
                return True
            self._gave_up_ns = cmd_ns
        self.get_logger().warning(
            f'no cmd_vel for {p["cmd_timeout"]:.2f} s of wall time while the robot moves: '
            'running on (a controller on sim time needs a period below max_command_age)',
            throttle_duration_sec=5.0)
        return True

    def _publish_odometry(self, ns: int, truth, odom_pose, twist, fix: bool):
        """Publish odom and odom -> base_link; with ``fix``, amcl_pose and map -> odom too.

        map -> odom is truth ∘ odom^-1 of this very step, so map -> odom -> base_link is
        the true pose exactly.
        """
        p = self.params
        stamp = _stamp(ns)
        msg = Odometry()
        msg.header.stamp = stamp
        msg.header.frame_id = p['odom_frame_id']
        msg.child_frame_id = p['base_frame_id']
        _set_pose(msg.pose.pose, odom_pose)
        msg.twist.twist.linear.x, msg.twist.twist.angular.z = float(twist[0]), float(twist[1])
        self.odom_pub.publish(msg)
        transforms = [_transform(stamp, p['odom_frame_id'], p['base_frame_id'], odom_pose)]
        if fix:
            amcl = PoseWithCovarianceStamped()
            amcl.header.stamp = stamp
            amcl.header.frame_id = p['frame_id']
            _set_pose(amcl.pose.pose, truth)
            amcl.pose.covariance[0] = amcl.pose.covariance[7] = FIX_STD_XY ** 2
            amcl.pose.covariance[35] = FIX_STD_YAW ** 2
            self.pose_pub.publish(amcl)
            future = _stamp(ns + int(round(p['transform_tolerance'] * 1e9)))
            transforms.append(_transform(future, p['frame_id'], p['odom_frame_id'],
                                         compose(truth, inverse(odom_pose))))
        if self.tf_pub is not None:
            self.tf_pub.publish(TFMessage(transforms=transforms))

    def _publish_static_tf(self):
        p = self.params
        self.tf_static_pub.publish(TFMessage(transforms=[_transform(
            _stamp(self._sim_ns), p['base_frame_id'], p['scan_frame_id'], (0.0, 0.0, 0.0))]))

    def _scan(self, ns: int, ranges, lidar: LidarConfig) -> LaserScan:
        msg = LaserScan()
        msg.header.stamp = _stamp(ns)
        msg.header.frame_id = self.params['scan_frame_id']
        msg.angle_min = float(lidar.angle_min)
        msg.angle_increment = float(lidar.angle_increment)
        msg.angle_max = float(lidar.angle_min + lidar.angle_increment * (lidar.beams - 1))
        msg.scan_time = float(1.0 / self.params['scan_rate'])
        msg.range_min = float(lidar.range_min)
        msg.range_max = float(lidar.range_max)
        msg.ranges = array.array('f', ranges.tobytes())
        return msg

    def _walker_poses(self, ns: int, poses) -> PoseArray:
        msg = PoseArray()
        msg.header.stamp = _stamp(ns)
        msg.header.frame_id = self.params['frame_id']
        for x, y, yaw in poses.tolist():
            pose = Pose()
            pose.position.x, pose.position.y = x, y
            pose.orientation = yaw_to_quaternion(yaw)
            msg.poses.append(pose)
        return msg

    # ------------------------------------------------------------------ queries
    @property
    def sim_time(self) -> float:
        """Simulated time [s] since start."""
        return self._sim_ns * 1e-9

    @property
    def world(self):
        """The current World (None before a map); do not step it from outside."""
        return self._world


def _set_pose(pose: Pose, xyyaw):
    pose.position.x, pose.position.y = float(xyyaw[0]), float(xyyaw[1])
    pose.orientation = yaw_to_quaternion(float(xyyaw[2]))


def _transform(stamp, parent: str, child: str, xyyaw) -> TransformStamped:
    """``parent -> child``: the pose (x [m], y [m], yaw [rad]) of ``child`` in ``parent``."""
    tf = TransformStamped()
    tf.header.stamp, tf.header.frame_id, tf.child_frame_id = stamp, parent, child
    tf.transform.translation.x = float(xyyaw[0])
    tf.transform.translation.y = float(xyyaw[1])
    tf.transform.rotation = yaw_to_quaternion(float(xyyaw[2]))
    return tf


def main(args=None):
    """Run sim_node until interrupted."""
    spin_node(SimNode, args)


if __name__ == '__main__':
    main()
