"""core/polyline: the one home of segment geometry (no ROS)."""

import math

import numpy as np
import pytest

from mdp_planner.core import polyline


L_PATH = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])


def test_lengths_and_arc_lengths():
    assert polyline.path_length(L_PATH) == pytest.approx(7.0)
    assert polyline.arc_lengths(L_PATH) == pytest.approx([0.0, 3.0, 7.0])
    assert polyline.path_length([[1.0, 2.0]]) == 0.0
    assert polyline.path_length([[0, 0, 0.3], [0, 2, 1.0]]) == pytest.approx(2.0)  # yaw ignored


def test_point_segment_distance_matches_brute_force():
    rng = np.random.default_rng(3)
    pts, a, b = rng.normal(size=(7, 2)), rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    b[2] = a[2]   # a zero-length segment is its point
    got = polyline.point_segment_distance(pts, a, b)
    ts = np.linspace(0.0, 1.0, 20001)
    for h in range(7):
        for e in range(5):
            line = a[e] + ts[:, None] * (b[e] - a[e])
            assert got[h, e] == pytest.approx(np.hypot(*(line - pts[h]).T).min(), abs=1e-3)


def test_nearest_segment_and_distance():
    assert polyline.nearest_segment([1.0, 0.5], L_PATH) == 0
    assert polyline.nearest_segment([3.5, 3.0], L_PATH) == 1
    assert polyline.distance_to_polyline([3.5, 3.0], L_PATH) == pytest.approx(0.5)
    assert polyline.distance_to_polyline([1.0, 1.0], [[0.0, 0.0]]) == pytest.approx(math.sqrt(2))
    assert polyline.distance_to_polyline([1.0, 1.0], np.zeros((0, 2))) == math.inf


def test_point_along_clamps_to_the_ends():
    assert polyline.point_along(L_PATH, 1.5) == pytest.approx([1.5, 0.0])
    assert polyline.point_along(L_PATH, 5.0) == pytest.approx([3.0, 2.0])
    assert polyline.point_along(L_PATH, -1.0) == pytest.approx([0.0, 0.0])
    assert polyline.point_along(L_PATH, 99.0) == pytest.approx([3.0, 4.0])
    assert polyline.point_along([[0, 0], [0, 0], [1, 0]], 0.5) == pytest.approx([0.5, 0.0])
