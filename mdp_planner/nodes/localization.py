"""The robot's map-frame pose, the way Nav2 gets it: TF ``map -> base_link`` or a pose topic.

Odometry is in ``odom`` and drifts (REP 105); only localisation knows where the robot is
in the map. :class:`MapPose` is what a node creates to ask: with tf2_ros (a ROS 2 distro)
it looks up ``map -> base_link``; in the pip-only set-up (no tf2_ros) it takes the pose
topic (``amcl_pose``, geometry_msgs/PoseWithCovarianceStamped in the map frame) and, as
TF does with a held ``map -> odom``, moves that fix on with the odometry the node feeds it.
A pose in any other frame is dropped with a reason, never used as a map pose.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import deque
from typing import NamedTuple, Optional

from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.time import Time

from mdp_planner.nodes.conversions import quaternion_to_yaw
from mdp_planner.nodes.parameters import Param, ParameterError
from mdp_planner.nodes.qos import LATCHED
from mdp_planner.nodes.validation import (DropLog, check_frame, check_odometry,
                                          check_pose_with_covariance_stamped)

try:  # a ROS 2 distro; the pip wheels have no tf2_ros
    import tf2_ros
except ImportError as exc:
    tf2_ros = None
    TF2_ROS_ERROR = str(exc)
else:
    TF2_ROS_ERROR = ''

ODOM_HISTORY = 10.0  # [s] odometry kept to find the odometry pose at a fix's stamp
MAX_FIX_GAP = 0.5    # [s] a fix further than this from any odometry is used as it is


#: Parameters of the pose source; a node adds them to its ParameterSet (with frame_id).
PARAMS = [
    Param('pose_source', 'auto', 'Where the map-frame robot pose comes from: TF map -> '
          'base_frame_id (needs tf2_ros, a ROS 2 distro), the pose_topic, or auto (tf when '
          'tf2_ros imports, else topic)', choices=('auto', 'tf', 'topic'), read_only=True),
    Param('pose_topic', 'amcl_pose', 'Map-frame pose (geometry_msgs/PoseWithCovarianceStamped, '
          'as AMCL publishes it) for pose_source topic', check=check_frame, read_only=True),
    Param('odom_frame_id', 'odom', 'Frame of the odometry poses (REP 105)',
          check=check_frame),
    Param('base_frame_id', 'base_link', 'The robot frame: odometry child frame, TF target',
          check=check_frame),
]


class Pose2D(NamedTuple):
    """A planar pose: x [m], y [m], yaw [rad] in some frame, and its stamp [s]."""

    x: float
    y: float
    yaw: float
    stamp: float = 0.0


def wrap(angle: float) -> float:
    """``angle`` [rad] wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def compose(a, b):
    """``a ∘ b``: pose ``b`` given in frame ``a`` expressed in ``a``'s parent (x, y, yaw)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2]))


def inverse(a):
    """Invert the transform ``a`` (x, y, yaw): composed with ``a`` it is the identity."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap(-a[2]))


def _stamp_s(stamp) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


def _yaw(q) -> float:
    # Validation lets a norm of 1 +- 0.01 through; the yaw formula wants a unit quaternion.
    n = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    return quaternion_to_yaw(type(q)(x=q.x / n, y=q.y / n, z=q.z / n, w=q.w / n))


def resolve_source(requested: str) -> str:
    """``tf`` or ``topic`` for ``pose_source``; ValueError for tf without tf2_ros."""
    if requested == 'auto':
        return 'tf' if tf2_ros is not None else 'topic'
    if requested == 'tf' and tf2_ros is None:
        raise ValueError(f'pose_source tf needs tf2_ros ({TF2_ROS_ERROR}); use topic')
    return requested


class MapPose:
    """The latest map-frame robot pose of ``node`` (whose ParameterSet holds :data:`PARAMS`).

    ``params`` is the node's ParameterSet (``frame_id`` names the map frame); ``drop(topic,
    reason)`` reports a rejected message (default: a DropLog of its own). Feed every odometry
    message to :meth:`odometry`; ask :meth:`pose` whenever the pose is needed. Thread-safe:
    a node's worker thread may ask while its executor feeds. With ``gate`` (a
    :class:`~mdp_planner.nodes.polled.Gate`) the pose topic is subscribed through it.
    """

    def __init__(self, node, params, drop=None, gate=None):
        self._node = node
        self._params = params
        self._drop = drop or DropLog(node.get_logger()).drop
        self._lock = threading.Lock()
        self._odom = deque()     # (stamp s, x, y, yaw) in the odometry frame, oldest first
        self._fix = None         # the latest map-frame fix from the pose topic (Pose2D)
        self._map_odom = None    # map -> odom (x, y, yaw) from the latest fix and odometry
        self._fix_pending = False  # a fix newer than the odometry it must be matched with
        try:
            self.source = resolve_source(params['pose_source'])
        except ValueError as exc:
            node.get_logger().error(str(exc))
            raise ParameterError(str(exc)) from None
        if self.source == 'tf':
            self._buffer = tf2_ros.Buffer()
            self._listener = tf2_ros.TransformListener(self._buffer, node)
            what = f'TF {params["frame_id"]} -> {params["base_frame_id"]}'
        else:
            self.topic = params['pose_topic']
            subscribe = node.create_subscription if gate is None else gate.subscribe
            subscribe(PoseWithCovarianceStamped, self.topic, self.pose_callback, LATCHED)
            what = f'"{self.topic}" moved on by odometry'
        node.get_logger().info(f'map-frame pose from {what}')

    # ------------------------------------------------------------------ inputs
    def odometry(self, msg) -> Optional[str]:
        """Check a nav_msgs/Odometry (its frame included) and keep its pose; the reason or None.

        The caller logs a rejection (it may also stop on it). Its pose is never a map pose:
        it only moves the last fix on (pose_source topic). The child frame is not checked:
        a TurtleBot3 reports base_footprint, which sits right under base_link.
        """
        reason = check_odometry(msg, self._params['odom_frame_id'])
        if reason is not None or self.source != 'topic':
            return reason
        pose = msg.pose.pose
        entry = (_stamp_s(msg.header.stamp), pose.position.x, pose.position.y,
                 _yaw(pose.orientation))
        with self._lock:
            if self._odom and entry[0] < self._odom[-1][0]:
                self._odom.clear()  # time went back (a restarted simulation): start afresh
            self._odom.append(entry)
            while entry[0] - self._odom[0][0] > ODOM_HISTORY:
                self._odom.popleft()
            if self._fix_pending and entry[0] >= self._fix.stamp:
                self._match_fix()
        return None

    def pose_callback(self, msg: PoseWithCovarianceStamped):
        """A map-frame fix from the pose topic; one in any other frame is dropped."""
        reason = check_pose_with_covariance_stamped(msg, self._params['frame_id'])
        if reason is not None:
            self._drop(self.topic, f'{reason}; not used as the map pose')
            return
        pose = msg.pose.pose
        fix = Pose2D(pose.position.x, pose.position.y, _yaw(pose.orientation),
                     _stamp_s(msg.header.stamp))
        with self._lock:
            self._fix = fix
            self._fix_pending = True
            if self._odom and self._odom[-1][0] >= fix.stamp:
                self._match_fix()

    def _odom_at(self, stamp: float):
        """Odometry pose (x, y, yaw) at ``stamp`` [s] and its gap [s] to the odometry (lock held).

        Interpolated between the two odometry messages around ``stamp``; outside them, the
        nearest one, with the gap to it.
        """
        odom = self._odom
        stamps = [e[0] for e in odom]
        i = bisect.bisect_left(stamps, stamp)
        if i == len(odom):
            i -= 1
        if i > 0 and stamps[i] > stamp:
            a, b = odom[i - 1], odom[i]
            u = (stamp - a[0]) / (b[0] - a[0])
            return (a[1] + u * (b[1] - a[1]), a[2] + u * (b[2] - a[2]),
                    a[3] + u * wrap(b[3] - a[3])), 0.0
        return odom[i][1:], abs(stamps[i] - stamp)

    def _match_fix(self):
        """Set map -> odom from the fix and the odometry pose at its stamp (lock held)."""
        self._fix_pending = False
        at, gap = self._odom_at(self._fix.stamp)
        if gap > MAX_FIX_GAP:
            self._map_odom = None  # cannot relate the fix to odometry: use it as it is
            return
        self._map_odom = compose(self._fix[:3], inverse(at))

    # ------------------------------------------------------------------ queries
    def pose(self, stamp: Optional[float] = None) -> Optional[Pose2D]:
        """Where the robot is in the map, a Pose2D (x, y, yaw, stamp [s]), or None.

        ``stamp`` [s]: where it was then (a sensor reading's stamp), as tf2 answers a
        lookup at a time; None until the odometry (or TF) reaches that stamp, or once it has
        left the history. Without ``stamp``: the latest pose.
        """
        if self.source == 'tf':
            return self._lookup(stamp)
        with self._lock:
            if stamp is not None:
                if self._map_odom is None:  # a fix not related to odometry: it, near its time
                    fix = self._fix
                    return fix if fix and abs(fix.stamp - stamp) <= MAX_FIX_GAP else None
                if not self._odom or not self._odom[0][0] <= stamp <= self._odom[-1][0]:
                    return None
                at, _ = self._odom_at(stamp)
                return Pose2D(*compose(self._map_odom, at), stamp)
            if self._map_odom is not None and self._odom:
                last = self._odom[-1]
                if last[0] >= self._fix.stamp:
                    return Pose2D(*compose(self._map_odom, last[1:]), last[0])
            return self._fix

    def _lookup(self, stamp: Optional[float] = None) -> Optional[Pose2D]:
        p = self._params
        # Time zero: the latest transform tf2 has (as Nav2's getCurrentPose asks).
        at = Time() if stamp is None else Time(nanoseconds=int(round(stamp * 1e9)))
        try:
            tf = self._buffer.lookup_transform(p['frame_id'], p['base_frame_id'], at)
        except tf2_ros.TransformException as exc:
            if stamp is not None and isinstance(exc, tf2_ros.ExtrapolationException):
                return None  # not there yet (or no longer buffered): the caller may wait
            self._drop('tf', f'no transform {p["frame_id"]} -> {p["base_frame_id"]}: {exc}')
            return None
        t, q = tf.transform.translation, tf.transform.rotation
        return Pose2D(t.x, t.y, _yaw(q), _stamp_s(tf.header.stamp))
