"""planner_node on request: compute_path_to_pose (Nav2's action) and ~/clear_goal.

Each test drives a real planner_node from an independent client node (the Harness of
test_planner_node) and checks the answers against the map, never the planner's code.
"""

import math
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from action_msgs.msg import GoalStatus
from geometry_msgs.msg import PoseStamped
from rclpy.action import ActionClient
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from conftest import MAPS, spin_until
import test_planner_node
from test_planner_node import RADIUS, Harness, check_plan, ends_at, is_empty, room_map
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.roadmap import build_prm
from mdp_planner.nodes.conversions import msg_to_points

try:
    from nav2_msgs.action import ComputePathToPose
except ImportError as exc:  # say how to get it rather than a bare ImportError
    raise ImportError(f'{exc}: the set-up builds nav2_msgs; run `.venv/bin/python '
                      'mdp_planner/tools/build_interfaces.py` and read its error') from exc

CODES = ComputePathToPose.Result
room = test_planner_node.room  # the fixture: the room map, the robot at (1, 1)


class Planner:
    """An action client and a clear_goal client beside a Harness's planner_node."""

    def __init__(self, h):
        self.h = h
        self.action = ActionClient(h.io, ComputePathToPose, 'compute_path_to_pose')
        self.clear = h.io.create_client(Trigger, 'planner_node/clear_goal')
        assert spin_until(h.executor, self.action.server_is_ready)

    def send(self, goal, start=None, planner_id=''):
        """Send a goal (``start`` None: use_start false); the accepted goal handle."""
        msg = ComputePathToPose.Goal(goal=goal, start=start or PoseStamped(),
                                     use_start=start is not None, planner_id=planner_id)
        sent = self.action.send_goal_async(msg)
        assert spin_until(self.h.executor, sent.done), 'no answer to the goal'
        handle = sent.result()
        assert handle.accepted
        return handle

    def result(self, handle, timeout=20.0):
        """``(status, result)`` of a sent goal."""
        future = handle.get_result_async()
        assert spin_until(self.h.executor, future.done, timeout=timeout), 'no result'
        return future.result().status, future.result().result

    def plan(self, goal, start=None, planner_id=''):
        return self.result(self.send(goal, start, planner_id))

    def clear_goal(self):
        assert spin_until(self.h.executor, self.clear.service_is_ready)
        future = self.clear.call_async(Trigger.Request())
        assert spin_until(self.h.executor, future.done), 'no answer to clear_goal'
        return future.result()


def seconds(duration):
    return duration.sec + 1e-9 * duration.nanosec


def set_param(node, name, value):
    assert node.set_parameters([Parameter(name, value=value)])[0].successful


@pytest.fixture(scope='module')
def depot():
    grid = OccupancyGrid.from_yaml(str(MAPS / 'depot.yaml'))
    roadmap = build_prm(grid, 3000, k=10, robot_radius=RADIUS, seed=0)
    labels = roadmap.components()
    ids = np.flatnonzero(labels == np.bincount(labels).argmax())
    # Start, robot and goal: three nodes of the largest component, moved off the nodes.
    points = roadmap.nodes[[ids[0], ids[len(ids) // 2], ids[-1]]] + [[0.01], [0.01], [-0.01]]
    return grid, roadmap, grid.inflate(RADIUS), points


def test_compute_path_to_pose_on_depot_plans_and_names_each_failure(ros, executor, depot):
    grid, roadmap, inflated, (start, robot, goal) = depot
    assert inflated.is_free(np.stack([start, robot, goal])).all()
    h = Harness(ros, executor)
    h.publish_world(grid, roadmap)
    h.set_odom(*robot)
    client = Planner(h)
    seen = len(h.plans)
    status, result = client.plan(h.pose(*goal, 0.7), h.pose(*start))
    assert status == GoalStatus.STATUS_SUCCEEDED, result
    assert result.error_code == CODES.NONE and result.error_msg == ''
    check_plan(result.path, inflated, start, goal, 0.7)
    assert 0.0 < seconds(result.planning_time) < 5.0
    # use_start false: from the robot's map-frame pose; Nav2's BT id is answered too.
    status, result = client.plan(h.pose(*goal), planner_id='GridBased')
    assert status == GoalStatus.STATUS_SUCCEEDED, result
    check_plan(result.path, inflated, robot, goal, 0.0)
    # Failures: aborted, an empty path, Nav2's code and the reason in words.
    failures = [
        (h.pose(100.0, 5.0), h.pose(*start), '', CODES.GOAL_OUTSIDE_MAP, 'outside the map'),
        (h.pose(*goal), h.pose(-5.0, 5.0), '', CODES.START_OUTSIDE_MAP, 'start'),
        (h.pose(*goal, frame='odom'), None, '', CODES.TF_ERROR, 'frame'),
        (h.pose(math.nan, 1.0), None, '', CODES.UNKNOWN, 'non-finite'),
        (h.pose(*goal), None, 'SmacPlanner', CODES.INVALID_PLANNER, 'planner_ids'),
    ]
    for g, s, planner_id, code, words in failures:
        status, result = client.plan(g, s, planner_id)
        assert status == GoalStatus.STATUS_ABORTED, (code, result)
        assert result.error_code == code and words in result.error_msg, (code, result)
        assert len(result.path.poses) == 0
    # The action never publishes on `plan` (that is goal_pose's answer).
    assert h.quiet_for(0.3) and len(h.plans) == seen


def test_compute_path_to_pose_occupied_ends_and_a_sealed_goal(room):
    h, inflated = room
    client = Planner(h)
    wall = h.pose(3.02, 1.0)                  # in the wall, beyond goal_tolerance 0.1 m
    closet = h.pose(5.5, 3.5)                 # free, but the closet is sealed
    assert not inflated.is_free([[3.02, 1.0]])[0] and inflated.is_free([[5.5, 3.5]])[0]
    for goal, start, code, words in [
            (wall, h.pose(1.0, 1.0), CODES.GOAL_OCCUPIED, 'goal (3.020, 1.000) is in an'),
            (h.pose(1.0, 1.0), wall, CODES.START_OCCUPIED, 'start (3.020, 1.000) is in an'),
            (closet, None, CODES.NO_VALID_PATH, 'unreachable')]:
        status, result = client.plan(goal, start)
        assert status == GoalStatus.STATUS_ABORTED, (code, result)
        assert result.error_code == code and words in result.error_msg, (code, result)
        assert len(result.path.poses) == 0
    status, result = client.plan(h.pose(4.5, 1.0))
    assert status == GoalStatus.STATUS_SUCCEEDED
    check_plan(result.path, inflated, (1.0, 1.0), (4.5, 1.0), 0.0)


def test_a_plan_from_the_robot_pose_waits_for_the_map_and_the_pose(ros, executor):
    # A client asking as soon as the planner is up (another process's map and odometry not
    # matched yet) gets a plan from the robot's pose, not from the start parameter.
    grid = room_map()
    h = Harness(ros, executor, start=[4.5, 3.0, 0.0], map_wait=30.0)
    client = Planner(h)
    handle = client.send(h.pose(4.5, 1.0))
    future = handle.get_result_async()
    assert not spin_until(executor, future.done, timeout=0.3), 'planned before the map'
    h.publish_world(grid)
    h.set_odom(1.0, 1.0)
    assert spin_until(executor, future.done, timeout=10.0)
    assert future.result().status == GoalStatus.STATUS_SUCCEEDED, future.result().result
    check_plan(future.result().result.path, grid.inflate(RADIUS), (1.0, 1.0), (4.5, 1.0),
               0.0)


def test_compute_path_to_pose_timeout_and_cancel(room):
    h, inflated = room
    client = Planner(h)
    real, started, finished = h.planner.planner.plan, [], []

    def slow_plan(start, goal, *args, **kwargs):   # every plan now takes 2 s
        started.append(tuple(np.round(goal, 3)))
        time.sleep(2.0)
        try:
            return real(start, goal, *args, **kwargs)
        finally:
            finished.append(goal)
    h.planner.planner.plan = slow_plan
    # planning_timeout: TIMEOUT when the plan is not there in time, answered at once.
    set_param(h.planner, 'planning_timeout', 0.3)
    status, result = client.plan(h.pose(4.5, 1.0))
    assert started and not finished           # answered while the plan was being made
    assert status == GoalStatus.STATUS_ABORTED
    assert result.error_code == CODES.TIMEOUT and 'planning_timeout 0.3' in result.error_msg
    assert len(result.path.poses) == 0
    # Cancel: a goal being planned and one still queued both end canceled at once, and
    # the queued one is never planned.
    set_param(h.planner, 'planning_timeout', 30.0)
    assert spin_until(h.executor, lambda: len(finished) == 1, timeout=3.0)
    busy, queued = client.send(h.pose(4.5, 1.2)), client.send(h.pose(4.5, 1.4))
    assert spin_until(h.executor, lambda: len(started) == 2, timeout=3.0)
    for handle in (queued, busy):
        cancel = handle.cancel_goal_async()
        assert spin_until(h.executor, cancel.done)
        assert len(cancel.result().goals_canceling) == 1
        status, result = client.result(handle, timeout=5.0)
        assert status == GoalStatus.STATUS_CANCELED
    assert len(finished) == 1                 # before the busy plan was done
    # The next goal is planned (after the busy plan): the queued one was skipped.
    status, result = client.plan(h.pose(4.5, 1.6))
    assert status == GoalStatus.STATUS_SUCCEEDED
    check_plan(result.path, inflated, (1.0, 1.0), (4.5, 1.6), 0.0)
    assert started == [(4.5, 1.0), (4.5, 1.2), (4.5, 1.6)], started


def test_clear_goal_drops_the_goal_and_nothing_replans_it(room):
    h, inflated = room
    client = Planner(h)
    h.send_goal(5.0, 1.0)
    h.wait_plan(ends_at(5.0, 1.0))
    seen = len(h.plans)
    answer = client.clear_goal()
    assert answer.success and 'goal (5.000, 1.000) dropped' in answer.message, answer
    assert spin_until(h.executor, lambda: len(h.plans) > seen)
    assert is_empty(h.plans[seen])
    # A new map (the door moved) and a parameter change replan nothing.
    count = h.planner.plans_published
    grid = room_map()
    grid.data[30:50, 60] = 100
    grid.data[55:75, 60] = 0
    h.publish_world(grid, build_prm(grid, 600, k=10, robot_radius=RADIUS, seed=1))
    set_param(h.planner, 'smoothing', 'none')
    assert h.quiet_for(1.0) and h.planner.plans_published == count
    assert len(h.plans) == seen + 1
    # Without a goal it still answers with an empty plan; the next goal plans as before.
    answer = client.clear_goal()
    assert answer.success and 'dropped' not in answer.message
    assert spin_until(h.executor, lambda: len(h.plans) > seen + 1)
    assert is_empty(h.plans[-1])
    h.send_goal(5.0, 1.0)
    msg = h.wait_plan(ends_at(5.0, 1.0))
    check_plan(msg, grid.inflate(RADIUS), (1.0, 1.0), (5.0, 1.0), 0.0)
    assert msg_to_points(msg)[:, 1].max() > 2.7   # through the moved door


def test_without_nav2_msgs_the_planner_says_why_and_serves_the_rest():
    code = textwrap.dedent('''
        import sys
        sys.modules["nav2_msgs"] = None
        import rclpy
        rclpy.init()
        from mdp_planner.nodes.planner_node import PlannerNode
        node = PlannerNode()
        assert node.compute_path_server is None
        names = {s.srv_name for s in node.services}
        assert {"get_plan", "~/clear_goal"} <= names, names
        rclpy.spin_once(node, timeout_sec=0.1)
        node.destroy_node()
        print("served ok")
        ''')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and 'served ok' in out.stdout, out.stdout + out.stderr
    assert 'nav2_msgs cannot be imported' in out.stderr and 'not served' in out.stderr
