"""map_node spun for real: latched map and roadmap, runtime map changes, bad input."""

import numpy as np
import pytest
from conftest import DEFAULT_MAP, MAPS, spin_until
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from rclpy.parameter import Parameter
from visualization_msgs.msg import MarkerArray

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.roadmap import Roadmap
from mdp_planner.nodes.conversions import (grid_to_msg, markers_to_graph, msg_to_grid,
                                           roadmap_to_markers)
from mdp_planner.nodes.qos import LATCHED


class Inbox:
    """Collects every message of one topic."""

    def __init__(self, node, msg_type, topic):
        self.messages = []
        self.sub = node.create_subscription(msg_type, topic, self.messages.append, LATCHED)

    @property
    def last(self):
        return self.messages[-1] if self.messages else None


@pytest.fixture
def map_node(executor):
    from mdp_planner.nodes.map_node import MapNode
    node = MapNode(parameter_overrides=[Parameter('n_samples', value=400)])
    executor.add_node(node)
    return node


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


def test_bad_roadmap_parameters_rejected(map_node):
    for name, value in (('n_samples', -1), ('k_neighbors', 0), ('robot_radius', -0.1),
                        ('connection', 'nearest'), ('max_edge_length', 0.0)):
        result = map_node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful, name
        assert name in result.reason or 'range' in result.reason
    assert map_node.params['n_samples'] == 400


def test_keepout_mask_published(executor, ros):
    from mdp_planner.nodes.map_node import MapNode
    node = MapNode(parameter_overrides=[
        Parameter('yaml_filename', value=str(MAPS / 'depot.yaml')),
        Parameter('keepout_filename', value=str(MAPS / 'depot_keepout.yaml')),
        Parameter('n_samples', value=200)])
    executor.add_node(node)
    inbox = Inbox(listener(executor, 'listener3'), OccupancyGridMsg, 'keepout_mask')
    assert spin_until(executor, lambda: inbox.last is not None, timeout=10.0)
    mask = msg_to_grid(inbox.last)
    assert (mask.data == 100).sum() == (OccupancyGrid.from_yaml(
        str(MAPS / 'depot_keepout.yaml')).data == 100).sum()


def test_all_occupied_map_gives_empty_roadmap(executor, tmp_path):
    from mdp_planner.nodes.map_node import MapNode
    (tmp_path / 'black.pgm').write_bytes(b'P5\n8 8\n255\n' + bytes(64))
    (tmp_path / 'black.yaml').write_text(
        'image: black.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n'
        'occupied_thresh: 0.65\nfree_thresh: 0.25\n')
    node = MapNode(parameter_overrides=[
        Parameter('yaml_filename', value=str(tmp_path / 'black.yaml'))])
    executor.add_node(node)
    inbox = Inbox(listener(executor, 'listener4'), MarkerArray, 'roadmap')
    assert spin_until(executor, lambda: inbox.last is not None, timeout=10.0)
    nodes, edges = markers_to_graph(inbox.last)
    assert len(nodes) == 0 and len(edges) == 0


def test_auto_sample_count_grows_with_free_area():
    from mdp_planner.nodes.map_node import AUTO_RANGE, auto_samples
    small = auto_samples(OccupancyGrid.from_yaml(str(DEFAULT_MAP)), 0.2, False)
    large = auto_samples(OccupancyGrid.from_yaml(str(MAPS / 'warehouse.yaml')), 0.2, False)
    assert AUTO_RANGE[0] <= small < large <= AUTO_RANGE[1]
    assert 500 < small < 1000 and 5000 < large < 9000
