"""map_node like map_server: the load_map service, and a map taken from another node's topic."""

import time

import numpy as np
import pytest
from conftest import MAPS, spin_until
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.srv import LoadMap
from PIL import Image
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from visualization_msgs.msg import MarkerArray

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.nodes.conversions import grid_to_msg, markers_to_graph, msg_to_grid
from mdp_planner.nodes.parameters import ParameterError
from mdp_planner.nodes.qos import LATCHED
from mdp_planner.nodes.validation import check_roadmap_markers
from test_map_node import Inbox, Rosout, corrupt_png, listener, make_map_node, small_map

R = LoadMap.Response


@pytest.fixture
def map_node(executor):
    return make_map_node(executor, n_samples_by_area=False, n_samples=300)


def load_map(executor, client, url, timeout=20.0):
    """Call load_map and spin until the answer; returns the response."""
    assert client.wait_for_service(timeout_sec=5.0)
    future = client.call_async(LoadMap.Request(map_url=url))
    assert spin_until(executor, future.done, timeout=timeout), f'no answer for {url}'
    return future.result()


def load_map_client(node):
    return node.create_client(LoadMap, '/map_node/load_map')


def test_load_map_switches_the_map_and_the_roadmap(executor, map_node):
    io = listener(executor, 'load_map_client')
    maps, roadmaps = Inbox(io, OccupancyGridMsg, 'map'), Inbox(io, MarkerArray, 'roadmap')
    assert spin_until(executor, lambda: maps.last and roadmaps.last, timeout=20.0)
    depot = str(MAPS / 'depot.yaml')
    response = load_map(executor, load_map_client(io), depot)
    assert response.result == R.RESULT_SUCCESS
    want = OccupancyGrid.from_yaml(depot)
    got = msg_to_grid(response.map)
    np.testing.assert_array_equal(got.data, want.data)
    assert got.resolution == pytest.approx(want.resolution)
    assert got.origin == pytest.approx(want.origin)
    assert response.map.header.frame_id == 'map'
    # The answer came after the map was served; the parameter names the served file.
    assert map_node.served[0] == depot and map_node.grid.width == 604
    assert map_node.get_parameter('yaml_filename').value == depot
    assert spin_until(executor, lambda: maps.last.info.width == 604)
    np.testing.assert_array_equal(msg_to_grid(maps.last).data, want.data)
    # The roadmap follows the map: its milestones lie in depot's free space.
    inflated = want.inflate(0.2)
    assert spin_until(executor, lambda: inflated.is_free(
        markers_to_graph(roadmaps.last)[0]).all(), timeout=20.0)
    assert check_roadmap_markers(roadmaps.last, 'map') is None
    nodes, edges = markers_to_graph(roadmaps.last)
    assert len(nodes) == 300 and len(edges) > 0
    assert inflated.segments_free(nodes[edges[:, 0]], nodes[edges[:, 1]]).all()


def test_load_map_failures_answer_map_server_codes(executor, map_node, tmp_path):
    io = listener(executor, 'load_map_failures')
    log, maps = Rosout(io), Inbox(io, OccupancyGridMsg, 'map')
    assert spin_until(executor, lambda: maps.last is not None)
    client = load_map_client(io)
    (tmp_path / 'short.pgm').write_bytes(b'P5\n40 40\n255\n' + bytes(100))
    (tmp_path / 'short.yaml').write_text('image: short.pgm\nresolution: 0.05\norigin: [0, 0, 0]')
    (tmp_path / 'noimage.yaml').write_text('image: gone.pgm\nresolution: 0.05\norigin: [0, 0, 0]')
    (tmp_path / 'm.pgm').write_bytes(b'P5\n2 2\n255\n' + bytes(4))
    (tmp_path / 'negative.yaml').write_text('image: m.pgm\nresolution: -0.05\norigin: [0, 0, 0]')
    (tmp_path / 'origin.yaml').write_text('image: m.pgm\nresolution: 0.05\norigin: [0, 0]')
    (tmp_path / 'broken.yaml').write_text('image: [unclosed\nresolution: 0.05\n')
    cases = [('/nonexistent/map.yaml', R.RESULT_MAP_DOES_NOT_EXIST, 'not found'),
             ('', R.RESULT_MAP_DOES_NOT_EXIST, 'empty map_url'),
             (str(tmp_path / 'noimage.yaml'), R.RESULT_MAP_DOES_NOT_EXIST, 'not found'),
             (corrupt_png(tmp_path), R.RESULT_INVALID_MAP_DATA, 'not a readable image'),
             (str(tmp_path / 'short.yaml'), R.RESULT_INVALID_MAP_DATA, 'truncated'),
             (str(tmp_path / 'negative.yaml'), R.RESULT_INVALID_MAP_METADATA, 'resolution'),
             (str(tmp_path / 'origin.yaml'), R.RESULT_INVALID_MAP_METADATA, 'origin'),
             (str(tmp_path / 'broken.yaml'), R.RESULT_INVALID_MAP_METADATA, 'not valid YAML')]
    for url, code, reason in cases:
        response = load_map(executor, client, url)
        assert response.result == code, (url, response.result)
        assert response.map.info.width == 0, url
        assert spin_until(executor, lambda: log.find(
            Log.ERROR, 'load_map', f'result {code}', reason, 'still serving')), url
    # Nothing changed, and the node keeps serving: the next good file is loaded.
    spin_until(executor, lambda: len(maps.messages) > 1, timeout=0.5)
    assert len(maps.messages) == 1 and map_node.served == ('', '')
    assert map_node.get_parameter('yaml_filename').value == ''
    good = small_map(tmp_path, 'good')
    response = load_map(executor, client, good)
    assert response.result == R.RESULT_SUCCESS and response.map.info.width == 40
    assert spin_until(executor, lambda: maps.last.info.width == 40)
    assert map_node.get_parameter('yaml_filename').value == good
    # As map_server does, loading the served file again reads it again (it may have changed).
    small_map(tmp_path, 'good', blocked=True)
    response = load_map(executor, client, good)
    assert response.result == R.RESULT_SUCCESS and (msg_to_grid(response.map).data == 100).all()
    assert spin_until(executor, lambda: (msg_to_grid(maps.last).data == 100).all())


def test_load_map_waits_for_the_decoder_without_blocking_the_executor(executor, map_node,
                                                                      tmp_path):
    io = listener(executor, 'load_map_large')
    ticks = []
    io.create_timer(0.02, lambda: ticks.append(time.monotonic()))
    # 9 M colour pixels take ~1 s to decode (the chunked RGB path), ~0.6 s to write.
    pixels = np.full((3000, 3000, 3), 254, np.uint8)
    pixels[::100] = 0
    Image.fromarray(pixels).save(tmp_path / 'large.png')
    path = tmp_path / 'large.yaml'
    path.write_text('image: large.png\nresolution: 0.05\norigin: [0, 0, 0]\n')
    client = load_map_client(io)
    assert client.wait_for_service(timeout_sec=5.0)
    t0 = time.monotonic()
    future = client.call_async(LoadMap.Request(map_url=str(path)))
    assert spin_until(executor, future.done, timeout=30.0)
    elapsed = time.monotonic() - t0
    assert future.result().result == R.RESULT_SUCCESS
    assert future.result().map.info.width == 3000 and map_node.grid.width == 3000
    # Another node's 50 Hz timer on the same executor kept firing during the decode.
    during = np.array([t for t in ticks if t0 <= t <= t0 + elapsed])
    gaps = np.diff(np.concatenate([[t0], during, [t0 + elapsed]]))
    assert gaps.max() < 0.5 * elapsed, (elapsed, gaps.max())


# ---------------------------------------------------------------------- map from a topic
def room(origin=(0.0, 0.0), size=40):
    """A walled square room of ``size`` cells at 0.05 m, its corner at ``origin`` [m]."""
    data = np.zeros((size, size), np.int8)
    data[[0, -1], :] = data[:, [0, -1]] = 100
    return OccupancyGrid(data, 0.05, (origin[0], origin[1], 0.0))


class Slam:
    """Stands in for a SLAM node or Nav2's map_server: publishes a latched map."""

    def __init__(self, executor, topic='map'):
        self.node = listener(executor, 'test_slam')
        self.pub = self.node.create_publisher(OccupancyGridMsg, topic, LATCHED)

    def publish(self, grid=None, msg=None):
        msg = msg or grid_to_msg(grid, 'map', self.node.get_clock().now().to_msg())
        self.pub.publish(msg)


def topic_map_node(executor, **params):
    return make_map_node(executor, map_source='topic', n_samples_by_area=False,
                         n_samples=200, use_cache=False, **params)


def in_region(msg, x0, y0, size=2.0):
    nodes, _ = markers_to_graph(msg)
    return len(nodes) > 0 and bool(((nodes >= (x0, y0)) & (nodes <= (x0 + size, y0 + size)))
                                   .all())


def test_map_from_a_topic_builds_the_roadmap_and_rebuilds_it(executor):
    node = topic_map_node(executor, min_rebuild_period=0.0, max_map_cells=10_000)
    slam = Slam(executor)
    io = listener(executor, 'topic_listener')
    log, roadmaps = Rosout(io), Inbox(io, MarkerArray, 'roadmap')
    slam.publish(room())
    assert spin_until(executor, lambda: roadmaps.last is not None, timeout=20.0)
    assert in_region(roadmaps.last, 0.0, 0.0) and check_roadmap_markers(roadmaps.last) is None
    nodes, edges = markers_to_graph(roadmaps.last)
    inflated = room().inflate(0.2)
    assert len(nodes) == 200 and inflated.is_free(nodes).all()
    assert inflated.segments_free(nodes[edges[:, 0]], nodes[edges[:, 1]]).all()
    # map_node only listens on map: the test node is its one publisher.
    publishers = {p.node_name for p in io.get_publishers_info_by_topic('/map')}
    assert publishers == {'test_slam'}
    assert node.map_pub is None
    # The same map again (SLAM republishes) costs no rebuild; a changed map does.
    slam.publish(room())
    spin_until(executor, lambda: len(roadmaps.messages) > 1, timeout=1.0)
    assert len(roadmaps.messages) == 1 and node.maps_received == 1
    slam.publish(room((30.0, 40.0)))
    assert spin_until(executor, lambda: in_region(roadmaps.last, 30.0, 40.0), timeout=20.0)
    assert node.maps_received == 2
    # Malformed maps are dropped with the reason; the roadmap stays.
    count = len(roadmaps.messages)
    short = grid_to_msg(room(), 'map', io.get_clock().now().to_msg())
    short.data = short.data[:-1]
    foreign = grid_to_msg(room(), 'odom', io.get_clock().now().to_msg())
    large = grid_to_msg(room(size=101), 'map', io.get_clock().now().to_msg())
    bad_value = grid_to_msg(room(), 'map', io.get_clock().now().to_msg())
    bad_value.data[5] = 101
    reasons = ['data length mismatch', 'foreign frame', 'map too large', 'out of range']
    for msg, reason in zip((short, foreign, large, bad_value), reasons):
        slam.publish(msg=msg)
        assert spin_until(executor, lambda: log.find(Log.WARN, 'dropped map', reason)), reason
    assert node.maps_dropped == 4
    spin_until(executor, lambda: len(roadmaps.messages) > count, timeout=0.5)
    assert len(roadmaps.messages) == count and in_region(roadmaps.last, 30.0, 40.0)
    # load_map is for file maps: refused with the reason.
    response = load_map(executor, load_map_client(io), str(MAPS / 'depot.yaml'))
    assert response.result == R.RESULT_UNDEFINED_FAILURE
    assert spin_until(executor, lambda: log.find(Log.ERROR, 'map_source is topic'))


def test_a_map_updating_at_10_hz_is_rebuilt_at_most_every_period(executor):
    topic_map_node(executor, min_rebuild_period=1.0)
    slam = Slam(executor)
    io = listener(executor, 'coalesce_listener')
    roadmaps = Inbox(io, MarkerArray, 'roadmap')
    arrivals = []
    io.create_subscription(MarkerArray, 'roadmap', lambda m: arrivals.append(time.monotonic()),
                           LATCHED)
    slam.publish(room())
    assert spin_until(executor, lambda: roadmaps.last is not None, timeout=20.0)
    for i in range(1, 6):  # five new maps in half a second: only the last is built
        slam.publish(room((10.0 * i, 0.0)))
        spin_until(executor, lambda: False, timeout=0.1)
    assert spin_until(executor, lambda: in_region(roadmaps.last, 50.0, 0.0), timeout=20.0)
    spin_until(executor, lambda: len(roadmaps.messages) > 2, timeout=1.5)
    assert len(roadmaps.messages) == 2
    assert all(check_roadmap_markers(m, 'map') is None for m in roadmaps.messages)
    assert arrivals[1] - arrivals[0] > 0.7  # one period (1 s) between the two builds


def test_conflicting_map_source_parameters_stop_the_node(executor, ros):
    with pytest.raises(ParameterError, match='yaml_filename.*empty while map_source is topic'):
        make_map_node(executor, map_source='topic', yaml_filename=str(MAPS / 'depot.yaml'))
    with pytest.raises(ParameterError, match='map_topic.*publishes roadmap'):
        make_map_node(executor, map_source='topic', map_topic='roadmap')
    with pytest.raises(ParameterError, match='map_source'):
        make_map_node(executor, map_source='slam')


def test_clearing_the_keepout_mask_publishes_an_empty_grid(executor):
    node = make_map_node(executor, yaml_filename=str(MAPS / 'depot.yaml'),
                         keepout_filename=str(MAPS / 'depot_keepout.yaml'),
                         n_samples_by_area=False, n_samples=200)
    masks = Inbox(listener(executor, 'keepout_listener'), OccupancyGridMsg, 'keepout_mask')
    assert spin_until(executor, lambda: masks.last is not None and masks.last.info.width > 0)
    assert node.set_parameters([Parameter('keepout_filename', value='')])[0].successful
    # planner_node reads an empty grid on the latched topic as "no mask" (a stale mask
    # would otherwise stay latched for every late subscriber).
    assert spin_until(executor, lambda: masks.last.info.width == 0)
    assert node.keepout is None and node.served == (str(MAPS / 'depot.yaml'), '')
