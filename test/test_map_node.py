"""map_node spun for real: latched map and roadmap, runtime map changes, bad input."""

import time

import numpy as np
import pytest
from conftest import DEFAULT_MAP, MAPS, spin_until
from PIL import Image
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import MarkerArray

from mdp_planner.core.occupancy import MapLoadError, OccupancyGrid
from mdp_planner.core.roadmap import Roadmap
from mdp_planner.nodes.conversions import (grid_to_msg, markers_to_graph, msg_to_grid,
                                           roadmap_to_markers)
from mdp_planner.nodes.parameters import ParameterError
from mdp_planner.nodes.qos import LATCHED
from test_occupancy import ALIAS_BOMB, png_of_one_colour


class Inbox:
    """Collects every message of one topic."""

    def __init__(self, node, msg_type, topic):
        self.messages = []
        self.sub = node.create_subscription(msg_type, topic, self.messages.append, LATCHED)

    @property
    def last(self):
        return self.messages[-1] if self.messages else None


# rcl's /rosout QoS: a late subscriber still gets the last 1000 records (10 s lifespan).
ROSOUT = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Rosout:
    """Records map_node's log lines from /rosout (what ``ros2 topic echo /rosout`` shows)."""

    def __init__(self, node):
        self.records = []
        self.sub = node.create_subscription(Log, '/rosout', self.records.append, ROSOUT)

    def find(self, level, *words, since=0):
        """Messages of map_node at ``level`` (Log.ERROR, ...) holding all words, ``since`` [ns]."""
        return [r.msg for r in self.records if r.name == 'map_node' and r.level == level
                and r.stamp.sec * 10**9 + r.stamp.nanosec >= since
                and all(w in r.msg for w in words)]


def make_map_node(executor, **params):
    from mdp_planner.nodes.map_node import MapNode
    node = MapNode(parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    executor.add_node(node)
    return node


def small_map(tmp_path, name, origin=(0.0, 0.0, 0.0), blocked=False):
    """A 2 m x 2 m map (40 x 40 cells) written as map_server YAML + PGM; returns its path."""
    data = np.full((40, 40), 100 if blocked else 0, np.int8)
    if not blocked:
        data[[0, -1], :] = data[:, [0, -1]] = 100
    return OccupancyGrid(data, 0.05, origin).to_yaml(str(tmp_path / f'{name}.yaml'))


@pytest.fixture
def map_node(executor):
    return make_map_node(executor, n_samples_by_area=False, n_samples=400)


def listener(executor, name='listener'):
    """A plain node on the executor, standing in for any other ROS node."""
    import rclpy
    node = rclpy.create_node(name)
    executor.add_node(node)
    return node


def test_grid_message_round_trip_is_lossless():
    for name in ('tb3_sandbox', 'warehouse'):
        grid = OccupancyGrid.from_yaml(str(MAPS / f'{name}.yaml'))
        back = msg_to_grid(grid_to_msg(grid, 'map', OccupancyGridMsg().header.stamp))
        np.testing.assert_array_equal(back.data, grid.data)
        assert back.resolution == pytest.approx(grid.resolution)
        assert back.origin == pytest.approx(grid.origin)


def test_bad_grid_messages_are_rejected():
    msg = OccupancyGridMsg()
    with pytest.raises(ValueError, match='empty'):
        msg_to_grid(msg)
    msg.info.width, msg.info.height, msg.info.resolution = 3, 2, 0.05
    msg.data = [0] * 5
    with pytest.raises(ValueError, match='5 cells'):
        msg_to_grid(msg)


def test_roadmap_markers_round_trip():
    rng = np.random.default_rng(0)
    nodes = rng.uniform(-5, 5, (50, 2))
    edges = np.unique(np.sort(rng.integers(0, 50, (120, 2)), axis=1), axis=0)
    edges = edges[edges[:, 0] != edges[:, 1]]
    msg = roadmap_to_markers(nodes, edges, 'map', OccupancyGridMsg().header.stamp)
    got_nodes, got_edges = markers_to_graph(msg)
    np.testing.assert_array_equal(got_nodes, nodes)
    np.testing.assert_array_equal(np.unique(got_edges, axis=0), edges)


def test_late_subscriber_gets_latched_map_and_roadmap(executor, map_node):
    # Let map_node publish first; the listener only appears afterwards.
    spin_until(executor, lambda: map_node.roadmap is not None, timeout=20.0)
    assert map_node.roadmap is not None
    node = listener(executor)
    maps = Inbox(node, OccupancyGridMsg, 'map')
    roadmaps = Inbox(node, MarkerArray, 'roadmap')
    assert spin_until(executor, lambda: maps.last and roadmaps.last, timeout=10.0)
    grid = msg_to_grid(maps.last)
    np.testing.assert_array_equal(grid.data, OccupancyGrid.from_yaml(str(DEFAULT_MAP)).data)
    assert maps.last.header.frame_id == 'map'
    nodes, edges = markers_to_graph(roadmaps.last)
    roadmap = Roadmap.from_graph(nodes, edges)
    np.testing.assert_array_equal(roadmap.nodes, map_node.roadmap.nodes)
    np.testing.assert_array_equal(roadmap.edges, map_node.roadmap.edges)
    inflated = grid.inflate(0.2)
    assert inflated.is_free(roadmap.nodes).all()
    assert inflated.segments_free(nodes[edges[:, 0]], nodes[edges[:, 1]]).all()


def test_runtime_map_change_and_bad_file(executor, map_node, tmp_path):
    node = listener(executor, 'listener2')
    maps = Inbox(node, OccupancyGridMsg, 'map')
    assert spin_until(executor, lambda: maps.last is not None, timeout=10.0)
    result = map_node.set_parameters([Parameter('yaml_filename',
                                                value=str(MAPS / 'depot.yaml'))])[0]
    assert result.successful
    assert spin_until(executor, lambda: maps.last.info.width == 604, timeout=10.0)
    depot = len(maps.messages)

    (tmp_path / 'bad.yaml').write_text('image: missing.pgm\nresolution: 0.05\norigin: [0,0,0]\n')
    for bad in ('/nonexistent/map.yaml', str(tmp_path / 'bad.yaml')):
        result = map_node.set_parameters([Parameter('yaml_filename', value=bad)])[0]
        assert not result.successful
        assert 'not found' in result.reason
    spin_until(executor, lambda: len(maps.messages) > depot, timeout=1.0)
    assert len(maps.messages) == depot and maps.last.info.width == 604
    assert map_node.get_parameter('yaml_filename').value == str(MAPS / 'depot.yaml')
    assert map_node.grid.width == 604


def test_truncated_and_malformed_files_are_rejected_and_logged(executor, map_node, tmp_path):
    io = listener(executor, 'listener_bad_files')
    log = Rosout(io)
    (tmp_path / 'short.pgm').write_bytes(b'P5\n40 40\n255\n' + bytes(100))
    (tmp_path / 'short.yaml').write_text(
        'image: short.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n')
    (tmp_path / 'broken.yaml').write_text('image: [unclosed\nresolution: 0.05\n')
    cases = [('yaml_filename', 'short.yaml', 'truncated'),
             ('yaml_filename', 'broken.yaml', 'not valid YAML'),
             ('keepout_filename', 'short.yaml', 'truncated')]
    for name, file, reason in cases:
        path = str(tmp_path / file)
        result = map_node.set_parameters([Parameter(name, value=path)])[0]
        assert not result.successful, (name, file)
        assert result.reason.startswith(name) and reason in result.reason, result.reason
        assert spin_until(executor, lambda: log.find(Log.ERROR, name, path, reason)), \
            f'no logged error for {name}={file}'
    assert map_node.get_parameter('yaml_filename').value == ''
    assert map_node.get_parameter('keepout_filename').value == ''
    # The node still serves the embedded map to whoever subscribes from now on.
    maps = Inbox(listener(executor, 'listener_late'), OccupancyGridMsg, 'map')
    assert spin_until(executor, lambda: maps.last is not None)
    assert len(maps.messages) == 1
    np.testing.assert_array_equal(msg_to_grid(maps.last).data,
                                  OccupancyGrid.from_yaml(str(DEFAULT_MAP)).data)


def test_bad_roadmap_parameters_rejected(executor, map_node):
    assert spin_until(executor, lambda: map_node.roadmap is not None, timeout=20.0)
    before = map_node.roadmap
    roadmaps = Inbox(listener(executor, 'listener_bad_params'), MarkerArray, 'roadmap')
    assert spin_until(executor, lambda: roadmaps.last is not None)
    for name, value in (('n_samples', 0), ('n_samples', -1), ('k_neighbors', 0),
                        ('robot_radius', -0.1), ('connection', 'nearest'),
                        ('max_edge_length', 0.0)):
        result = map_node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful, (name, value)
        assert name in result.reason and str(value) in result.reason, result.reason
    assert map_node.params['n_samples'] == 400
    assert map_node.get_parameter('k_neighbors').value == 10
    spin_until(executor, lambda: len(roadmaps.messages) > 1, timeout=1.0)
    assert len(roadmaps.messages) == 1
    assert map_node.roadmap is before


def test_runtime_seed_change_republishes_a_different_roadmap(executor, map_node):
    roadmaps = Inbox(listener(executor, 'listener_seed'), MarkerArray, 'roadmap')
    assert spin_until(executor, lambda: roadmaps.last is not None, timeout=20.0)
    first, _ = markers_to_graph(roadmaps.last)
    assert map_node.set_parameters([Parameter('seed', value=7)])[0].successful
    assert spin_until(executor, lambda: len(roadmaps.messages) > 1, timeout=20.0)
    nodes, _ = markers_to_graph(roadmaps.last)
    assert map_node.roadmap.meta['seed'] == 7
    assert len(nodes) == 400
    assert not np.array_equal(nodes, first)


def test_runtime_map_change_republishes_the_roadmap(executor, map_node, tmp_path):
    roadmaps = Inbox(listener(executor, 'listener_new_map'), MarkerArray, 'roadmap')
    assert spin_until(executor, lambda: roadmaps.last is not None, timeout=20.0)
    path = small_map(tmp_path, 'room', origin=(30.0, 40.0, 0.0))
    assert map_node.set_parameters([Parameter('yaml_filename', value=path)])[0].successful
    # The embedded map lies around the origin, the new one at (30..32, 40..42) m.
    assert spin_until(executor, lambda: markers_to_graph(roadmaps.last)[0].min() > 29.0,
                      timeout=20.0)
    nodes, edges = markers_to_graph(roadmaps.last)
    inflated = OccupancyGrid.from_yaml(path).inflate(0.2)
    assert len(nodes) == 400 and len(edges) > 0
    assert inflated.is_free(nodes).all()
    assert inflated.segments_free(nodes[edges[:, 0]], nodes[edges[:, 1]]).all()


def test_restart_on_the_same_map_reuses_the_cached_roadmap(executor, tmp_path, monkeypatch):
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
    params = dict(yaml_filename=small_map(tmp_path, 'room'), n_samples_by_area=False,
                  n_samples=300)
    first = make_map_node(executor, **params)
    assert spin_until(executor, lambda: first.roadmap is not None, timeout=20.0)
    files = list((tmp_path / 'cache' / 'mdp_planner' / 'roadmaps').glob('prm_*.npz'))
    assert len(files) == 1
    executor.remove_node(first)
    first.destroy_node()
    # Tamper with the cached roadmap (one edge less): only a node that reads the cache
    # instead of building again can publish it.
    cached = Roadmap.load(files[0])
    assert len(cached.edges) > 1
    Roadmap(cached.nodes, cached.edges[:-1], cached.lengths[:-1], cached.meta).save(files[0])
    second = make_map_node(executor, **params)
    roadmaps = Inbox(listener(executor, 'listener_cache'), MarkerArray, 'roadmap')
    assert spin_until(executor, lambda: roadmaps.last is not None, timeout=20.0)
    nodes, edges = markers_to_graph(roadmaps.last)
    np.testing.assert_array_equal(nodes, cached.nodes)
    np.testing.assert_array_equal(np.unique(edges, axis=0), cached.edges[:-1])
    assert second.roadmap.n_edges == len(cached.edges) - 1


def test_keepout_mask_published(executor, ros):
    from mdp_planner.nodes.map_node import MapNode
    node = MapNode(parameter_overrides=[
        Parameter('yaml_filename', value=str(MAPS / 'depot.yaml')),
        Parameter('keepout_filename', value=str(MAPS / 'depot_keepout.yaml')),
        Parameter('n_samples_by_area', value=False),
        Parameter('n_samples', value=200)])
    executor.add_node(node)
    inbox = Inbox(listener(executor, 'listener3'), OccupancyGridMsg, 'keepout_mask')
    assert spin_until(executor, lambda: inbox.last is not None, timeout=10.0)
    mask = msg_to_grid(inbox.last)
    assert (mask.data == 100).sum() == (OccupancyGrid.from_yaml(
        str(MAPS / 'depot_keepout.yaml')).data == 100).sum()


def test_all_occupied_map_gives_empty_roadmap_and_a_warning(executor, tmp_path):
    io = listener(executor, 'listener4')
    log = Rosout(io)
    inbox = Inbox(io, MarkerArray, 'roadmap')
    since = io.get_clock().now().nanoseconds
    node = make_map_node(executor, yaml_filename=small_map(tmp_path, 'black', blocked=True))
    assert spin_until(executor, lambda: inbox.last is not None, timeout=10.0)
    nodes, edges = markers_to_graph(inbox.last)
    assert len(nodes) == 0 and len(edges) == 0
    assert node.roadmap.n_nodes == 0
    assert spin_until(executor, lambda: log.find(Log.WARN, 'no free space', since=since)), \
        'no logged warning for the all-occupied map'


def test_n_samples_applies_only_when_not_by_area(executor, tmp_path):
    path = small_map(tmp_path, 'room')
    by_area = make_map_node(executor, yaml_filename=path, use_cache=False)
    assert spin_until(executor, lambda: by_area.roadmap is not None, timeout=20.0)
    from mdp_planner.core.roadmap import RoadmapSettings, auto_samples
    assert by_area.get_parameter('n_samples').value == RoadmapSettings.n_samples
    want = auto_samples(OccupancyGrid.from_yaml(path), 0.2, False)
    assert want != RoadmapSettings.n_samples and by_area.roadmap.n_nodes == want
    assert by_area.set_parameters([Parameter('n_samples_by_area', value=False),
                                   Parameter('n_samples', value=500)])[0].successful
    assert spin_until(executor, lambda: by_area.roadmap.n_nodes == 500, timeout=20.0)


def test_auto_sample_count_grows_with_free_area():
    from mdp_planner.core.roadmap import AUTO_RANGE, auto_samples
    small = auto_samples(OccupancyGrid.from_yaml(str(DEFAULT_MAP)), 0.2, False)
    large = auto_samples(OccupancyGrid.from_yaml(str(MAPS / 'warehouse.yaml')), 0.2, False)
    assert AUTO_RANGE[0] <= small < large <= AUTO_RANGE[1]
    assert 500 < small < 1000 and 5000 < large < 9000


def corrupt_png(tmp_path, name='corrupt'):
    """A map whose PNG header is fine but whose pixel data is garbage; returns its YAML."""
    pixels = np.random.default_rng(0).integers(0, 256, (300, 300)).astype(np.uint8)
    Image.fromarray(pixels).save(tmp_path / f'{name}.png')
    raw = bytearray((tmp_path / f'{name}.png').read_bytes())
    for i in range(len(raw) // 3, len(raw) // 3 + 200):
        raw[i] ^= 0x55
    (tmp_path / f'{name}.png').write_bytes(bytes(raw))
    path = tmp_path / f'{name}.yaml'
    path.write_text(f'image: {name}.png\nresolution: 0.05\norigin: [0, 0, 0]\n')
    return str(path)


def test_hostile_map_files_are_rejected_in_the_set_call(executor, map_node, tmp_path):
    maps = Inbox(listener(executor, 'listener_hostile'), OccupancyGridMsg, 'map')
    assert spin_until(executor, lambda: maps.last is not None, timeout=10.0)
    png_of_one_colour(tmp_path / 'bomb.png', 20000, 20000)
    (tmp_path / 'bomb.yaml').write_text('image: bomb.png\nresolution: 0.05\norigin: [0, 0, 0]\n')
    (tmp_path / 'm.pgm').write_bytes(b'P5\n2 2\n255\n' + bytes(4))
    (tmp_path / 'alias.yaml').write_text(
        ALIAS_BOMB + 'image: *i\nresolution: 0.05\norigin: [0, 0, 0]\n')
    (tmp_path / 'mode.yaml').write_text(
        ALIAS_BOMB + 'image: m.pgm\nmode: *i\nresolution: 0.05\norigin: [0, 0, 0]\n')
    (tmp_path / 'tiny.yaml').write_text('image: m.pgm\nresolution: 1e-300\norigin: [0, 0, 0]')
    cases = [('yaml_filename', 'bomb.yaml', 'too large'),
             ('keepout_filename', 'bomb.yaml', 'too large'),
             ('yaml_filename', 'alias.yaml', 'alias bomb'),
             ('yaml_filename', 'mode.yaml', 'alias bomb'),
             ('yaml_filename', 'tiny.yaml', 'resolution must be > 0 and within'),
             ('keepout_filename', 'tiny.yaml', 'resolution must be > 0 and within')]
    for name, file, reason in cases:
        t0 = time.perf_counter()
        result = map_node.set_parameters([Parameter(name, value=str(tmp_path / file))])[0]
        assert time.perf_counter() - t0 < 2.0, (name, file)
        assert not result.successful and reason in result.reason, (name, file, result.reason)
    # A smaller cell limit applies to the next file; the served map stays.
    assert map_node.set_parameters([Parameter('max_map_cells', value=1000)])[0].successful
    depot = str(MAPS / 'depot.yaml')
    result = map_node.set_parameters([Parameter('yaml_filename', value=depot)])[0]
    assert not result.successful and 'more than the limit of 1000' in result.reason
    spin_until(executor, lambda: len(maps.messages) > 1, timeout=1.0)
    assert len(maps.messages) == 1 and map_node.served == ('', '')
    assert map_node.get_parameter('yaml_filename').value == ''
    assert map_node.get_parameter('keepout_filename').value == ''


def test_large_map_is_decoded_off_the_executor_thread(executor, map_node, tmp_path):
    maps = Inbox(listener(executor, 'listener_large'), OccupancyGridMsg, 'map')
    assert spin_until(executor, lambda: maps.last is not None, timeout=10.0)
    pixels = np.full((3000, 3000), 254, np.uint8)
    pixels[::100] = 0
    Image.fromarray(pixels).save(tmp_path / 'large.png')
    path = tmp_path / 'large.yaml'
    path.write_text('image: large.png\nresolution: 0.05\norigin: [0, 0, 0]\n')
    t0 = time.perf_counter()
    assert map_node.set_parameters([Parameter('yaml_filename', value=str(path))])[0].successful
    # The call only checks the YAML and the image header; decoding 9 M cells takes ~1 s.
    assert time.perf_counter() - t0 < 0.3
    assert spin_until(executor, lambda: maps.last.info.width == 3000, timeout=20.0)
    assert map_node.grid.width == 3000 and map_node.served[0] == str(path)
    assert (msg_to_grid(maps.last).data == 100).sum() == (pixels == 0).sum()


def test_decode_failure_keeps_the_old_map_and_resets_the_parameter(executor, map_node, tmp_path):
    io = listener(executor, 'listener_corrupt')
    log, maps = Rosout(io), Inbox(io, OccupancyGridMsg, 'map')
    assert spin_until(executor, lambda: maps.last is not None, timeout=10.0)
    path = corrupt_png(tmp_path)
    # The header is fine, so the set call accepts the file; the decoder then fails.
    assert map_node.set_parameters([Parameter('yaml_filename', value=path)])[0].successful
    assert spin_until(executor, lambda: map_node.get_parameter('yaml_filename').value == '',
                      timeout=10.0)
    assert spin_until(executor, lambda: log.find(Log.ERROR, path, 'not a readable image'))
    spin_until(executor, lambda: len(maps.messages) > 1, timeout=0.5)
    assert len(maps.messages) == 1 and map_node.served == ('', '')
    # It keeps serving requests: a good file afterwards is loaded.
    good = small_map(tmp_path, 'good')
    assert map_node.set_parameters([Parameter('yaml_filename', value=good)])[0].successful
    assert spin_until(executor, lambda: maps.last.info.width == 40, timeout=10.0)


def test_unloadable_map_at_startup_stops_the_node(executor, ros, tmp_path):
    # No silent fall back to the embedded map: the node does not come up.
    with pytest.raises(ParameterError, match='yaml_filename.*not found'):
        make_map_node(executor, yaml_filename='/nonexistent/map.yaml')
    with pytest.raises(ParameterError, match='keepout_filename.*not found'):
        make_map_node(executor, keepout_filename='/nonexistent/mask.yaml')
    with pytest.raises(MapLoadError, match='not a readable image'):
        make_map_node(executor, yaml_filename=corrupt_png(tmp_path))
    with pytest.raises(MapLoadError, match='keepout mask.*not a readable image'):
        make_map_node(executor, keepout_filename=corrupt_png(tmp_path, 'mask'))
