"""nodes/cdr.read against rclpy's own deserializer, on generated messages."""

import array
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message

from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import OccupancyGrid, Odometry, Path
from sensor_msgs.msg import LaserScan
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray, UVCoordinate

from mdp_planner.nodes import cdr

floats = st.floats(allow_nan=True, allow_infinity=True)
f32 = st.floats(width=32, allow_nan=False)
text = st.text(max_size=12)
small = st.integers(0, 4)


def same(ours, theirs, where='msg'):
    """Assert that cdr.read's ``ours`` holds what rclpy deserialized as ``theirs``."""
    if hasattr(theirs, 'get_fields_and_field_types'):
        for field in theirs.get_fields_and_field_types():
            same(getattr(ours, field), getattr(theirs, field), f'{where}.{field}')
    elif isinstance(theirs, (list, tuple)) and theirs and hasattr(theirs[0],
                                                                  'get_fields_and_field_types'):
        assert len(ours) == len(theirs), where
        if isinstance(ours, np.ndarray):  # messages of one number type: one row each
            fields = list(theirs[0].get_fields_and_field_types())
            expect = np.array([[getattr(m, f) for f in fields] for m in theirs])
            np.testing.assert_array_equal(ours, expect, err_msg=where)
        else:
            for i, (a, b) in enumerate(zip(ours, theirs)):
                same(a, b, f'{where}[{i}]')
    elif isinstance(theirs, (array.array, np.ndarray, list, tuple, bytes)):
        np.testing.assert_array_equal(np.asarray(ours).ravel(),
                                      np.asarray(list(theirs)).ravel(), err_msg=where)
    elif isinstance(theirs, float) and math.isnan(theirs):
        assert math.isnan(ours), where
    else:
        assert ours == theirs, where


@st.composite
def markers(draw):
    m = Marker()
    m.header.frame_id = draw(text)
    m.header.stamp.sec = draw(st.integers(-2**31, 2**31 - 1))
    m.header.stamp.nanosec = draw(st.integers(0, 2**32 - 1))
    m.ns, m.text, m.mesh_resource = draw(text), draw(text), draw(text)
    m.id, m.type = draw(st.integers(-2**31, 2**31 - 1)), draw(st.integers(0, 11))
    m.pose.position.x, m.pose.orientation.w, m.scale.z = draw(floats), draw(floats), 0.5
    m.color.r = draw(f32)
    m.frame_locked = draw(st.booleans())
    m.points = [Point(x=draw(floats), y=draw(floats), z=draw(floats))
                for _ in range(draw(small))]
    m.colors = [ColorRGBA(r=draw(f32), a=1.0) for _ in range(draw(small))]
    m.texture_resource = draw(text)
    m.texture.format = draw(text)
    m.texture.data = draw(st.binary(max_size=9))
    m.uv_coordinates = [UVCoordinate(u=draw(f32), v=0.25) for _ in range(draw(small))]
    m.mesh_file.filename = draw(text)
    m.mesh_file.data = draw(st.binary(max_size=5))
    m.mesh_use_embedded_materials = draw(st.booleans())
    return m


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(markers(), max_size=3))
def test_marker_arrays_read_as_rclpy_deserializes_them(items):
    data = serialize_message(MarkerArray(markers=items))
    same(cdr.read(data, MarkerArray), deserialize_message(data, MarkerArray))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(width=32), max_size=40), st.lists(st.floats(width=32), max_size=7),
       text)
def test_scans_odometry_paths_and_grids_too(ranges, intensities, frame):
    scan = LaserScan(ranges=ranges, intensities=intensities)
    scan.header.frame_id = frame
    odom = Odometry(child_frame_id=frame)
    odom.pose.covariance = [float(i) for i in range(36)]
    odom.twist.twist.angular.z = ranges[0] if ranges else 0.0
    path = Path()
    path.header.frame_id = frame
    path.poses = [_pose(i) for i in range(3)]
    grid = OccupancyGrid(data=[int(i) % 128 for i in range(len(ranges))])
    grid.info.width, grid.info.height = len(ranges), 1
    for msg in (scan, odom, path, grid):
        data = serialize_message(msg)
        same(cdr.read(data, type(msg)), deserialize_message(data, type(msg)))


def _pose(i):
    p = PoseStamped()
    p.header.frame_id = 'map'
    p.pose.position.x = float(i)
    p.pose.orientation.w = 1.0
    return p


def test_a_roadmap_of_numbers_is_arrays_not_objects():
    m = Marker(ns='edges', points=[Point(x=1.0, y=2.0), Point(x=3.0, y=4.0)])
    out = cdr.read(serialize_message(MarkerArray(markers=[m])), MarkerArray)
    assert out.markers[0].points.shape == (2, 3)
    np.testing.assert_array_equal(out.markers[0].points[:, :2], [[1, 2], [3, 4]])


@pytest.mark.parametrize('mangle', [lambda b: b[:-9], lambda b: b[:3], lambda b: b + b'\0' * 8,
                                    lambda b: b'\x00\x09' + b[2:],
                                    lambda b: b[:4] + b'\xff\xff\xff\x7f' + b[8:]])
def test_bytes_that_are_not_the_message_raise_cdr_error(mangle):
    m = Marker(ns='nodes', points=[Point(x=1.0)])
    data = serialize_message(MarkerArray(markers=[m]))
    with pytest.raises(cdr.CdrError):
        cdr.read(mangle(data), MarkerArray)
