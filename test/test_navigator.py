"""navigate_to_pose: the core's goal logic, and the action served by the whole stack.

The unit tests feed :class:`mdp_planner.core.navigation.Navigation` by hand. The stack
tests start the ``stack`` bringup (``--serve``, sim time, tb3_sandbox) in a subprocess and
drive it with :class:`NavigateClient`, a nav2_simple_commander-style client: send a goal,
poll its feedback, read its result, cancel.
"""

import math
import os
import signal
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from conftest import spin_until

from mdp_planner.core import navigation as nv
from mdp_planner.core.navigation import Navigation, NavigatorSettings, planner_error_code

# ---------------------------------------------------------------------------- core

FAST = NavigatorSettings(progress_timeout=5.0, reason_wait=1.0, stop_timeout=3.0)
LINE = np.array([[0.0, 0.0], [4.0, 0.0]])


def driving(settings=FAST, collisions=0):
    nav = Navigation((4.0, 0.0), 0.0, settings, collisions)
    nav.on_pose((0.0, 0.0), 0.0)
    nav.on_velocity(0.0, 0.0, 0.0)
    nav.on_plan(LINE, 0.1)
    return nav


def drive_along(nav, t0, t1, speed=0.2, y=0.0, dt=0.1):
    """Move the robot along x at ``speed`` [m/s] from time t0 to t1 [s]; return x."""
    for t in np.arange(t0, t1, dt):
        x = speed * t
        nav.on_pose((x, y), t)
        nav.on_velocity(speed, 0.0, t)
        assert nav.update(t) is None
    return x


def test_error_codes_are_nav2s():
    from nav2_msgs.action import ComputePathToPose
    r = ComputePathToPose.Result
    assert (nv.PLANNER_UNKNOWN, nv.TF_ERROR, nv.START_OUTSIDE_MAP, nv.GOAL_OUTSIDE_MAP,
            nv.START_OCCUPIED, nv.GOAL_OCCUPIED, nv.PLANNER_TIMEOUT, nv.NO_VALID_PATH) == (
        r.UNKNOWN, r.TF_ERROR, r.START_OUTSIDE_MAP, r.GOAL_OUTSIDE_MAP, r.START_OCCUPIED,
        r.GOAL_OCCUPIED, r.TIMEOUT, r.NO_VALID_PATH)
    # FollowPath (Jazzy) is not built here: its numbers, from nav2_msgs/action/FollowPath.
    assert (nv.FAILED_TO_MAKE_PROGRESS, nv.NO_VALID_CONTROL) == (105, 106)


@pytest.mark.parametrize('line, code', [
    ('no plan from (-2.000, -0.500) to (50.000, 50.000): goal (50.000, 50.000) is outside '
     'the map (bounds (-10.0, -10.0, 9.2, 9.2))', nv.GOAL_OUTSIDE_MAP),
    ('no plan from (0.000, 0.000) to (1.000, 1.000): goal (1.000, 1.000) is in an obstacle '
     '(inflated by 0.2 m) and no free cell is within goal_tolerance 0.25 m', nv.GOAL_OCCUPIED),
    ('no plan from (0.000, 0.000) to (1.000, 1.000): start (0.000, 0.000) is in an obstacle',
     nv.START_OCCUPIED),
    ('no plan from (9.000, 9.000) to (1.000, 1.000): start (9.000, 9.000) is outside the map',
     nv.START_OUTSIDE_MAP),
    ('no plan from (0.000, 0.000) to (3.000, 0.000): no path on the roadmap',
     nv.NO_VALID_PATH),
    ('', nv.PLANNER_UNKNOWN),
])
def test_planner_reasons_map_to_compute_path_codes(line, code):
    assert planner_error_code(line) == code


def test_success_needs_rest_within_tolerance_of_the_plan_end():
    nav = driving()
    assert nav.state == 'driving'
    x = drive_along(nav, 0.1, 19.0)            # 0.2 m/s for ~19 s: x ~ 3.78 m, moving
    assert 3.7 < x < 3.9 and nav.update(19.0) is None
    nav.on_velocity(0.0, 0.0, 19.1)            # stopped 0.2 m short: within 0.25 m
    assert nav.update(19.2) is None            # at rest for less than REST_SETTLE
    assert nav.update(19.11 + nv.REST_SETTLE).status == nv.SUCCEEDED


def test_feedback_distance_follows_the_route_and_eta_the_recent_speed():
    nav = driving()
    p0 = nav.progress(0.1)
    assert p0.distance_remaining == pytest.approx(4.0)
    assert p0.estimated_time_remaining == pytest.approx(4.0 / FAST.nominal_speed)
    drive_along(nav, 0.1, 10.0, speed=0.1)     # 0.1 m/s: ~1 m done
    p = nav.progress(10.0)
    assert p.distance_remaining == pytest.approx(4.0 - 0.99, abs=0.02)
    assert p.estimated_time_remaining == pytest.approx(p.distance_remaining / 0.1, rel=0.05)
    assert p.navigation_time == pytest.approx(10.0)
    # A reroute: distance_remaining is now along the new route.
    nav.on_route([[0.99, 0.0], [0.99, 1.0], [4.0, 1.0], [4.0, 0.0]], 10.0)
    assert nav.progress(10.0).distance_remaining == pytest.approx(5.01, abs=0.02)


def test_no_progress_aborts_and_stops_after_progress_timeout():
    nav = driving()
    drive_along(nav, 0.1, 2.0)                 # 0.4 m: less than progress_radius
    for t in np.arange(2.0, 5.0, 0.1):
        nav.on_pose((0.38, 0.0), t)
        assert nav.update(t) is None
    out = nav.update(5.2)
    assert (out.status, out.error_code, out.stop) == (nv.ABORTED, nv.FAILED_TO_MAKE_PROGRESS,
                                                      True)
    assert 'no progress' in out.error_msg


def test_moving_resets_the_progress_clock():
    nav = driving()
    x = drive_along(nav, 0.1, 12.0)            # 12 s > progress_timeout, but moving
    assert x > 2.0 and nav.active


def test_back_offs_are_recoveries_and_a_stall_with_them_is_blocked():
    nav = driving()
    for t, v in [(1.0, 0.2), (1.1, -0.05), (1.2, -0.05), (1.3, 0.2), (1.4, -0.05), (1.5, 0.0)]:
        nav.on_command(v, t)
    assert nav.recoveries == 2 and nav.progress(1.5).number_of_recoveries == 2
    out = nav.update(5.2)
    assert (out.status, out.error_code) == (nv.ABORTED, nv.NO_VALID_CONTROL)
    assert out.stop and 'blocked' in out.error_msg and '2 time(s)' in out.error_msg


def test_a_new_contact_aborts_blocked_unless_disabled():
    nav = driving(collisions=3)
    nav.on_collisions(3, 1.0)
    assert nav.update(1.0) is None
    nav.on_collisions(4, 1.1)
    out = nav.update(1.1)
    assert (out.status, out.error_code, out.stop) == (nv.ABORTED, nv.NO_VALID_CONTROL, True)
    lenient = driving(NavigatorSettings(abort_on_collision=False), collisions=None)
    lenient.on_collisions(7, 1.0)              # the first count is the base
    lenient.on_collisions(9, 1.1)
    assert lenient.update(1.1) is None


def test_empty_plan_waits_for_the_planners_reason():
    nav = Navigation((50.0, 50.0), 0.0, FAST)
    nav.on_plan([], 0.1)
    assert nav.update(0.5) is None             # the reason may still come
    nav.on_planner_error('preparing the map failed: boom', 0.6)  # not an answer to a goal
    assert nav.update(0.7) is None
    nav.on_planner_error('no plan from (-2.000, -0.500) to (50.000, 50.000): goal (50.000, '
                         '50.000) is outside the map; publishing an empty plan', 0.8)
    out = nav.update(0.8)
    assert (out.status, out.error_code) == (nv.ABORTED, nv.GOAL_OUTSIDE_MAP)
    assert out.error_msg.endswith('is outside the map') and not out.stop
    silent = Navigation((50.0, 50.0), 0.0, FAST)
    silent.on_plan([], 0.1)
    out = silent.update(0.1 + FAST.reason_wait)
    assert (out.status, out.error_code) == (nv.ABORTED, nv.PLANNER_UNKNOWN)
    assert 'no reason' in out.error_msg


def test_no_plan_in_time_is_a_planner_timeout_and_stale_plans_are_not_answers():
    nav = Navigation((4.0, 0.0), 0.0, FAST)
    nav.on_plan([[0.0, 0.0], [9.0, 9.0]], 1.0)   # a replan of some older goal
    assert nav.state == 'planning' and nav.update(4.0) is None
    out = nav.update(5.1)
    assert (out.status, out.error_code) == (nv.ABORTED, nv.PLANNER_TIMEOUT)


def test_a_plan_to_another_goal_while_driving_aborts():
    nav = driving()
    nav.on_plan([[0.0, 0.0], [-3.0, 2.0]], 1.0)
    out = nav.update(1.0)
    assert out.status == nv.ABORTED and 'another goal' in out.error_msg and not out.stop


def test_cancel_ends_canceled_once_at_rest_after_it():
    nav = driving()
    drive_along(nav, 0.1, 2.0)
    nav.cancel(2.0)
    assert nav.update(2.1) is None             # still moving
    nav.on_velocity(0.0, 0.0, 2.1)
    assert nav.update(2.5) is None             # at rest, but the route may still come back
    nav.stop_heard(2.6)
    assert nav.update(2.7) is None
    assert nav.update(2.61 + nv.REST_SETTLE).status == nv.CANCELED
    stuck = driving()
    drive_along(stuck, 0.1, 2.0)
    stuck.cancel(2.0)
    out = stuck.update(2.0 + FAST.stop_timeout)
    assert out.status == nv.CANCELED and 'not at rest' in out.error_msg


def test_preempt_and_invalid_goals():
    nav = driving()
    assert nav.preempt(1.0).status == nv.ABORTED and not nav.active
    assert nav.update(2.0).error_msg == 'preempted by a newer goal'
    assert nv.invalid_goal('frame "odom" is not "map"').error_code == nv.TF_ERROR
    assert nv.invalid_goal('position is not finite').error_code == nv.PLANNER_UNKNOWN


# ---------------------------------------------------------------------------- the stack

class NavigateClient:
    """The driving part of nav2_simple_commander's BasicNavigator, over rclpy.

    ``go_to_pose`` sends a goal (True when accepted), ``is_task_complete`` spins and says
    whether the result is in, ``get_feedback`` is the latest feedback, ``cancel_task``
    cancels, ``get_result`` is ``(GoalStatus, Result)``. Every feedback message and every
    ``odom`` / ``amcl_pose`` (the map-frame pose) / ``cmd_vel`` message is kept for the checks.
    """

    def __init__(self, executor, namespace=''):
        import rclpy
        from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
        from nav2_msgs.action import NavigateToPose
        from nav_msgs.msg import Odometry
        from rclpy.action import ActionClient

        from mdp_planner.nodes.qos import LATCHED, RELIABLE
        self.executor = executor
        self.node = rclpy.create_node(f'navigate_client_{uuid.uuid4().hex[:8]}',
                                      namespace=namespace)
        executor.add_node(self.node)
        self.action = NavigateToPose
        self.client = ActionClient(self.node, NavigateToPose, 'navigate_to_pose')
        self.odom, self.cmds, self.poses = [], [], []
        self.node.create_subscription(Odometry, 'odom', self.odom.append, RELIABLE)
        self.node.create_subscription(PoseWithCovarianceStamped, 'amcl_pose', self.poses.append,
                                      LATCHED)
        self.node.create_subscription(Twist, 'cmd_vel', self.cmds.append, RELIABLE)
        self.feedback = []
        self._handle = self._result = None

    def spin(self, predicate, timeout):
        """Spin until ``predicate()`` or ``timeout`` [s wall]; return its value."""
        return spin_until(self.executor, predicate, timeout)

    def go_to_pose(self, x, y, yaw=0.0, frame='map', timeout=20.0) -> bool:
        """Send a goal at (x, y, yaw) [m, m, rad] in ``frame``; True when accepted."""
        from mdp_planner.nodes.conversions import yaw_to_quaternion
        goal = self.action.Goal()
        goal.pose.header.frame_id = frame
        goal.pose.pose.position.x, goal.pose.pose.position.y = float(x), float(y)
        goal.pose.pose.orientation = yaw_to_quaternion(yaw)
        self.feedback = []
        sent = self.client.send_goal_async(
            goal, feedback_callback=lambda m: self.feedback.append(m.feedback))
        assert self.spin(sent.done, timeout), 'no answer to the goal'
        self._handle = sent.result()
        self._result = self._handle.get_result_async() if self._handle.accepted else None
        return self._handle.accepted

    def is_task_complete(self) -> bool:
        """Spin a little; True once the current goal has its result."""
        self.executor.spin_once(timeout_sec=0.05)
        return self._result is None or self._result.done()

    def get_feedback(self):
        """The latest feedback of the current goal (None before the first)."""
        return self.feedback[-1] if self.feedback else None

    def cancel_task(self, timeout=10.0):
        """Ask to cancel the current goal; True when the server accepted."""
        future = self._handle.cancel_goal_async()
        assert self.spin(future.done, timeout), 'no answer to the cancel'
        return len(future.result().goals_canceling) > 0

    def get_result(self):
        """``(status, result)`` of the current goal once complete."""
        answer = self._result.result()
        return answer.status, answer.result

    def wait_result(self, timeout):
        """Spin until the current goal completes; its ``(status, result)``."""
        assert self.spin(lambda: self._result.done(), timeout), 'no result in time'
        return self.get_result()


@pytest.fixture(scope='module')
def stack(ros, tmp_path_factory):
    """The whole stack (one process, --serve) on tb3_sandbox, and a client beside it."""
    from rclpy.executors import SingleThreadedExecutor
    logs = tmp_path_factory.mktemp('navigator_stack')
    proc = subprocess.Popen(
        [sys.executable, '-m', 'mdp_planner.bringup', '--serve', '--quiet', '--timeout',
         '600', '--log-dir', str(logs)], stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT, start_new_session=True)
    executor = SingleThreadedExecutor()
    client = NavigateClient(executor)
    try:
        assert client.client.wait_for_server(timeout_sec=60.0), 'navigate_to_pose not served'
        # The first goal waits for nothing: map, roadmap and odometry are in.
        assert client.spin(lambda: client.odom and client.poses, 60.0), 'no odometry'
        yield client
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        client.node.destroy_node()
        executor.shutdown()


def robot_xy(client):
    """The robot's map-frame (x, y) [m]: the latest amcl_pose (odom is in the odom frame)."""
    p = client.poses[-1].pose.pose.position
    return p.x, p.y


@pytest.mark.parametrize('x, y, frame, code, words', [
    (1.0, 1.0, 'odom', nv.TF_ERROR, 'frame'),
    (math.nan, 0.0, 'map', nv.PLANNER_UNKNOWN, 'finite'),
    (50.0, 50.0, 'map', nv.GOAL_OUTSIDE_MAP, 'outside the map'),
    (0.0, 0.0, 'map', nv.GOAL_OCCUPIED, 'in an obstacle'),   # the middle pillar
])
def test_bad_goals_abort_with_nav2_codes_and_the_reason(stack, x, y, frame, code, words):
    from action_msgs.msg import GoalStatus
    assert stack.go_to_pose(x, y, frame=frame)
    status, result = stack.wait_result(20.0)
    assert status == GoalStatus.STATUS_ABORTED
    assert result.error_code == code and words in result.error_msg, result


def test_goal_succeeds_with_feedback_on_the_way(stack):
    from action_msgs.msg import GoalStatus
    goal = (1.9, 0.5)
    assert stack.go_to_pose(*goal)
    deadline = time.monotonic() + 150.0           # polled as nav2_simple_commander users do
    while not stack.is_task_complete() and time.monotonic() < deadline:
        pass
    assert stack.is_task_complete(), 'no result in time'
    status, result = stack.get_result()
    assert status == GoalStatus.STATUS_SUCCEEDED, result
    assert result.error_code == 0
    fb = stack.feedback
    assert len(fb) >= 5, len(fb)
    dist = [f.distance_remaining for f in fb]
    assert dist[0] > 2.0 and dist[-1] < 0.5 and dist[0] - dist[-1] > 2.0, dist
    times = [f.navigation_time.sec + 1e-9 * f.navigation_time.nanosec for f in fb]
    assert all(b >= a for a, b in zip(times, times[1:])) and times[-1] > 5.0
    assert fb[len(fb) // 2].estimated_time_remaining.sec > 0
    assert fb[-1].current_pose.header.frame_id == 'map'
    assert math.dist(robot_xy(stack), goal) <= 0.25


def farthest(client, points):
    return max(points, key=lambda p: math.dist(p, robot_xy(client)))


def test_a_new_goal_preempts_and_cancel_stops_the_robot(stack):
    from action_msgs.msg import GoalStatus
    assert stack.go_to_pose(*farthest(stack, [(-2.0, -0.5), (1.9, 0.5)]))
    first = stack._result
    assert stack.spin(lambda: stack.feedback and stack.feedback[0].distance_remaining
                      - stack.feedback[-1].distance_remaining > 0.3, 60.0), 'not moving'
    second = farthest(stack, [(-1.9, 0.5), (1.9, -0.5)])
    assert stack.go_to_pose(*second)              # preempts the first goal
    assert stack.spin(first.done, 10.0)
    old = first.result()
    assert old.status == GoalStatus.STATUS_ABORTED and 'preempted' in old.result.error_msg
    assert stack.spin(lambda: len(stack.feedback) >= 2 and abs(
        stack.odom[-1].twist.twist.linear.x) > 0.1, 60.0), 'the new goal does not drive'
    assert stack.cancel_task()
    status, result = stack.wait_result(10.0)
    assert status == GoalStatus.STATUS_CANCELED, result
    twist = stack.odom[-1].twist.twist
    assert abs(twist.linear.x) < 0.02 and abs(twist.angular.z) < 0.02
    assert stack.cmds and stack.cmds[-1].linear.x == 0.0 and stack.cmds[-1].angular.z == 0.0
    here = robot_xy(stack)
    n = len(stack.odom)
    stack.spin(lambda: False, 1.5)                # the robot stays put
    assert len(stack.odom) > n and math.dist(robot_xy(stack), here) < 0.02
    assert math.dist(here, second) > 0.3          # stopped on the way, not at the goal


def test_without_nav2_msgs_the_node_says_why_and_idles():
    code = ('import sys; sys.modules["nav2_msgs"] = None\n'
            'import rclpy; rclpy.init()\n'
            'from mdp_planner.nodes.navigator_node import NavigatorNode\n'
            'node = NavigatorNode(); assert node.server is None\n'
            'rclpy.spin_once(node, timeout_sec=0.1); node.destroy_node(); print("idle ok")\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and 'idle ok' in out.stdout, out.stdout + out.stderr
    assert 'nav2_msgs cannot be imported' in out.stderr and 'not served' in out.stderr


def test_a_goal_the_planner_missed_is_sent_once_more(executor):
    """A goal lost in discovery (the planner drops the first) is sent again after 5 s."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path

    from mdp_planner.nodes.conversions import path_to_msg
    from mdp_planner.nodes.navigator_node import GOAL_RESEND, NavigatorNode
    from mdp_planner.nodes.qos import LATCHED, RELIABLE
    # A namespace of its own: the module's stack (its navigator, its odometry) still runs.
    ns = 'resend_test'
    navigator = NavigatorNode(namespace=ns)
    executor.add_node(navigator)
    planner = rclpy.create_node('planner_node', namespace=ns)
    executor.add_node(planner)
    plan_pub = planner.create_publisher(Path, 'plan', LATCHED)
    goals = []

    def on_goal(msg):
        goals.append(time.monotonic())
        if len(goals) == 2:  # the first is "lost"; the second gets its plan
            end = (msg.pose.position.x, msg.pose.position.y)
            plan_pub.publish(path_to_msg(np.array([(0.0, 0.0), end]), 'map',
                                         planner.get_clock().now().to_msg()))
    planner.create_subscription(PoseStamped, 'goal_pose', on_goal, RELIABLE)
    client = NavigateClient(executor, namespace=ns)
    assert client.client.wait_for_server(timeout_sec=20.0)
    assert client.go_to_pose(1.0, 0.0)
    assert client.spin(lambda: len(goals) == 2, GOAL_RESEND + 15.0)
    assert goals[1] - goals[0] > GOAL_RESEND - 1.0   # not at once: after the wait
    assert client.spin(lambda: navigator._goal.nav.state == 'driving', 5.0)
    client.spin(lambda: False, GOAL_RESEND + 1.0)
    assert len(goals) == 2  # once more, not every 5 s
    client.node.destroy_node()
