"""One NavigateToPose goal followed the way Nav2's bt_navigator reports it.

navigator_node hands a :class:`Navigation` what the stack publishes (plans, routes, the
robot's map-frame pose and speed, cmd_vel, the simulator's contact count, the planner's
logged errors), with times [s] on one clock (the node clock: sim time in the stack). It
answers the feedback to publish (:class:`Progress`) and, once, the :class:`Outcome`.
Error codes are Nav2's numbers; test_navigator checks them against nav2_msgs.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass
from typing import Optional

import numpy as np

from mdp_planner.core import robot
from mdp_planner.core.polyline import as_points
from mdp_planner.core.pure_pursuit import PathTracker
from mdp_planner.core.settings import known_fields

# Jazzy's NavigateToPose result defines only NONE; bt_navigator answers with the error code
# of the server that failed: ComputePathToPose (2xx) or FollowPath (1xx).
NONE = 0
FAILED_TO_MAKE_PROGRESS = 105  # FollowPath
NO_VALID_CONTROL = 106         # FollowPath: here, the robot is blocked
PLANNER_UNKNOWN = 200          # ComputePathToPose ...
TF_ERROR = 202
START_OUTSIDE_MAP = 203
GOAL_OUTSIDE_MAP = 204
START_OCCUPIED = 205
GOAL_OCCUPIED = 206
PLANNER_TIMEOUT = 207
NO_VALID_PATH = 208

SUCCEEDED, ABORTED, CANCELED = 'succeeded', 'aborted', 'canceled'
REST_SETTLE = 0.2   # [s] at rest this long (after a cancel: since it) counts as resting
BACKOFF_SPEED = -1e-3  # [m/s] a command slower than this is the controller backing off
ANSWER_PREFIXES = ('no plan', 'planning failed')  # planner errors that answer a goal_pose

_PLANNER_CODES = (
    (re.compile(r'\bstart \(.*\) is outside the map'), START_OUTSIDE_MAP),
    (re.compile(r'\bgoal \(.*\) is outside the map'), GOAL_OUTSIDE_MAP),
    (re.compile(r'\bstart \(.*\) is in an obstacle'), START_OCCUPIED),
    (re.compile(r'\bgoal \(.*\) is in an obstacle'), GOAL_OCCUPIED),
    (re.compile(r'timeout|timed out'), PLANNER_TIMEOUT),
    (re.compile(r'not finite|no map'), PLANNER_UNKNOWN),
)


def planner_error_code(reason: str) -> int:
    """The ComputePathToPose error code of a planner_node error line ('' : unknown)."""
    for pattern, code in _PLANNER_CODES:
        if pattern.search(reason):
            return code
    return NO_VALID_PATH if reason.startswith(ANSWER_PREFIXES) else PLANNER_UNKNOWN


@dataclass(frozen=True)
class NavigatorSettings:
    """What counts as arrived, at rest and stuck (units in the comments)."""

    goal_tolerance: float = 0.25       # [m] at rest this close to the plan's end: succeeded
    stopped_speed: float = 0.02        # [m/s, rad/s] slower than this (both): at rest
    progress_radius: float = 0.5       # [m] moving this far from the last checkpoint ...
    progress_timeout: float = 30.0     # [s] ... must happen this often (also: wait for a plan)
    plan_match_distance: float = 0.5   # [m] a plan ending further from the goal is not for it
    reason_wait: float = 1.0           # [s] the planner's logged reason may lag its empty plan
    stop_timeout: float = 5.0          # [s] longest wait for a cancel's stop to take hold
    nominal_speed: float = robot.MAX_LINEAR_SPEED  # [m/s] ETA speed while the robot stands
    speed_window: float = 5.0          # [s] the ETA averages the recent speed over this
    abort_on_collision: bool = True    # a new contact (sim_node's collisions) aborts: blocked

    @classmethod
    def from_dict(cls, values: dict) -> 'NavigatorSettings':
        """Settings from a parameter dict (names not fields are ignored)."""
        return cls(**known_fields(cls, values))


@dataclass(frozen=True)
class Outcome:
    """How a goal ended: ``status`` (succeeded, aborted, canceled), Nav2 code and reason.

    ``stop``: the navigator must stop the robot itself (nothing else will).
    """

    status: str
    error_code: int = NONE
    error_msg: str = ''
    stop: bool = False


@dataclass(frozen=True)
class Progress:
    """NavigateToPose feedback: times [s], distance [m], recoveries so far."""

    navigation_time: float
    distance_remaining: float
    estimated_time_remaining: float
    number_of_recoveries: int


def invalid_goal(reason: str) -> Outcome:
    """The outcome of a goal refused before planning (wrong frame, not finite)."""
    code = TF_ERROR if 'frame' in reason else PLANNER_UNKNOWN
    return Outcome(ABORTED, code, f'invalid goal: {reason}')


def ends_near(points, xy, distance: float) -> bool:
    """True when the path ``points`` (N, 2) [m] ends within ``distance`` [m] of ``xy``."""
    pts = as_points(points)
    return len(pts) > 0 and math.hypot(*(pts[-1] - np.asarray(xy, dtype=float))) <= distance


class Navigation:
    """One goal at ``goal`` (x, y) [m, map frame], from time ``now`` [s].

    States: ``planning`` (waiting for the planner's answer), ``driving``, ``canceling``
    (a stop was sent; waiting for rest), ``done``. ``collisions`` is the contact count
    when the goal started (None: not known yet; the first count becomes the base).
    Recoveries are the controller's back-offs: each run of negative cmd_vel speeds is one.
    """

    def __init__(self, goal, now: float, settings: NavigatorSettings = NavigatorSettings(),
                 collisions: Optional[int] = None):
        self.goal = np.asarray(goal, dtype=np.float64).reshape(2)
        self.settings = settings
        self.start_time = now
        self.state = 'planning'
        self.outcome: Optional[Outcome] = None
        self.target = self.goal.copy()   # where the robot must rest: the plan's end
        self.pose = None                 # (x, y) [m]
        self.velocity = None             # (v [m/s], omega [rad/s])
        self.recoveries = 0
        self._backing_off = False
        self._collision_base = collisions
        self._tracker: Optional[PathTracker] = None
        self._trail = deque()            # (t, x, y) over the last speed_window
        self._checkpoint = (None, now, 0)  # (xy, time, recoveries then)
        self._rest_since = None
        self._rejected_at = None
        self._planner_reason = ''
        self._cancel_time = None
        self._stop_heard = None          # [s] when the stack answered our stop (empty route)

    @property
    def active(self) -> bool:
        """True until the goal has an outcome."""
        return self.outcome is None

    # ------------------------------------------------------------------ inputs
    @property
    def rejected(self) -> bool:
        """The planner answered the goal with an empty plan."""
        return self._rejected_at is not None

    def on_plan(self, points, now: float) -> None:
        """A ``plan`` (N, 2) [m]: empty answers the goal with a rejection, else the target."""
        if not self.active or self.state == 'canceling':
            return
        pts = as_points(points)
        if len(pts) == 0:
            if self.state == 'planning' and self._rejected_at is None:
                self._rejected_at = now
            elif self.state == 'driving':
                # A replan of this goal failed (new map, parameters): the route has stopped.
                self._rejected_at = now
        elif ends_near(pts, self.goal, self.settings.plan_match_distance):
            if self._rejected_at is None:
                self.target = pts[-1].copy()
                self._set_path(pts)
                if self.state == 'planning':
                    self.state = 'driving'
                    self._checkpoint = (self.pose, now, self.recoveries)
        elif self.state == 'driving':
            self._finish(Outcome(ABORTED, NONE, 'the planner now plans to another goal (a '
                                 'goal_pose from another node?)'))

    def on_route(self, points, now: float) -> None:
        """A ``route`` (N, 2) [m] from the decision layer: what distance_remaining follows."""
        pts = as_points(points)
        if self.active and self.state == 'driving' and len(pts):
            self._set_path(pts)

    def on_planner_error(self, text: str, now: float) -> None:
        """An error line planner_node logged; one that answers a goal is the reason."""
        if text.startswith(ANSWER_PREFIXES):
            self._planner_reason = text.split('; publishing', 1)[0]

    def on_pose(self, xy, now: float) -> None:
        """The robot's map-frame position (x, y) [m]."""
        self.pose = (float(xy[0]), float(xy[1]))
        self._trail.append((now, *self.pose))
        while self._trail and now - self._trail[0][0] > self.settings.speed_window:
            self._trail.popleft()
        if self._tracker is not None:
            self._tracker.project(self.pose)
        last, _, _ = self._checkpoint
        if last is None or math.dist(last, self.pose) >= self.settings.progress_radius:
            self._checkpoint = (self.pose, now, self.recoveries)

    def on_velocity(self, v: float, omega: float, now: float) -> None:
        """The robot's speed (v [m/s], omega [rad/s]) from odometry."""
        self.velocity = (float(v), float(omega))
        s = self.settings.stopped_speed
        if abs(v) < s and abs(omega) < s:
            if self._rest_since is None:
                self._rest_since = now
        else:
            self._rest_since = None

    def on_command(self, v: float, now: float) -> None:
        """A cmd_vel linear speed [m/s]: a run of negative ones is one recovery (back-off)."""
        backing = v < BACKOFF_SPEED
        if backing and not self._backing_off and self.active:
            self.recoveries += 1
        self._backing_off = backing

    def on_collisions(self, count: int, now: float) -> None:
        """sim_node's contact count so far; a rise during the goal means it is blocked."""
        if self._collision_base is None:
            self._collision_base = count
        elif (count > self._collision_base and self.settings.abort_on_collision
              and self.active and self.state != 'canceling'):
            self._finish(Outcome(ABORTED, NO_VALID_CONTROL, f'blocked: the robot hit an '
                                 f'obstacle ({count - self._collision_base} contact(s))',
                                 stop=True))

    def cancel(self, now: float) -> None:
        """A cancel request: the caller has sent the stop.

        The goal ends canceled once the stack has answered the stop (:meth:`stop_heard`:
        the decision layer's empty route, after which it sends no route to this goal) and
        the robot is at rest since, or after ``stop_timeout``.
        """
        if self.active:
            self.state = 'canceling'
            self._cancel_time = now

    def stop_heard(self, now: float) -> None:
        """The decision layer published an empty route: our stop has taken hold."""
        if self.state == 'canceling' and self._stop_heard is None:
            self._stop_heard = now

    def preempt(self, now: float, by: str = 'a newer goal') -> Outcome:
        """Another goal replaces this one (Nav2 aborts the old goal); returns the outcome."""
        self._finish(Outcome(ABORTED, NONE, f'preempted by {by}'))
        return self.outcome

    def end(self, outcome: Outcome) -> Outcome:
        """End the goal with ``outcome`` decided outside (a goal that failed its checks)."""
        self._finish(outcome)
        return self.outcome

    # ------------------------------------------------------------------ deciding
    def update(self, now: float) -> Optional[Outcome]:
        """Check the goal at time ``now`` [s]; the outcome once it has one, else None."""
        if not self.active:
            return self.outcome
        s = self.settings
        if self.state == 'canceling':
            if self._stop_heard is not None and self._resting(now, since=self._stop_heard):
                self._finish(Outcome(CANCELED))
            elif now - self._cancel_time >= s.stop_timeout:
                # At rest, the stack just has not said so (a busy decision layer): canceled.
                note = '' if self._resting(now, since=self._cancel_time) else \
                    f'canceled; the robot was not at rest {s.stop_timeout:g} s after the stop'
                self._finish(Outcome(CANCELED, NONE, note))
        elif self._rejected_at is not None:
            if self._planner_reason or now - self._rejected_at >= s.reason_wait:
                reason = self._planner_reason or 'it published an empty plan (no reason ' \
                    'logged on /rosout)'
                self._finish(Outcome(ABORTED, planner_error_code(self._planner_reason),
                                     f'goal rejected by the planner: {reason}'))
        elif self.state == 'planning':
            if now - self.start_time > s.progress_timeout:
                self._finish(Outcome(ABORTED, PLANNER_TIMEOUT, f'no plan within '
                                     f'{s.progress_timeout:g} s (is planner_node running?)'))
        elif self.pose is not None and self._resting(now) and \
                math.dist(self.pose, self.target) <= s.goal_tolerance:
            self._finish(Outcome(SUCCEEDED))
        else:
            _, since, recoveries = self._checkpoint
            if now - since > s.progress_timeout:
                backoffs = self.recoveries - recoveries
                if backoffs:
                    self._finish(Outcome(ABORTED, NO_VALID_CONTROL, f'blocked: no progress '
                                         f'for {s.progress_timeout:g} s, the controller backed '
                                         f'off from obstacles {backoffs} time(s)', stop=True))
                else:
                    self._finish(Outcome(ABORTED, FAILED_TO_MAKE_PROGRESS, f'no progress: '
                                         f'moved less than {s.progress_radius:g} m in '
                                         f'{s.progress_timeout:g} s', stop=True))
        return self.outcome

    def progress(self, now: float) -> Progress:
        """The feedback at time ``now`` [s]."""
        remaining = self.distance_remaining()
        return Progress(now - self.start_time, remaining, remaining / self.speed_estimate(),
                        self.recoveries)

    def distance_remaining(self) -> float:
        """Path length [m] left along the route (or plan); the straight line before one."""
        if self._tracker is not None:
            return float(self._tracker.remaining())
        if self.pose is None:
            return 0.0
        return math.dist(self.pose, self.target)

    def speed_estimate(self) -> float:
        """Speed [m/s] for the ETA: the recent mean along the trail, else nominal_speed."""
        s = self.settings
        if len(self._trail) >= 2:
            t = np.array(self._trail)
            span = t[-1, 0] - t[0, 0]
            if span >= 0.5 * s.speed_window:
                speed = float(np.hypot(*np.diff(t[:, 1:], axis=0).T).sum()) / span
                if speed > s.stopped_speed:
                    return speed
        return s.nominal_speed

    # ------------------------------------------------------------------ helpers
    def _set_path(self, pts):
        self._tracker = PathTracker(pts)
        if self.pose is not None:
            self._tracker.project(self.pose)

    def _resting(self, now: float, since: Optional[float] = None) -> bool:
        if self._rest_since is None:
            return False
        return now - max(self._rest_since, since if since is not None else -math.inf) \
            >= REST_SETTLE

    def _finish(self, outcome: Outcome):
        if self.active:
            self.outcome = outcome
            self.state = 'done'
