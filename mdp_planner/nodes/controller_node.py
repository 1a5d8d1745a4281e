"""controller_node: follow the route with the TD3 actor (or pure pursuit), publish cmd_vel.

Follows ``route`` (the latched ``plan`` until a route arrives; both in the map frame) on
the robot's map-frame pose (:class:`~mdp_planner.nodes.localization.MapPose`: TF or
``amcl_pose``), with velocities from ``odom`` and the ``scan``: at ``control_rate`` Hz it
steers to the point ``lookahead`` ahead on the path (closer near obstacles ahead), by the
TD3 actor on
:mod:`mdp_planner.core.observation` (the contract it was trained on) or by pure pursuit
(also the fallback when no model loads), and publishes ``cmd_vel``. A scan reading within
``safety_distance`` of the direction of travel turns forward motion into a slow back-off
toward the path; it stops at the goal, on an empty path, on silent or non-finite
odometry, without a map pose and on a silent lidar. Malformed messages are dropped with a
reason, and what it publishes is finite and within the speed limits whatever came in.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Optional

import numpy as np
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry, Path
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import LaserScan
from std_srvs.srv import Trigger

from mdp_planner import package_paths
from mdp_planner.core.local_control import (TRAVEL_CONE, ControlSettings, LocalController,
                                            ScanLayout)
from mdp_planner.core.observation import ObservationConfig
from mdp_planner.core.policy import ActorPolicy, ModelLoadError, load_policy
from mdp_planner.nodes import localization
from mdp_planner.nodes.conversions import msg_to_points
from mdp_planner.nodes.lifecycle import ManagedNode
from mdp_planner.nodes.localization import MapPose
from mdp_planner.nodes.parameters import Param, ParameterSet
from mdp_planner.nodes.polled import Gate
from mdp_planner.nodes.qos import LATCHED, ODOM_QUEUE, RELIABLE, SENSOR
from mdp_planner.nodes.spin import spin_node
from mdp_planner.nodes.validation import DropLog, check_frame, check_laser_scan, check_path

if TYPE_CHECKING:
    from mdp_planner.core.td3 import TD3

WATCHDOG_PERIOD = 0.25       # [s wall] how often the wall-clock watchdog looks
WATCHDOG_MIN_SILENCE = 1.0   # [s wall] odometry silence that always stops the robot


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


class ControllerNode(ManagedNode):
    """Local controller: route + odom + scan in, cmd_vel out at a fixed rate."""

    LAZY_CLOCK = True  # sim time read when asked (ManagedNode.now)

    def __init__(self, **kwargs):
        super().__init__('controller_node', **kwargs)
        d = ControlSettings()
        self.params = ParameterSet(self, [
            Param('controller_type', 'td3', 'Learned TD3 actor or the classical pure pursuit',
                  choices=('td3', 'pure_pursuit')),
            Param('model_path', '', 'TD3 model: an actor file (.npz) or a torch model file '
                  '(.pt, needs torch); empty = the shipped model (.pt, or its .npz actor '
                  'where torch is not installed)'),
            Param('lookahead', d.lookahead, 'Distance ahead on the path of the point steered '
                  'to [m]; both controllers shorten it near obstacles ahead (1.5x the '
                  'nearest reading in the front half, at least recovery_lookahead)',
                  low=0.05, high=5.0),
            Param('goal_tolerance', d.goal_tolerance, 'Stop within this distance of the goal '
                  '[m]', low=0.01, high=2.0),
            Param('max_linear_speed', d.max_linear_speed, 'Forward speed limit [m/s]',
                  low=0.0, high=5.0),
            Param('max_angular_speed', d.max_angular_speed, 'Turn rate limit [rad/s]',
                  low=0.0, high=20.0),
            Param('max_angular_accel', d.max_angular_accel, "The robot's angular acceleration "
                  'limit [rad/s^2]: turns on the spot slow down in time to end facing the '
                  'path', low=0.01, high=100.0),
            Param('safety_distance', d.safety_distance, 'A scan reading closer than this [m] '
                  f'within {math.degrees(TRAVEL_CONE):.0f} deg of the direction of travel '
                  'stops forward motion (0 disables)', low=0.0, high=5.0),
            Param('footprint_radius', d.footprint_radius, 'Radius of the robot body [m] '
                  '(TurtleBot3 Burger: 0.105)', low=0.01, high=5.0),
            Param('rotate_to_heading_angle', d.rotate_to_heading_angle, 'Pure pursuit turns on '
                  'the spot while the lookahead point is further off the heading than this '
                  '[rad] (an arc from a larger bearing swings wide of the path)',
                  low=0.05, high=math.pi),
            Param('recovery_lookahead', d.recovery_lookahead, 'Lookahead [m] of the pure '
                  'pursuit that tracks the path after a safety stop', low=0.05, high=5.0),
            Param('recovery_distance', d.recovery_distance, 'Path length [m] tracked with the '
                  'short lookahead after a safety stop', low=0.0, high=100.0),
            Param('control_rate', 10.0, 'cmd_vel messages per second [Hz] (node clock)',
                  low=0.5, high=200.0),
            Param('odom_timeout', 0.5, 'Stop when no odometry came for this long [s]',
                  low=0.01, high=60.0),
            Param('scan_timeout', 1.0, 'Stop when no valid scan came for this long [s] '
                  '(every controller: the safety stop needs the scan)', low=0.01, high=60.0),
            Param('frame_id', 'map', 'The map frame: routes and plans must be in it, the '
                  'robot steers on its pose in it', check=check_frame),
            *localization.PARAMS,
        ], on_change=self.when_configured(self._on_params_changed))
        self.drops = DropLog(self.get_logger())
        self.last_step_s = 0.0  # wall time of the last control step [s]
        self.autostart()

    def configure(self):
        """Load the controller, make the pose source, topics and the (stopped) timers."""
        self.local = LocalController(self._settings())
        self._load_controller()
        self._vel = (0.0, 0.0)
        self._odom_time = None  # node-clock seconds of the last good odometry
        self._odom_wall = None  # time.monotonic() of the last good odometry
        self._scan = None
        self._scan_time = None
        self._layout_key = None
        self._layout: Optional[ScanLayout] = None
        self._route_seen = False
        self._no_goal = False      # the latest plan was empty: routes wait for a new one
        self._held_route = None    # the route that came while _no_goal held
        self._stopped = True  # the last published command was zero (or none yet)
        # Odometry, scans and the pose topic queue; each control step takes them (three
        # executor wakes fewer per step, and the same inputs the step would have used).
        self._inputs = Gate(self, is_open=False)
        self.localization = MapPose(self, self.params, self.drops.drop, gate=self._inputs)
        self.cmd_pub = self.create_lifecycle_publisher(Twist, 'cmd_vel', RELIABLE)
        self._path_subs = (self.create_subscription(Path, 'route', self.route_callback, LATCHED),
                           self.create_subscription(Path, 'plan', self.plan_callback, LATCHED))
        self._readings = (
            self._inputs.subscribe(Odometry, 'odom', self.odom_callback, ODOM_QUEUE),
            self._inputs.subscribe(LaserScan, 'scan', self.scan_callback, SENSOR))
        self.create_service(Trigger, '~/is_ready', self.is_ready_callback)
        self._timer = self._make_timer()
        # On sim time the control timer stops with the simulator's clock; this one does not.
        self._watchdog = self.create_timer(WATCHDOG_PERIOD, self.watchdog_callback,
                                           clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._watchdog.cancel()

    def unmatched(self) -> list:
        """What has no peer matched yet: a goal sent now would wait on it.

        A path source (``route`` or ``plan``), ``odom`` and ``scan`` need a publisher,
        ``cmd_vel`` a subscriber. These are this node's own DDS matches: another node's view
        of the ROS graph can show both ends of a topic a second before they match.
        """
        missing = []
        if not any(sub.get_publisher_count() for sub in self._path_subs):
            missing.append('route or plan')
        missing += [sub.topic_name for sub in self._readings if not sub.get_publisher_count()]
        if not self.cmd_pub.get_subscription_count():
            missing.append(self.cmd_pub.topic_name)
        return missing

    def is_ready_callback(self, request, response):
        """``~/is_ready``: success once active and every input and output has matched."""
        missing = self.unmatched()
        if not self.is_active:
            missing.insert(0, 'not active')
        response.success = not missing
        response.message = ('ready' if response.success
                            else 'waiting for: ' + ', '.join(missing))
        return response

    @property
    def active(self) -> str:
        """The controller in use: ``'td3'`` or ``'pure_pursuit'``."""
        return self.local.kind

    @property
    def model(self) -> Optional[ActorPolicy | TD3]:
        """The TD3 model in use (an actor file or a torch model); None with pure pursuit."""
        return self.local.model

    def activate(self):
        """Start the control and watchdog timers."""
        self._stopped = True
        self._resume()

    def deactivate(self):
        """Stop the timers and the robot: one zero Twist."""
        self._idle()
        self.cmd_pub.publish(Twist())
        self._stopped = True

    # ------------------------------------------------------------------ parameters
    def _make_timer(self):
        """The control timer at ``control_rate`` (node clock), running only while active."""
        timer = self.create_timer(1.0 / self.params['control_rate'], self.timer_callback)
        if not self.is_active:
            timer.cancel()
        return timer

    def _settings(self) -> ControlSettings:
        return ControlSettings.from_dict(self.params.values)

    def _load_controller(self):
        """Load the TD3 model when asked for; fall back to pure pursuit with a warning."""
        self.local.set_policy(None)
        if self.params['controller_type'] != 'td3':
            self.get_logger().info('controller: pure pursuit')
            return
        path = self.params['model_path'].strip() or str(package_paths.controller_model())
        try:
            model = load_policy(path)
        except ImportError as exc:
            self.get_logger().warning(f'{path}: a torch model file needs torch ({exc}); '
                                      'falling back to pure pursuit')
            return
        except ModelLoadError as exc:
            self.get_logger().warning(f'{exc}; falling back to pure pursuit')
            return
        except Exception as exc:  # the loader's bug must not take the node down with it
            self.get_logger().error(f'{path}: unexpected {type(exc).__name__} loading the '
                                    f'model: {exc}; falling back to pure pursuit')
            return
        # The model file says how it was trained; older files fall back to the defaults.
        try:
            config = ObservationConfig.from_dict(model.metadata.get('obs'))
        except (TypeError, ValueError) as exc:
            self.get_logger().warning(f'{path}: unusable observation settings in the model '
                                      f'metadata ({exc}); falling back to pure pursuit')
            return
        expected = config.size
        if model.obs_dim != expected or model.act_dim != 2:
            self.get_logger().warning(
                f'{path}: the model takes {model.obs_dim} observations and {model.act_dim} '
                f'actions, a local controller needs {expected} and 2; falling back to pure '
                'pursuit')
            return
        self.local.set_policy(model, config)
        self.get_logger().info(f'controller: TD3 model {path} '
                               f"({model.metadata.get('steps', '?')} training steps)")

    def _on_params_changed(self, names: set):
        if names & {'controller_type', 'model_path'}:
            self._load_controller()
        self.local.configure(self._settings())
        if 'control_rate' in names:
            self.destroy_timer(self._timer)
            self._timer = self._make_timer()

    # ------------------------------------------------------------------ inputs
    def _now(self) -> float:
        return self.now().nanoseconds * 1e-9

    def _set_path(self, msg: Path, source: str):
        # The robot steers on its map pose: a path in another frame cannot be followed.
        reason = check_path(msg, self.params['frame_id'])
        if reason is not None:
            self.drops.drop(source, reason)
            return
        points = msg_to_points(msg)
        self.local.set_path(points)
        if self.local.tracker is None:
            self.get_logger().info(f'empty {source}: stopping')
            self._stop()
            return
        if self.is_active and self._timer.is_canceled():
            self._resume()
        self.get_logger().info(f'following a {source} of {len(points)} poses, '
                               f'{self.local.tracker.length:.2f} m')

    def route_callback(self, msg: Path):
        self._route_seen = True
        if self._no_goal and msg.poses:
            # decision_node's route for the goal the empty plan took away, or the route for
            # the next plan, heard first (two topics, any order): the plan decides which.
            self._held_route = msg
            return
        self._set_path(msg, 'route')

    def plan_callback(self, msg: Path):
        # With decision_node up the robot follows its routes, but an empty plan (the goal
        # was cleared, or none is reachable) stops it at once, not one route later.
        held, self._held_route = self._held_route, None
        if check_path(msg, self.params['frame_id']) is None:
            self._no_goal = not msg.poses
            if msg.poses and held is not None and _stamp_ns(held) >= _stamp_ns(msg):
                self._set_path(held, 'route')   # made after this plan: it is this plan's
                return
        if not self._route_seen or self._no_goal:
            self._set_path(msg, 'plan')

    def odom_callback(self, msg: Odometry):
        """Velocities and liveness; the pose only moves the map pose on (never is one)."""
        reason = self.localization.odometry(msg)
        if reason is not None:
            self.drops.drop('odom', f'{reason}; stopping')
            self._odom_time = None
            self._stop()
            return
        self._vel = (msg.twist.twist.linear.x, msg.twist.twist.angular.z)
        self._odom_time = self._now()
        self._odom_wall = time.monotonic()

    def scan_callback(self, msg: LaserScan):
        reason = check_laser_scan(msg)
        if reason is not None:
            # The last good scan stays until scan_timeout says it is too old.
            self.drops.drop('scan', reason)
            return
        self._scan = msg
        self._scan_time = self._now()

    # ------------------------------------------------------------------ control
    def _stop(self):
        """Publish one zero Twist (none while already stopped)."""
        if not self._stopped:
            self.cmd_pub.publish(Twist())
            self._stopped = True

    def _publish(self, v: float, omega: float):
        """Publish ``(v [m/s], omega [rad/s])`` clamped to the limits; stop if not finite."""
        v, omega = float(v), float(omega)
        if not (math.isfinite(v) and math.isfinite(omega)):
            self.get_logger().error(f'non-finite command (v {v}, omega {omega}): stopping',
                                    throttle_duration_sec=5.0)
            return self._stop()
        p = self.params
        msg = Twist()
        msg.linear.x = min(max(v, -p['max_linear_speed']), p['max_linear_speed'])
        msg.angular.z = min(max(omega, -p['max_angular_speed']), p['max_angular_speed'])
        self.cmd_pub.publish(msg)
        self._stopped = False

    def _scan_arrays(self):
        """``(ranges [m], layout)`` of the current scan (the layout cached while it holds)."""
        scan = self._scan
        ranges = np.asarray(scan.ranges, dtype=np.float64)
        key = (len(ranges), scan.angle_min, scan.angle_increment, scan.range_min)
        if key != self._layout_key:
            self._layout = ScanLayout.regular(*key)
            self._layout_key = key
        return ranges, self._layout

    def observation(self, target_xy) -> np.ndarray:
        """The TD3 observation of the current scan and velocities, ``target_xy`` [m] in base."""
        ranges, layout = self._scan_arrays()
        return self.local.observation(ranges, layout, target_xy, self._vel)

    def watchdog_callback(self):
        """Stop on silent odometry measured on the wall clock (sim time may have stopped)."""
        if self._stopped:
            return
        self._inputs.poll()
        limit = max(self.params['odom_timeout'], WATCHDOG_MIN_SILENCE)
        if self._odom_wall is None or time.monotonic() - self._odom_wall > limit:
            self.get_logger().warning(f'no odometry for {limit:.1f} s of wall time: stopping')
            self._stop()
        elif self.cmd_pub.get_subscription_count() == 0:
            self.get_logger().warning('nobody subscribes to cmd_vel: stopping',
                                      throttle_duration_sec=5.0)
            self._stop()

    def timer_callback(self):
        """One control step; a step that fails stops the robot, and the node runs on."""
        t0 = time.perf_counter()
        try:
            self._control_step()
        except Exception as exc:  # raised out of a timer, it would end the node
            self.get_logger().error(f'control step failed: {type(exc).__name__}: {exc}; '
                                    'stopping', throttle_duration_sec=5.0)
            self._stop()
            return
        self.last_step_s = time.perf_counter() - t0

    def _resume(self):
        """Restart the control timer, keeping only the readings that are still fresh."""
        # Queued while nobody looked: a lidar or odometry dead since must not look alive.
        self._inputs.poll(self._readings, max_age=self.params['odom_timeout'])
        self.clock_gate.open()  # the control timer runs on the node clock: sim time moves it
        self._timer.reset()
        self._watchdog.reset()

    def _idle(self):
        """Stop the timers; sim time is then read only when asked."""
        self._timer.cancel()
        self._watchdog.cancel()
        self.clock_gate.close()

    def _control_step(self):
        if self.local.tracker is None or self.local.arrived:
            # Nothing to follow: idle (no steps, no readings taken) until a path comes.
            self._idle()
            return self._stop()
        self._inputs.poll()
        now = self._now()
        if self._odom_time is None or now - self._odom_time > self.params['odom_timeout']:
            if not self._stopped:
                self.get_logger().warning('no recent odometry: stopping')
            return self._stop()
        pose = self.localization.pose()
        if pose is None:
            if not self._stopped:
                self.get_logger().warning('no map-frame pose yet: stopping')
            return self._stop()
        if self._scan is None or now - self._scan_time > self.params['scan_timeout']:
            # Without a scan neither the safety stop nor TD3 can see: a dead lidar stops.
            if not self._stopped:
                self.get_logger().warning('no recent scan: stopping')
            return self._stop()
        ranges, layout = self._scan_arrays()
        v, omega, mode = self.local.step(pose[:3], self._vel, ranges, layout)
        if mode == 'arrived':
            self.get_logger().info('goal reached')
            return self._stop()
        if mode == 'safety':
            self.get_logger().warning('obstacle within safety_distance ahead: no forward '
                                      'motion, backing off', throttle_duration_sec=2.0)
        self._publish(v, omega)


def main(args=None):
    """Run controller_node until Ctrl-C."""
    spin_node(ControllerNode, args)


if __name__ == '__main__':
    main()
