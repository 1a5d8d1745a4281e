"""Polyline geometry in the plane: lengths, arc length, distances to segments, points along.

One home for the segment maths that the planner, the decision layer, the controllers and
the run records all use. Points are (N, 2) arrays [m] in one frame (usually ``map``).
"""

from __future__ import annotations

import math

import numpy as np


def as_points(points) -> np.ndarray:
    """``points`` as a float64 (N, 2) array (extra columns such as yaw are dropped)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 2 and pts.shape[1] > 2:
        pts = pts[:, :2]
    return pts.reshape(-1, 2)


def segment_lengths(p, q) -> np.ndarray:
    """Lengths [m] of the segments ``p[i] -> q[i]``."""
    d = np.asarray(q, dtype=np.float64) - np.asarray(p, dtype=np.float64)
    return np.hypot(d[:, 0], d[:, 1])


def arc_lengths(points) -> np.ndarray:
    """Cumulative arc length [m] at each vertex: ``s[0] = 0``, ``s[-1]`` the length."""
    pts = as_points(points)
    if len(pts) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(segment_lengths(pts[:-1], pts[1:]))])


def path_length(points) -> float:
    """Length [m] of a polyline (N rows of ``[x, y, ...]``); 0 for fewer than two points."""
    pts = as_points(points)
    if len(pts) < 2:
        return 0.0
    return float(segment_lengths(pts[:-1], pts[1:]).sum())


def point_segment_distance(points, a, b) -> np.ndarray:
    """(H, E) distance [m] from each point (H, 2) to each segment ``a[e] -> b[e]`` (E, 2).

    The closest point of a segment is ``a + t (b - a)`` with ``t`` the projection clamped
    to [0, 1]; a zero-length segment is its point.
    """
    points = as_points(points)
    a = as_points(a)
    d = as_points(b) - a
    dd = np.einsum('ij,ij->i', d, d)
    rel = points[:, None, :] - a[None, :, :]
    t = np.clip(np.einsum('hej,ej->he', rel, d) / np.where(dd > 0.0, dd, 1.0), 0.0, 1.0)
    diff = rel - t[..., None] * d[None, :, :]
    return np.sqrt(np.einsum('hej,hej->he', diff, diff))


def segment_distances(point, poly) -> np.ndarray:
    """Distance [m] from one point to each segment ``poly[i] -> poly[i + 1]``."""
    poly = as_points(poly)
    return point_segment_distance(point, poly[:-1], poly[1:])[0]


def nearest_segment(point, poly) -> int:
    """Index i of the segment ``poly[i] -> poly[i + 1]`` closest to ``point`` (0 for one point)."""
    if len(poly) < 2:
        return 0
    return int(np.argmin(segment_distances(point, poly)))


def distance_to_polyline(point, poly) -> float:
    """Distance [m] from ``point`` to the polyline; inf for an empty one."""
    poly = as_points(poly)
    if len(poly) < 2:
        return float(np.linalg.norm(as_points(point)[0] - poly[0])) if len(poly) else math.inf
    return float(segment_distances(point, poly).min())


def point_along(points, distance: float) -> np.ndarray:
    """The point ``distance`` [m] along the polyline from its start (clamped to its ends)."""
    pts = as_points(points)
    if len(pts) < 2:
        return pts[0].copy()
    s = arc_lengths(pts)
    distance = float(np.clip(distance, 0.0, s[-1]))
    i = min(int(np.searchsorted(s, distance, side='right')) - 1, len(pts) - 2)
    length = s[i + 1] - s[i]
    if length == 0.0:
        return pts[i].copy()
    return pts[i] + (distance - s[i]) / length * (pts[i + 1] - pts[i])
