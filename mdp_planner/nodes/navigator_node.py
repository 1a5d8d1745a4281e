"""navigator_node: serve ``navigate_to_pose`` (nav2_msgs/action/NavigateToPose) on the stack.

A goal is checked (map frame, finite), published on ``goal_pose`` and followed through
``plan``, ``route``, the map-frame pose (:mod:`~mdp_planner.nodes.localization`: TF or
``amcl_pose``), ``odom`` (velocities), ``cmd_vel``, ``collisions`` and planner_node's errors on
``/rosout`` by :class:`mdp_planner.core.navigation.Navigation`, which says what feedback
to send (``feedback_rate`` Hz, wall clock) and how the goal ends. Cancel, and an abort for
no progress or a blocked robot, stop the robot with an empty Path on ``route`` (on which
controller_node stops at once) and on ``plan`` (the stack's stop: decision_node forgets the
goal and publishes an empty route itself, never again a route to the stopped goal). The
empty plan comes from planner_node's ``~/clear_goal``, so that the planner forgets the goal
too (else a new map would replan it); without that service, from this node.
A newer goal preempts (aborts) the current one. Without nav2_msgs the node logs why and
serves nothing; the rest of the stack runs as before.
"""

from __future__ import annotations

import math
import time
from types import SimpleNamespace

from geometry_msgs.msg import Pose, PoseStamped, Twist
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import Log
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rclpy.time import Time
from std_msgs.msg import UInt32
from std_srvs.srv import Trigger

from mdp_planner.core.navigation import (ABORTED, CANCELED, SUCCEEDED, Navigation,
                                         NavigatorSettings, Outcome, ends_near, invalid_goal)
from mdp_planner.nodes import localization
from mdp_planner.nodes.conversions import msg_to_points, yaw_to_quaternion
from mdp_planner.nodes.lifecycle import ManagedNode
from mdp_planner.nodes.localization import MapPose
from mdp_planner.nodes.parameters import Param, ParameterSet
from mdp_planner.nodes.qos import LATCHED, RELIABLE
from mdp_planner.nodes.spin import spin_node
from mdp_planner.nodes.validation import (DropLog, check_frame, check_node_name, check_path,
                                          check_pose_stamped, check_twist)

try:
    from nav2_msgs.action import NavigateToPose
    NAV2_MSGS_ERROR = ''
except ImportError as exc:  # a pip-only set-up whose interface build failed
    NavigateToPose = None
    NAV2_MSGS_ERROR = str(exc)

ECHO_WAIT = 0.5  # [s wall] a new goal waits at most this long for our own stop to come back
GOAL_RESEND = 5.0  # [s wall] a goal the planner has not answered this long is sent once more
CLEAR_WAIT = 5.0  # [s wall] ... and this long for planner_node to answer clear_goal
# Lines logged from now on only: an error from before a goal is no reason for it.
ROSOUT_NEW = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)

_D = NavigatorSettings()
PARAMS = [
    Param('frame_id', 'map', 'The map frame: goals must be in it, the pose is taken in it',
          check=check_frame),
    Param('goal_tolerance', _D.goal_tolerance, 'Succeeded: at rest this close [m] to the '
          "plan's end (the goal, or where the planner moved a goal in an obstacle)",
          low=0.01, high=10.0),
    Param('stopped_speed', _D.stopped_speed, 'At rest: odometry speeds below this [m/s and '
          'rad/s]', low=0.001, high=1.0),
    Param('progress_timeout', _D.progress_timeout, 'Abort when the robot has not moved '
          'progress_radius for this long [s], or no plan came for this long', low=0.5,
          high=3600.0),
    Param('progress_radius', _D.progress_radius, 'Distance [m] the robot must move to make '
          'progress (Nav2 SimpleProgressChecker required_movement_radius)', low=0.01,
          high=10.0),
    Param('plan_match_distance', _D.plan_match_distance, 'A plan ending further than this '
          '[m] from the goal is not the answer to it', low=0.01, high=10.0),
    Param('reason_wait', _D.reason_wait, 'After an empty plan, how long [s] to wait for the '
          "planner's logged reason", low=0.0, high=60.0),
    Param('stop_timeout', _D.stop_timeout, 'After a cancel, the longest wait [s] for the '
          'robot to be at rest before answering canceled', low=0.0, high=60.0),
    Param('nominal_speed', _D.nominal_speed, 'Speed [m/s] for estimated_time_remaining while '
          'the robot is not moving', low=0.01, high=10.0),
    Param('speed_window', _D.speed_window, 'estimated_time_remaining uses the mean speed '
          'over this long [s]', low=0.1, high=600.0),
    Param('abort_on_collision', _D.abort_on_collision, 'Abort (blocked) when sim_node '
          'reports a new contact during a goal'),
    Param('feedback_rate', 5.0, 'Feedback messages and goal checks per second [Hz, wall '
          'clock: cancel works while sim time stands still]', low=0.5, high=100.0),
    Param('planner_node_name', 'planner_node', 'Name of the planner node whose /rosout '
          'errors give the reason of a rejected goal (same namespace as this node)',
          check=check_node_name),
    *localization.PARAMS,
]


def logger_name(namespace: str, node_name: str) -> str:
    """The rcl logger name (``name`` on /rosout) of ``node_name`` in ``namespace``."""
    return '.'.join([part for part in namespace.split('/') if part] + [node_name])


class _Goal:
    """One accepted goal: its handle, its Navigation, the Future its execute awaits."""

    def __init__(self, handle, nav: Navigation, request: PoseStamped):
        self.handle = handle
        self.nav = nav
        self.request = request
        self.sent = False          # published on goal_pose
        self.sent_at = 0.0         # [s wall] when
        self.resent = False
        self.done = Future()


class NavigatorNode(ManagedNode):
    """NavigateToPose over goal_pose / plan / route: feedback, outcome, cancel, preempt."""

    def __init__(self, **kwargs):
        super().__init__('navigator_node', **kwargs)
        self.params = ParameterSet(self, PARAMS, on_change=self.when_configured(self._on_params))
        self._drops = DropLog(SimpleNamespace(warning=lambda m: self.get_logger().warning(m)))
        self._goals = {}            # goal id -> _Goal, until its execute has answered
        self.server = None
        self.autostart()

    def configure(self):
        """Topics, the pose source and the navigate_to_pose server (goals taken when active)."""
        self._goal = None           # the current _Goal (None before the first)
        self._collisions = None     # sim_node's contact count, when it publishes one
        self._pose_msg = None       # (stamp, Pose) of the last map-frame pose
        self._stop_pub = None       # unused: matched before it is needed (discovery is slow)
        self._used_stop_pubs = []   # each holds a stop; destroyed when the next goal goes out
        # Our own empty plans and routes, published and not yet heard back.
        self._echoes = {'plan': 0, 'route': 0}
        self._stop_time = -math.inf  # [s wall] of the last stop
        self._goal_echoes = 0       # goals published and not yet heard back
        self._stop_pending = False  # a stop is out and decision_node has not answered it
        self._stopped_goal = None   # (x, y) of a goal stopped by us; its replans are stopped
        self._clearing = None       # the pending clear_goal call of the last stop
        if NavigateToPose is None:
            self.get_logger().error(
                f'nav2_msgs cannot be imported ({NAV2_MSGS_ERROR}): navigate_to_pose is not '
                'served. Build it with `make` (mdp_planner/tools/build_interfaces.py) or '
                'source a ROS 2 distro with nav2_msgs; the rest of the stack runs without it.')
            return
        self.planner_logger = logger_name(self.get_namespace(), self.params['planner_node_name'])
        self._clear_client = self._make_clear_client()
        self.goal_pub = self.create_lifecycle_publisher(PoseStamped, 'goal_pose', RELIABLE)
        self._stop_pub = self.create_lifecycle_publisher(Path, 'plan', LATCHED)
        self._route_stop_pub = self.create_lifecycle_publisher(Path, 'route', LATCHED)
        self.create_subscription(PoseStamped, 'goal_pose', self.goal_pose_callback, RELIABLE)
        self.create_subscription(Path, 'plan', self.plan_callback, LATCHED)
        self.create_subscription(Path, 'route', self.route_callback, LATCHED)
        self.localization = MapPose(self, self.params, self._drops.drop)
        self.create_subscription(Odometry, 'odom', self.odom_callback, RELIABLE)
        self.create_subscription(Twist, 'cmd_vel', self.cmd_vel_callback, RELIABLE)
        self.create_subscription(UInt32, 'collisions', self.collisions_callback, RELIABLE)
        self.create_subscription(Log, '/rosout', self.rosout_callback, ROSOUT_NEW)
        self.server = ActionServer(
            self, NavigateToPose, 'navigate_to_pose', execute_callback=self.execute_callback,
            goal_callback=self.goal_callback, handle_accepted_callback=self.accepted_callback,
            cancel_callback=self.cancel_callback)
        self._timer = self._make_timer()

    def deactivate(self):
        """Abort the goal being driven to, stopping the robot."""
        if self._active() is not None:
            self._finish(self._goal, self._goal.nav.end(Outcome(
                ABORTED, error_msg='navigator_node deactivated', stop=True)))

    def cleanup(self):
        """Answer the goals still waiting; destroy the action server."""
        for goal in self._goals.values():
            if not goal.done.done():
                goal.done.set_result(Outcome(ABORTED, error_msg='navigator_node is shutting '
                                             'down'))
        if self.server is not None:
            self.server.destroy()
            self.server = None

    # ------------------------------------------------------------------ parameters
    def _make_timer(self):
        # On sim time a timer stops with the simulator's clock; a cancel must not.
        return self.create_timer(1.0 / self.params['feedback_rate'], self.timer_callback,
                                 clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _make_clear_client(self):
        return self.create_client(Trigger, f"{self.params['planner_node_name']}/clear_goal")

    def _settings(self) -> NavigatorSettings:
        return NavigatorSettings.from_dict(self.params.values)

    def _on_params(self, names):
        if self.server is None:
            return
        if self._goal is not None:
            self._goal.nav.settings = self._settings()
        if 'feedback_rate' in names:
            self.destroy_timer(self._timer)
            self._timer = self._make_timer()
        if 'planner_node_name' in names:
            self.planner_logger = logger_name(self.get_namespace(),
                                              self.params['planner_node_name'])
            self.destroy_client(self._clear_client)
            self._clear_client = self._make_clear_client()

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _active(self):
        """The current goal's Navigation while it runs, else None."""
        goal = self._goal
        return goal.nav if goal is not None and goal.nav.active else None

    # ------------------------------------------------------------------ action
    def goal_callback(self, request):
        """Take goals while active (as Nav2's bt_navigator), reject them otherwise."""
        if self.is_active:
            return GoalResponse.ACCEPT
        self.get_logger().warning('navigate_to_pose: navigator_node is not active; goal '
                                  'rejected')
        return GoalResponse.REJECT

    def accepted_callback(self, handle):
        """A new goal: preempt the current one, check this one, start executing it."""
        now = self._now()
        if self._active() is not None:
            self._finish(self._goal, self._goal.nav.preempt(now))
        request = handle.request.pose
        nav = Navigation(_xy(request), now, self._settings(), self._collisions)
        goal = _Goal(handle, nav, request)
        self._goal = self._goals[bytes(handle.goal_id.uuid)] = goal
        error = check_pose_stamped(request, self.params['frame_id'])
        if error:
            self._finish(goal, nav.end(invalid_goal(error)))
        else:
            self._stopped_goal = None
            self.get_logger().info(f'navigate_to_pose: goal ({request.pose.position.x:.2f}, '
                                   f'{request.pose.position.y:.2f})')
            self._send_goal(goal)
        handle.execute()

    async def execute_callback(self, handle):
        """Wait (without blocking the executor) for the goal's outcome; answer the result."""
        goal = self._goals.get(bytes(handle.goal_id.uuid))
        if goal is None:
            outcome = Outcome(ABORTED, error_msg='unknown goal')
        else:
            outcome = await goal.done
            del self._goals[bytes(handle.goal_id.uuid)]
        if outcome.status == SUCCEEDED:
            handle.succeed()
        elif outcome.status == CANCELED and handle.is_cancel_requested:
            handle.canceled()
        else:
            handle.abort()
        return NavigateToPose.Result(error_code=outcome.error_code, error_msg=outcome.error_msg)

    def cancel_callback(self, handle):
        """Cancel: stop the robot now; the goal ends canceled once the robot is at rest."""
        goal = self._goal
        if goal is not None and goal.handle is handle and goal.nav.active:
            self._stop_robot(goal.nav.goal, 'canceled')
            goal.nav.cancel(self._now())
        return CancelResponse.ACCEPT

    def timer_callback(self):
        """Send a waiting goal, check the current one, publish its feedback."""
        goal = self._goal
        if goal is None or not goal.nav.active:
            return
        if not goal.sent:
            self._send_goal(goal)
        elif (not goal.resent and goal.nav.state == 'planning' and not goal.nav.rejected
              and time.monotonic() - goal.sent_at > GOAL_RESEND):
            # Lost while the planner's subscription was still being matched (a stack
            # starting up): once more costs at most one replan of the same goal.
            goal.sent, goal.resent = False, True
            self._send_goal(goal)
        outcome = goal.nav.update(self._now())
        if outcome is not None:
            self._finish(goal, outcome)
        else:
            self._publish_feedback(goal)

    # ------------------------------------------------------------------ inputs
    def goal_pose_callback(self, msg):
        """Our own goals come back here; any other goal_pose means someone else drives."""
        if self._goal_echoes > 0:
            self._goal_echoes -= 1
            return
        self._stopped_goal = None
        nav = self._active()
        if nav is not None and self._goal.sent:
            self._finish(self._goal, nav.preempt(self._now(), 'a goal_pose from another node'))

    def plan_callback(self, msg):
        """The planner's answer (or a replan); our own stop comes back here too."""
        points = self._points(msg, 'plan')
        if points is None:
            return
        nav = self._active()
        if nav is not None and self._goal.sent:
            nav.on_plan(points, self._now())
        elif nav is None and self._stopped_goal is not None and ends_near(
                points, self._stopped_goal, self.params['plan_match_distance']):
            # The planner still holds a goal we stopped and replanned it (a new map?).
            self._stop_robot(self._stopped_goal, 'a replan of a stopped goal')

    def route_callback(self, msg):
        """The decision layer's route: distance_remaining follows it; it answers a stop."""
        points = self._points(msg, 'route')
        if points is None:
            return
        nav = self._active()
        if self._stop_pending:
            if len(points) == 0:
                self._stop_pending = False
                if nav is not None:
                    nav.stop_heard(self._now())
            else:
                # decision_node was busy with the goal when the stop came: this route is
                # for the stopped goal; stop the controller again until it has caught up.
                self._publish_empty_route()
            return
        if nav is not None:
            nav.on_route(points, self._now())

    def _points(self, msg, topic: str):
        """The points of a checked Path on ``topic``; None if dropped or our own stop."""
        error = check_path(msg, self.params['frame_id'])
        if error:
            self._drops.drop(topic, error)
            return None
        points = msg_to_points(msg)
        if len(points) == 0 and self._echoes[topic] > 0:
            self._echoes[topic] -= 1
            return None
        return points

    def odom_callback(self, msg):
        """Velocity of the robot; with it, its map-frame pose (MapPose, never odom's own)."""
        error = self.localization.odometry(msg)
        if error:
            self._drops.drop('odom', f'{error}; keeping the last good pose')
            return
        now = self._now()
        pose = self.localization.pose()
        if pose is not None:
            msg_pose = Pose()
            msg_pose.position.x, msg_pose.position.y = float(pose.x), float(pose.y)
            msg_pose.orientation = yaw_to_quaternion(pose.yaw)
            self._pose_msg = (Time(nanoseconds=int(round(pose.stamp * 1e9))).to_msg(), msg_pose)
        nav = self._active()
        if nav is None:
            return
        if pose is not None:
            nav.on_pose(pose[:2], now)
        nav.on_velocity(msg.twist.twist.linear.x, msg.twist.twist.angular.z, now)

    def cmd_vel_callback(self, msg):
        """The controller's commands: its back-offs are the recoveries counted."""
        if check_twist(msg):
            return
        nav = self._active()
        if nav is not None:
            nav.on_command(msg.linear.x, self._now())

    def collisions_callback(self, msg):
        """sim_node's contact count (only in simulation)."""
        self._collisions = int(msg.data)
        nav = self._active()
        if nav is not None:
            nav.on_collisions(self._collisions, self._now())

    def rosout_callback(self, msg):
        """planner_node's error lines: the reason of a rejected goal."""
        nav = self._active()
        if nav is not None and msg.name == self.planner_logger and msg.level >= Log.ERROR:
            nav.on_planner_error(msg.msg, self._now())

    # ------------------------------------------------------------------ outputs
    def _send_goal(self, goal: _Goal):
        """Publish the goal once the planner listens and our last stop has come back."""
        if (self._clearing is not None and not self._clearing.done()
                and time.monotonic() - self._stop_time < CLEAR_WAIT):
            return  # the planner's worker is busy: it would plan this goal no sooner
        if self._echoes['plan'] and time.monotonic() - self._stop_time < ECHO_WAIT:
            return
        if self.goal_pub.get_subscription_count() == 0:
            return  # discovery; the planning timeout covers a planner that never comes
        # The stops are done with: a node started later must not take one for news.
        for pub in self._used_stop_pubs:
            self.destroy_lifecycle_publisher(pub)
        self._used_stop_pubs, self._echoes['plan'] = [], 0
        self._stop_pending = False
        msg = PoseStamped()
        msg.header.frame_id = self.params['frame_id']
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.pose = goal.request.pose
        self._goal_echoes += 1
        self.goal_pub.publish(msg)
        goal.sent, goal.sent_at = True, time.monotonic()

    def _stop_robot(self, goal_xy, why: str):
        """Empty the plan: decision_node empties the route; an empty route stops the controller.

        planner_node's clear_goal publishes the empty plan (and forgets the goal); without
        that service, this node publishes it.
        """
        self._echoes['plan'] += 1
        self._stop_time = time.monotonic()
        via_planner = self._clear_client.service_is_ready()
        if via_planner:
            self._clearing = self._clear_client.call_async(Trigger.Request())
            # The empty plan went out before the answer: its echo is due from now.
            self._clearing.add_done_callback(lambda _: setattr(self, '_stop_time',
                                                               time.monotonic()))
        else:
            self._stop_pub.publish(self._empty_path())
        # The controller stops on an empty route at once; the empty plan above (heard by
        # decision_node, whose worker may be busy) keeps a route for this goal from coming.
        self._publish_empty_route()
        self._stop_pending = True
        # A publisher created now is heard only after discovery (a second or more under
        # load): the next stop goes out on one made now, the used one keeps this stop.
        if not via_planner:
            self._used_stop_pubs.append(self._stop_pub)
            self._stop_pub = self.create_lifecycle_publisher(Path, 'plan', LATCHED)
        # route is latched too (a controller matched late gets the route in force): the
        # used publisher keeps this stop until the next goal goes out.
        self._used_stop_pubs.append(self._route_stop_pub)
        self._route_stop_pub = self.create_lifecycle_publisher(Path, 'route', LATCHED)
        self._stopped_goal = tuple(goal_xy)
        plan = 'asked of planner_node (clear_goal)' if via_planner else 'published'
        self.get_logger().info(f'stopping the robot ({why}): empty route published, empty '
                               f'plan {plan}')

    def _empty_path(self) -> Path:
        msg = Path()
        msg.header.frame_id = self.params['frame_id']
        msg.header.stamp = self.get_clock().now().to_msg()
        return msg

    def _publish_empty_route(self):
        self._echoes['route'] += 1
        self._route_stop_pub.publish(self._empty_path())

    def _finish(self, goal: _Goal, outcome):
        """Stop the robot if the outcome needs it; hand the outcome to the execute task."""
        if outcome.stop:
            self._stop_robot(goal.nav.goal, outcome.error_msg)
        text = f'navigate_to_pose {outcome.status}' + (
            f' (code {outcome.error_code}): {outcome.error_msg}' if outcome.error_msg else '')
        if outcome.status == SUCCEEDED:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)
        if not goal.done.done():
            goal.done.set_result(outcome)

    def _publish_feedback(self, goal: _Goal):
        progress = goal.nav.progress(self._now())
        feedback = NavigateToPose.Feedback()
        feedback.current_pose.header.frame_id = self.params['frame_id']
        if self._pose_msg is not None:
            feedback.current_pose.header.stamp, feedback.current_pose.pose = self._pose_msg
        feedback.navigation_time = _duration(progress.navigation_time)
        feedback.estimated_time_remaining = _duration(progress.estimated_time_remaining)
        feedback.number_of_recoveries = min(progress.number_of_recoveries, 2**15 - 1)
        feedback.distance_remaining = float(progress.distance_remaining)
        goal.handle.publish_feedback(feedback)


def _xy(msg: PoseStamped):
    return (msg.pose.position.x, msg.pose.position.y)


def _duration(seconds: float):
    """builtin_interfaces/Duration of ``seconds`` [s] (clamped to [0, 1e9])."""
    seconds = min(max(seconds, 0.0), 1e9) if math.isfinite(seconds) else 1e9
    return Duration(nanoseconds=int(seconds * 1e9)).to_msg()


def main(args=None):
    """Run navigator_node until interrupted."""
    spin_node(NavigatorNode, args)


if __name__ == '__main__':
    main()
