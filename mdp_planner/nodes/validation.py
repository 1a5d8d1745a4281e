"""Checks for every message type a node consumes, one function per type, at the boundary.

Each ``check_*`` returns None for a usable message or a reason string ``"cause: detail"``
(finiteness, lengths, ranges, frames, size limits); none of them raises, whatever the
message holds. A node drops a rejected message and reports it through :class:`DropLog`,
one throttled line per topic and cause.
"""

from __future__ import annotations

import functools
import math
import re
import time
from typing import Optional

import numpy as np

from mdp_planner.core.occupancy import (MAX_CELLS, MAX_COORDINATE, extent_error,
                                        resolution_error)

MAX_FRAME_ID = 256           # characters in a frame_id
MAX_BEAMS = 100_000          # ranges in one LaserScan (a 3D lidar ring is ~4k)
MAX_POSES = 100_000          # poses in a Path or PoseArray
MAX_MARKER_POINTS = 5_000_000  # points in a roadmap MarkerArray (warehouse: ~0.3 M)
MAX_SPEED = 100.0            # [m/s] |linear velocity| in odometry or a command
MAX_TURN_RATE = 100.0        # [rad/s] |angular velocity|
QUATERNION_TOLERANCE = 0.01  # |norm - 1| allowed (tf2 rejects unnormalised rotations)
TWO_PI = 2.0 * math.pi


def _never_raises(check):
    """Turn any exception inside ``check`` (a foreign or broken message) into a reason."""
    @functools.wraps(check)
    def wrapper(msg, *args, **kwargs):
        try:
            return check(msg, *args, **kwargs)
        except Exception as exc:  # the contract: a reason, never a raise
            return f'malformed message: {type(exc).__name__}: {exc}'
    return wrapper


def _finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def check_frame(frame_id, expected: Optional[str] = None) -> Optional[str]:
    """Why ``frame_id`` is unusable, or None.

    Empty, longer than MAX_FRAME_ID, holding whitespace or control characters, or not
    ``expected`` when given (a leading '/' ignored, as tf2 does).
    """
    if not isinstance(frame_id, str) or not frame_id:
        return 'empty frame_id'
    if len(frame_id) > MAX_FRAME_ID:
        return f'frame_id too long: {len(frame_id)} characters (limit {MAX_FRAME_ID})'
    if any(c.isspace() or not c.isprintable() for c in frame_id):
        return f'frame_id with whitespace or control characters: {frame_id[:40]!r}'
    if expected is not None and frame_id.lstrip('/') != expected.lstrip('/'):
        return f'foreign frame: "{frame_id[:40]}", expected "{expected}"'
    return None


def _check_header(msg, frame_id):
    if msg.header.stamp.sec < 0:   # int32 on the wire; no clock gives a time before 1970
        return f'negative stamp: {msg.header.stamp.sec} s'
    return check_frame(msg.header.frame_id, frame_id)


def check_node_name(name) -> Optional[str]:
    """Why ``name`` is not a valid ROS node name (letters, digits, '_'; not a digit first)."""
    if not isinstance(name, str) or not name:
        return 'empty node name'
    if len(name) > MAX_FRAME_ID:
        return f'node name too long: {len(name)} characters (limit {MAX_FRAME_ID})'
    if not (name.replace('_', 'a').isalnum() and name.isascii()) or name[0].isdigit():
        return f'not a ROS node name: {name[:40]!r}'
    return None


def _point_error(p, what='position') -> Optional[str]:
    if not _finite(p.x, p.y, p.z):
        return f'non-finite {what}: ({p.x}, {p.y}, {p.z})'
    if max(abs(p.x), abs(p.y), abs(p.z)) > MAX_COORDINATE:
        return f'{what} out of range: ({p.x:g}, {p.y:g}, {p.z:g}), limit {MAX_COORDINATE:g} m'
    return None


def _quaternion_error(q) -> Optional[str]:
    if not _finite(q.x, q.y, q.z, q.w):
        return f'non-finite orientation: ({q.x}, {q.y}, {q.z}, {q.w})'
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        return f'orientation not a unit quaternion: norm {norm:g}'
    return None


def _pose_error(pose) -> Optional[str]:
    return _point_error(pose.position) or _quaternion_error(pose.orientation)


def _covariance_error(cov) -> Optional[str]:
    values = np.asarray(cov, dtype=np.float64)
    if values.shape != (36,):
        return f'covariance has {values.size} values, not 36'
    if not np.isfinite(values).all():
        return 'non-finite covariance'
    return None


def _vector_error(v, limit, what) -> Optional[str]:
    if not _finite(v.x, v.y, v.z):
        return f'non-finite {what}: ({v.x}, {v.y}, {v.z})'
    if max(abs(v.x), abs(v.y), abs(v.z)) > limit:
        return f'{what} out of range: ({v.x:g}, {v.y:g}, {v.z:g}), limit {limit:g}'
    return None


def _poses_error(poses, count_limit, what) -> Optional[str]:
    """Vectorised finiteness and range check of a sequence of geometry_msgs/Pose."""
    if len(poses) > count_limit:
        return f'too many {what}: {len(poses)} (limit {count_limit})'
    if not poses:
        return None
    values = np.array([(p.position.x, p.position.y, p.position.z, p.orientation.x,
                        p.orientation.y, p.orientation.z, p.orientation.w)
                       for p in poses], dtype=np.float64)
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        return f'non-finite pose at index {int(np.argmax(bad))}'
    far = np.abs(values[:, :3]).max(axis=1) > MAX_COORDINATE
    if far.any():
        return f'position out of range at index {int(np.argmax(far))}'
    with np.errstate(over='ignore'):  # 1e200 ** 2 is inf: rejected below, no warning
        norm = np.linalg.norm(values[:, 3:], axis=1)
    off = np.abs(norm - 1.0) > QUATERNION_TOLERANCE
    if off.any():
        i = int(np.argmax(off))
        return f'orientation not a unit quaternion at index {i}: norm {norm[i]:g}'
    return None


# ---------------------------------------------------------------------- sensors
@_never_raises
def check_laser_scan(msg, frame_id: Optional[str] = None) -> Optional[str]:
    """Why a sensor_msgs/LaserScan is unusable, or None.

    Angles [rad] finite with a non-zero increment whose sign matches the sweep, the sweep
    at most one turn, as many ranges as the angles say (+-1), range_min/range_max [m]
    finite with 0 <= min < max, intensities empty or one per range. Ranges themselves may
    be NaN or +-inf: REP 117 gives those a meaning (no return, too close).
    """
    error = _check_header(msg, frame_id)
    if error:
        return error
    a0, a1, inc = msg.angle_min, msg.angle_max, msg.angle_increment
    if not _finite(a0, a1, inc):
        return f'non-finite angles: angle_min={a0}, angle_max={a1}, angle_increment={inc}'
    if inc == 0.0 or (a1 - a0) * inc < 0.0:
        return f'angle_increment {inc} does not step from angle_min {a0} to angle_max {a1}'
    if abs(a1 - a0) > TWO_PI + abs(inc) + 1e-6:
        return f'sweep beyond one turn: {a1 - a0:g} rad'
    n = len(msg.ranges)
    if n == 0 or n > MAX_BEAMS:
        return f'beam count out of range: {n} (1..{MAX_BEAMS})'
    expected = int(round((a1 - a0) / inc)) + 1
    if abs(n - expected) > 1:
        return f'beam count mismatch: {n} ranges, the angles give {expected}'
    if len(msg.intensities) not in (0, n):
        return f'intensities count mismatch: {len(msg.intensities)} for {n} ranges'
    r0, r1 = msg.range_min, msg.range_max
    if not _finite(r0, r1) or not 0.0 <= r0 < r1:
        return f'range limits out of range: range_min={r0}, range_max={r1}'
    if not _finite(msg.time_increment, msg.scan_time):
        return 'non-finite time_increment or scan_time'
    return None


@_never_raises
def check_odometry(msg, frame_id: Optional[str] = None,
                   child_frame_id: Optional[str] = None) -> Optional[str]:
    """Why a nav_msgs/Odometry is unusable, or None.

    Frames (``frame_id`` / ``child_frame_id`` when given; an empty child frame passes
    unless one is expected), a finite pose within MAX_COORDINATE [m] with a unit
    quaternion, a finite twist within MAX_SPEED [m/s] and MAX_TURN_RATE [rad/s], finite
    covariances.
    """
    error = _check_header(msg, frame_id)
    if error:
        return error
    if msg.child_frame_id or child_frame_id is not None:
        error = check_frame(msg.child_frame_id, child_frame_id)
        if error:
            return f'child_frame_id: {error}'
    return (_pose_error(msg.pose.pose) or _covariance_error(msg.pose.covariance)
            or _vector_error(msg.twist.twist.linear, MAX_SPEED, 'linear velocity')
            or _vector_error(msg.twist.twist.angular, MAX_TURN_RATE, 'angular velocity')
            or _covariance_error(msg.twist.covariance))


@_never_raises
def check_pose_stamped(msg, frame_id: Optional[str] = None) -> Optional[str]:
    """Why a geometry_msgs/PoseStamped is unusable, or None.

    Frame, a finite pose within MAX_COORDINATE [m], a unit quaternion (a goal with
    orientation (0, 0, inf, 1) is rejected).
    """
    return _check_header(msg, frame_id) or _pose_error(msg.pose)


@_never_raises
def check_pose_with_covariance_stamped(msg, frame_id: Optional[str] = None) -> Optional[str]:
    """Why a geometry_msgs/PoseWithCovarianceStamped is unusable, or None.

    For ``initialpose`` / ``amcl_pose``: frame, a finite pose within MAX_COORDINATE [m]
    with a unit quaternion, a finite covariance.
    """
    return (_check_header(msg, frame_id) or _pose_error(msg.pose.pose)
            or _covariance_error(msg.pose.covariance))


@_never_raises
def check_twist(msg, max_linear: float = MAX_SPEED,
                max_angular: float = MAX_TURN_RATE) -> Optional[str]:
    """Why a geometry_msgs/Twist command is unusable, or None.

    Every component finite, |linear| <= ``max_linear`` [m/s] and |angular| <=
    ``max_angular`` [rad/s].
    """
    return (_vector_error(msg.linear, max_linear, 'linear velocity')
            or _vector_error(msg.angular, max_angular, 'angular velocity'))


# ---------------------------------------------------------------------- plans
@_never_raises
def check_path(msg, frame_id: Optional[str] = None, max_poses: int = MAX_POSES,
               allow_empty: bool = True) -> Optional[str]:
    """Why a nav_msgs/Path is unusable, or None.

    Header frame (``frame_id`` when given); every pose finite, within MAX_COORDINATE [m],
    unit quaternions; at most ``max_poses`` poses; a pose's own frame_id, when set, is
    the path's. An empty path (a planner's "no plan") is valid unless ``allow_empty`` is
    false.
    """
    error = _check_header(msg, frame_id)
    if error:
        return error
    if not msg.poses and not allow_empty:
        return 'empty path'
    own = msg.header.frame_id.lstrip('/')
    for i, p in enumerate(msg.poses):
        f = p.header.frame_id
        if f and f.lstrip('/') != own:
            return f'pose {i} in frame "{f[:40]}", the path is in "{own}"'
    return _poses_error([p.pose for p in msg.poses], max_poses, 'poses')


@_never_raises
def check_pose_array(msg, frame_id: Optional[str] = None,
                     max_poses: int = MAX_POSES) -> Optional[str]:
    """Why a geometry_msgs/PoseArray is unusable, or None.

    Frame, at most ``max_poses`` poses, each finite, within MAX_COORDINATE [m], with a
    unit quaternion.
    """
    return _check_header(msg, frame_id) or _poses_error(msg.poses, max_poses, 'poses')


# ---------------------------------------------------------------------- maps
@_never_raises
def check_occupancy_grid(msg, frame_id: Optional[str] = None,
                         max_cells: int = MAX_CELLS) -> Optional[str]:
    """Why a nav_msgs/OccupancyGrid is unusable, or None.

    Frame; 1 <= width * height <= ``max_cells``; len(data) == width * height; values in
    -1..100; resolution [m/cell] finite and within the loader's range (a float32 that is
    not 0 and cannot overflow cell indices); finite origin within MAX_COORDINATE [m] with
    a unit quaternion; the map's extent within MAX_COORDINATE.
    """
    error = _check_header(msg, frame_id)
    if error:
        return error
    w, h = int(msg.info.width), int(msg.info.height)
    if w <= 0 or h <= 0:
        return f'empty map: {w} x {h} cells'
    if w * h > max_cells:
        return f'map too large: {w} x {h} = {w * h} cells (limit {max_cells})'
    if len(msg.data) != w * h:
        return f'data length mismatch: {len(msg.data)} cells, header says {w} x {h}'
    res = float(np.float32(msg.info.resolution))
    error = resolution_error(res) or extent_error((h, w), res) or _pose_error(msg.info.origin)
    if error:
        return error
    data = np.frombuffer(memoryview(msg.data).cast('B'), dtype=np.int8) \
        if not isinstance(msg.data, list) else np.asarray(msg.data, dtype=np.int64)
    if data.min() < -1 or data.max() > 100:
        return f'cell values out of range: {int(data.min())}..{int(data.max())} (-1..100)'
    return None


@_never_raises
def check_roadmap_markers(msg, frame_id: Optional[str] = None,
                          max_points: int = MAX_MARKER_POINTS) -> Optional[str]:
    """Why a roadmap visualization_msgs/MarkerArray breaks DESIGN.md's contract, or None.

    Exactly one marker ``ns="nodes"`` (SPHERE_LIST), at most one ``ns="edges"``
    (LINE_LIST) with an even number of points, each an exact copy of a node point; node
    points distinct; every point finite and within MAX_COORDINATE [m]; at most
    ``max_points`` points in all; both markers in ``frame_id`` when given. Other
    namespaces are ignored.
    """
    nodes = [m for m in msg.markers if m.ns == 'nodes']
    edges = [m for m in msg.markers if m.ns == 'edges']
    if len(nodes) != 1 or len(edges) > 1:
        return f'roadmap contract: {len(nodes)} "nodes" and {len(edges)} "edges" markers'
    total = sum(len(m.points) for m in nodes + edges)
    if total > max_points:
        return f'too many roadmap points: {total} (limit {max_points})'
    sphere_list, line_list = 7, 5  # visualization_msgs/Marker constants
    if nodes[0].type != sphere_list or (edges and edges[0].type != line_list):
        return 'roadmap contract: "nodes" must be a SPHERE_LIST and "edges" a LINE_LIST'
    for m in nodes + edges:
        error = _check_header(m, frame_id)
        if error:
            return f'{m.ns} marker: {error}'
    pts = points_xy(nodes[0].points)
    if not np.isfinite(pts).all():
        return 'non-finite roadmap node'
    if len(pts) and np.abs(pts).max() > MAX_COORDINATE:
        return 'roadmap node out of range'
    keys = pts[:, 0] + 1j * pts[:, 1]
    if len(np.unique(keys)) != len(keys):
        return 'duplicate roadmap node points'
    if edges:
        ends = points_xy(edges[0].points)
        if len(ends) % 2:
            return f'odd number of edge points: {len(ends)}'
        if len(ends) and not np.isin(ends[:, 0] + 1j * ends[:, 1], keys).all():
            return 'an edge endpoint is not a node point'
    return None


def points_xy(points) -> np.ndarray:
    """(N, 2) x, y [m] of a ``geometry_msgs/Point[]`` field.

    ``points`` are Point objects, or the (N, 3) array :func:`mdp_planner.nodes.cdr.read`
    gives for them.
    """
    if isinstance(points, np.ndarray):
        return np.array(points[:, :2], dtype=np.float64).reshape(-1, 2)
    return np.array([(p.x, p.y) for p in points], dtype=np.float64).reshape(-1, 2)


# ---------------------------------------------------------------------- reporting
MAX_DROP_CAUSES = 256  # (topic, cause) pairs a DropLog remembers
NUMBER = re.compile(r'[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?|nan|inf')


class DropLog:
    """Log dropped messages once per topic and cause every ``period`` [s wall].

    ``drop(topic, reason)`` logs ``dropped <topic>: <reason>`` at warning level the first
    time a cause (the reason up to its first ':') is seen on a topic and then at most once
    a period, with the number dropped meanwhile; a flood costs one line, not one per
    message.
    """

    def __init__(self, logger, period: float = 5.0, clock=time.monotonic):
        self._logger = logger
        self._period = period
        self._clock = clock
        self._seen = {}  # (topic, cause) -> [last logged time, drops since]

    def drop(self, topic: str, reason: str) -> bool:
        """Count one dropped message; returns True when this call logged a line."""
        # The cause without its numbers, so fuzzed values cannot grow the table; and a
        # bound on the table all the same (a flood of new causes shares one key).
        cause = NUMBER.sub('#', reason.split(':', 1)[0])[:80]
        key = (topic, cause)
        if key not in self._seen and len(self._seen) >= MAX_DROP_CAUSES:
            key = (topic, 'other')
        now = self._clock()
        entry = self._seen.get(key)
        if entry is not None and now - entry[0] < self._period:
            entry[1] += 1
            return False
        since = f' ({entry[1]} more since the last report)' if entry and entry[1] else ''
        self._seen[key] = [now, 0]
        self._logger.warning(f'dropped {topic}: {reason}{since}')
        return True
