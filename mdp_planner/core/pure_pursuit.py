"""Path tracking for the local controller: a lookahead point on a path, and pure pursuit.

:class:`PathTracker` (both controllers use it) keeps the robot's progress along a path as
an arc length that only moves forward and returns the lookahead point; pure pursuit
(Coulter 1992, CMU-RI-TR-92-01), the learned controller's baseline and fallback, steers
on the arc through that point. Positions in the path's frame (``map``) [m], angles [rad].
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np

from mdp_planner.core import robot
from mdp_planner.core.polyline import arc_lengths, segment_lengths

SEARCH_WINDOW = 2.0  # [m] of arc length ahead of the last progress searched for the robot


def to_robot_frame(point, pose) -> np.ndarray:
    """``point`` (x, y) [m] in the robot frame of ``pose`` (x, y, yaw): x forward, y left."""
    dx, dy = float(point[0]) - pose[0], float(point[1]) - pose[1]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([c * dx + s * dy, -s * dx + c * dy])


class PathTracker:
    """Progress of a robot along a polyline path, and the point a lookahead ahead of it.

    ``path`` is (N, 2) [m], N >= 1 (one point: the goal itself). Consecutive duplicate
    points are dropped. ``progress`` is the arc length [m] of the robot's projection.
    """

    def __init__(self, path):
        pts = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        if len(pts) == 0:
            raise ValueError('a path needs at least one point')
        if not np.all(np.isfinite(pts)):
            raise ValueError('path points must be finite')
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.any(np.diff(pts, axis=0) != 0.0, axis=1)
        self.points = pts[keep]
        self._seg = np.diff(self.points, axis=0)
        self._seg_len = segment_lengths(self.points[:-1], self.points[1:])
        self.s = arc_lengths(self.points)  # [m] at each point
        self.length = float(self.s[-1])
        self.progress = 0.0

    @property
    def goal(self) -> np.ndarray:
        """The last point of the path [m]."""
        return self.points[-1]

    def project(self, position, window: float = SEARCH_WINDOW) -> float:
        """Move ``progress`` to the closest point of the path near ``position``; return it.

        Only segments between the current progress and ``window`` metres beyond it are
        searched (progress never goes back), all at once with numpy.
        """
        if len(self._seg) == 0:
            return 0.0
        p = np.asarray(position, dtype=np.float64)
        lo, hi = self.progress, self.progress + window
        idx = np.flatnonzero((self.s[1:] >= lo) & (self.s[:-1] <= hi))
        if len(idx) == 0:
            return self.progress
        a = self.points[idx]
        d = self._seg[idx]
        t = np.einsum('ij,ij->i', p - a, d) / np.maximum(self._seg_len[idx] ** 2, 1e-12)
        s_seg = self.s[idx]
        # Clamp to the searched arc-length window, expressed per segment.
        t = np.clip(t, (lo - s_seg) / self._seg_len[idx], (hi - s_seg) / self._seg_len[idx])
        t = np.clip(t, 0.0, 1.0)
        closest = a + t[:, None] * d
        k = int(np.argmin(np.hypot(*(closest - p).T)))
        self.progress = max(self.progress, float(s_seg[k] + t[k] * self._seg_len[idx[k]]))
        return self.progress

    def point_at(self, s: float) -> np.ndarray:
        """The path point at arc length ``s`` [m] (clamped to the path)."""
        if len(self._seg) == 0:
            return self.points[0].copy()
        s = min(max(float(s), 0.0), self.length)
        k = int(np.clip(np.searchsorted(self.s, s, side='right') - 1, 0, len(self._seg) - 1))
        t = (s - self.s[k]) / self._seg_len[k]
        return self.points[k] + t * self._seg[k]

    def lookahead_point(self, position, lookahead: float) -> np.ndarray:
        """Project ``position`` and return the point ``lookahead`` [m] further on the path."""
        return self.point_at(self.project(position) + lookahead)

    def remaining(self) -> float:
        """Arc length [m] from the current progress to the goal."""
        return self.length - self.progress


def pure_pursuit_command(target_xy, max_linear: float = robot.MAX_LINEAR_SPEED,
                         max_angular: float = robot.MAX_ANGULAR_SPEED,
                         rotate_angle: float = 1.0, slow_distance: float = 0.0,
                         to_goal: Optional[float] = None,
                         max_angular_accel: float = math.inf) -> Tuple[float, float]:
    """``(v [m/s], omega [rad/s])`` that drive along the arc to ``target_xy`` (robot frame).

    The arc through the robot and the target has curvature ``2 y / L**2``. When the
    target's bearing exceeds ``rotate_angle`` [rad] the robot turns on the spot instead,
    no faster than it can stop from when facing the target under ``max_angular_accel``
    [rad/s^2]: ``omega = sqrt(2 a |bearing|)``. (A full-rate turn until the bearing falls
    below ``rotate_angle`` coasts on past the heading and swings back and forth.)
    Speed is ``max_linear``, scaled down so that ``omega`` respects ``max_angular`` and,
    within ``slow_distance`` [m] of the goal, in proportion to the distance ``to_goal``
    [m] left (default: the distance to the target, for a target that is the goal).
    """
    x, y = float(target_xy[0]), float(target_xy[1])
    dist = math.hypot(x, y)
    if dist < 1e-9:
        return 0.0, 0.0
    bearing = math.atan2(y, x)
    if abs(bearing) > rotate_angle:
        rate = min(max_angular, math.sqrt(2.0 * max_angular_accel * abs(bearing)))
        return 0.0, math.copysign(rate, bearing)
    curvature = 2.0 * y / (dist * dist)
    v = max_linear
    left = dist if to_goal is None else float(to_goal)
    if slow_distance > 0.0 and left < slow_distance:
        v *= max(left, 0.0) / slow_distance
    omega = v * curvature
    if abs(omega) > max_angular:
        # Keep the arc, slow down until the turn rate fits.
        v *= max_angular / abs(omega)
        omega = math.copysign(max_angular, omega)
    return v, omega


class PurePursuit:
    """Pure-pursuit path follower: ``command(pose) -> (v, omega)`` for the current path.

    ``lookahead`` [m], speed limits [m/s, rad/s], ``goal_tolerance`` [m] (within it the
    robot stops and :attr:`done` becomes true), ``rotate_angle`` [rad] (turn on the spot
    above this bearing), ``slow_distance`` [m] (slow down this close to the goal),
    ``max_angular_accel`` [rad/s^2] (the robot's, so that turns on the spot end facing
    the path).
    """

    def __init__(self, lookahead: float = 0.5, max_linear: float = robot.MAX_LINEAR_SPEED,
                 max_angular: float = robot.MAX_ANGULAR_SPEED, goal_tolerance: float = 0.1,
                 rotate_angle: float = 1.0, slow_distance: float = 0.3,
                 max_angular_accel: float = math.inf):
        self.lookahead = float(lookahead)
        self.max_linear = float(max_linear)
        self.max_angular = float(max_angular)
        self.goal_tolerance = float(goal_tolerance)
        self.rotate_angle = float(rotate_angle)
        self.slow_distance = float(slow_distance)
        self.max_angular_accel = float(max_angular_accel)
        self.tracker: Optional[PathTracker] = None
        self.done = False

    def set_path(self, path):
        """Follow ``path`` (N, 2) [m] from its start; an empty path stops the robot."""
        pts = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        self.tracker = PathTracker(pts) if len(pts) else None
        self.done = self.tracker is None

    def command(self, pose) -> Tuple[float, float]:
        """``(v, omega)`` for the robot at ``pose`` (x, y, yaw) [m, m, rad] in the path frame."""
        if self.tracker is None or self.done:
            return 0.0, 0.0
        if math.hypot(pose[0] - self.tracker.goal[0],
                      pose[1] - self.tracker.goal[1]) <= self.goal_tolerance:
            self.done = True
            return 0.0, 0.0
        target = self.tracker.lookahead_point(pose[:2], self.lookahead)
        # Slow for the goal by the path left to it, not by the lookahead distance: a
        # lookahead shortened near obstacles must not make the robot crawl past them.
        to_goal = max(self.tracker.remaining(),
                      math.hypot(pose[0] - self.tracker.goal[0], pose[1] - self.tracker.goal[1]))
        return pure_pursuit_command(to_robot_frame(target, pose), self.max_linear,
                                    self.max_angular, self.rotate_angle, self.slow_distance,
                                    to_goal, self.max_angular_accel)
