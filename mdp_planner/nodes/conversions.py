"""Message <-> numpy conversions: the only place where core data meets ROS message types."""

from __future__ import annotations

import array
import math

import numpy as np
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.msg import Path
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.nodes import cdr
from mdp_planner.nodes.validation import points_xy


def yaw_to_quaternion(yaw: float) -> Quaternion:
    """Rotation about z by ``yaw`` [rad] as a quaternion."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def quaternion_to_yaw(q: Quaternion) -> float:
    """Yaw [rad] of a quaternion (rotation about z; roll and pitch ignored)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def pose_xy_yaw(pose: Pose):
    """``(x, y, yaw)`` of a Pose [m, m, rad]."""
    return pose.position.x, pose.position.y, quaternion_to_yaw(pose.orientation)


# ---------------------------------------------------------------------- grids
def grid_to_msg(grid: OccupancyGrid, frame_id: str, stamp) -> OccupancyGridMsg:
    """An OccupancyGrid message of ``grid`` (cells copied as one buffer, no Python loop)."""
    msg = OccupancyGridMsg()
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp
    msg.info.map_load_time = stamp
    msg.info.resolution = float(grid.resolution)
    msg.info.width = grid.width
    msg.info.height = grid.height
    msg.info.origin.position.x = float(grid.origin[0])
    msg.info.origin.position.y = float(grid.origin[1])
    msg.info.origin.orientation = yaw_to_quaternion(grid.origin[2])
    msg.data = array.array('b', grid.data.tobytes())
    return msg


def msg_to_grid(msg: OccupancyGridMsg) -> OccupancyGrid:
    """Core grid from a message; raises ValueError on an empty or inconsistent message."""
    w, h = int(msg.info.width), int(msg.info.height)
    if w == 0 or h == 0:
        raise ValueError(f'map is empty ({w} x {h} cells)')
    if len(msg.data) != w * h:
        raise ValueError(f'map data has {len(msg.data)} cells, header says {w} x {h}')
    # The message carries float32: 0.05 arrives as 0.0500000007. Take the shortest decimal
    # that rounds to the same float32, so every node's cells match the map file's.
    res = float(str(np.float32(msg.info.resolution)))
    if not math.isfinite(res) or res <= 0.0:
        raise ValueError(f'map resolution must be > 0, got {res}')
    data = np.frombuffer(memoryview(msg.data).cast('B'), dtype=np.int8).reshape(h, w)
    o = msg.info.origin
    return OccupancyGrid(data.copy(), res, (o.position.x, o.position.y,
                                            quaternion_to_yaw(o.orientation)))


# ---------------------------------------------------------------------- roadmap
def list_marker(ns: str, marker_id: int, marker_type: int, frame_id: str, stamp,
                scale: float, color: ColorRGBA) -> Marker:
    """An ADD marker of ``marker_type`` (a *_LIST type) with an identity pose, no points yet."""
    marker = Marker()
    marker.header.frame_id = frame_id
    marker.header.stamp = stamp
    marker.ns = ns
    marker.id = marker_id
    marker.type = marker_type
    marker.action = Marker.ADD
    marker.pose.orientation.w = 1.0
    marker.scale.x = marker.scale.y = marker.scale.z = float(scale)
    marker.color = color
    return marker


def roadmap_to_markers(nodes: np.ndarray, edges: np.ndarray, frame_id: str, stamp,
                       node_scale: float = 0.05, edge_scale: float = 0.01) -> MarkerArray:
    """Build the roadmap marker array of DESIGN.md's contract.

    ns "nodes" is a SPHERE_LIST whose point i is node i; ns "edges" a LINE_LIST whose
    points come in pairs, one undirected edge each, exact copies of node points.
    """
    nodes = np.asarray(nodes, dtype=np.float64).reshape(-1, 2)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    points = [Point(x=float(x), y=float(y), z=0.0) for x, y in nodes]
    node_marker = list_marker('nodes', 0, Marker.SPHERE_LIST, frame_id, stamp, node_scale,
                              ColorRGBA(r=0.1, g=0.4, b=0.9, a=0.8))
    node_marker.points = points
    edge_marker = list_marker('edges', 1, Marker.LINE_LIST, frame_id, stamp, edge_scale,
                              ColorRGBA(r=0.5, g=0.5, b=0.5, a=0.5))
    edge_marker.points = [points[i] for i in edges.ravel()]
    out = MarkerArray()
    out.markers = [node_marker, edge_marker]
    return out


def edge_belief_markers(nodes, edges, belief, frame_id: str, stamp,
                        width: float = 0.03) -> MarkerArray:
    """A LINE_LIST over the roadmap edges, each coloured from red (belief 0) to green (1)."""
    marker = list_marker('edge_beliefs', 0, Marker.LINE_LIST, frame_id, stamp, width,
                         ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0))
    ends = np.asarray(nodes)[np.asarray(edges, dtype=np.int64).ravel()]
    marker.points = [Point(x=float(x), y=float(y), z=0.02) for x, y in ends]
    b = np.clip(np.repeat(np.asarray(belief, dtype=np.float64), 2), 0.0, 1.0)
    marker.colors = [ColorRGBA(r=float(1.0 - v), g=float(v), b=0.0, a=0.9) for v in b]
    out = MarkerArray()
    out.markers = [marker]
    return out


def markers_to_graph(msg: MarkerArray):
    """Read ``(nodes (N, 2), edges (E, 2))`` back from a roadmap marker array.

    ``msg`` is a MarkerArray or what :func:`roadmap_from_cdr` read. Raises ValueError if
    the array breaks the contract (no nodes marker, an odd number of edge points, an
    endpoint that is not a node point).
    """
    node_marker = next((m for m in msg.markers if m.ns == 'nodes'), None)
    edge_marker = next((m for m in msg.markers if m.ns == 'edges'), None)
    if node_marker is None:
        raise ValueError('roadmap has no "nodes" marker')
    nodes = points_xy(node_marker.points)
    if edge_marker is None or len(edge_marker.points) == 0:
        return nodes, np.zeros((0, 2), dtype=np.int64)
    if len(edge_marker.points) % 2:
        raise ValueError('roadmap "edges" marker has an odd number of points')
    # Each endpoint is an exact copy of a node point: find it by binary search.
    keys = nodes[:, 0] + 1j * nodes[:, 1]
    order = np.argsort(keys)
    ends = points_xy(edge_marker.points)
    wanted = ends[:, 0] + 1j * ends[:, 1]
    pos = np.minimum(np.searchsorted(keys[order], wanted), max(len(keys) - 1, 0))
    found = keys[order][pos] == wanted if len(keys) else np.zeros(len(wanted), bool)
    if not found.all():
        x, y = ends[np.argmin(found)]
        raise ValueError(f'roadmap edge endpoint ({x}, {y}) is not a node point')
    edges = order[pos].astype(np.int64).reshape(-1, 2)
    return nodes, np.sort(edges, axis=1)


def roadmap_from_cdr(data):
    """The roadmap MarkerArray serialized in ``data`` (a ``raw=True`` subscription's bytes).

    Read with :func:`mdp_planner.nodes.cdr.read` (points as arrays: ~0.5 ms on warehouse
    where rclpy's deserializer takes ~0.2 s); bytes it cannot read are deserialized the
    usual way.
    """
    try:
        return cdr.read(data, MarkerArray)
    except cdr.CdrError:
        from rclpy.serialization import deserialize_message
        return deserialize_message(data, MarkerArray)


# ---------------------------------------------------------------------- paths
def path_to_msg(points, frame_id: str, stamp, final_yaw=None) -> Path:
    """Build a Path through ``points`` (N, 2) [m].

    Each pose faces the next point; the last one faces ``final_yaw`` [rad] when given,
    else the last segment's heading. No points give an empty Path.
    """
    msg = Path()
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return msg
    seg = np.diff(pts, axis=0)
    yaws = np.arctan2(seg[:, 1], seg[:, 0]) if len(seg) else np.zeros(0)
    last = yaws[-1] if len(yaws) else 0.0
    yaws = np.append(yaws, last if final_yaw is None else final_yaw)
    poses = []
    for (x, y), yaw in zip(pts, yaws):
        ps = PoseStamped()
        ps.header.frame_id = frame_id
        ps.header.stamp = stamp
        ps.pose.position.x = float(x)
        ps.pose.position.y = float(y)
        ps.pose.orientation = yaw_to_quaternion(float(yaw))
        poses.append(ps)
    msg.poses = poses
    return msg


def msg_to_points(msg: Path) -> np.ndarray:
    """The (N, 2) positions [m] of a Path's poses."""
    return np.array([(p.pose.position.x, p.pose.position.y) for p in msg.poses],
                    dtype=np.float64).reshape(-1, 2)
