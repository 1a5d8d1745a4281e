"""Tests of the probabilistic roadmap (mdp_planner.core.roadmap) and the generated maps."""

import logging
import sys

import numpy as np
import pytest
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from conftest import MAPS, REAL_MAPS
from mdp_planner.core import maps, roadmap as roadmap_module
from mdp_planner.core.occupancy import LETHAL_THRESHOLD, OccupancyGrid
from mdp_planner.core.roadmap import Roadmap, build_prm, narrow_cells, prm_star_k

RADIUS = 0.2  # [m]


# ---------------------------------------------------------------------- references
def cells_too_close(raw, cells, radius, allow_unknown=False):
    """Independent of inflate(): does each cell centre lie within radius of a blocked centre?"""
    blocked = raw.data >= LETHAL_THRESHOLD
    if not allow_unknown:
        blocked |= raw.data < 0
    rows, cols = np.nonzero(blocked)
    if len(rows) == 0:
        return np.zeros(len(cells), dtype=bool)
    tree = cKDTree(np.stack([cols, rows], axis=1).astype(float))
    d, _ = tree.query(cells.astype(float), distance_upper_bound=radius / raw.resolution + 1e-9)
    return d <= radius / raw.resolution + 1e-9


def dense_cells(raw, p, q, step=0.25):
    """Cells (col, row) of points every ``step`` cells along each segment p[i] -> q[i]."""
    assert raw.origin[2] == 0.0
    a = (p - raw.origin[:2]) / raw.resolution
    b = (q - raw.origin[:2]) / raw.resolution
    n = np.ceil(np.linalg.norm(b - a, axis=1) / step).astype(np.int64) + 1
    seg = np.repeat(np.arange(len(a)), n + 1)
    t = (np.arange(len(seg)) - np.repeat(np.cumsum(n + 1) - (n + 1), n + 1)) / n[seg]
    pts = a[seg] + t[:, None] * (b - a)[seg]
    return seg, np.floor(pts).astype(np.int64)


def assert_roadmap_valid(raw, rm, radius=RADIUS, allow_unknown=False):
    """Every node free and every edge free at a quarter cell, by an independent check."""
    n = rm.n_nodes
    assert rm.nodes.shape == (n, 2) and rm.nodes.dtype == np.float64
    assert rm.edges.dtype == np.int64 and rm.edges.shape == (rm.n_edges, 2)
    assert (rm.edges[:, 0] < rm.edges[:, 1]).all()
    assert len(np.unique(rm.edges, axis=0)) == rm.n_edges
    assert rm.edges.min(initial=0) >= 0 and rm.edges.max(initial=0) < max(n, 1)
    d = rm.nodes[rm.edges[:, 1]] - rm.nodes[rm.edges[:, 0]]
    np.testing.assert_allclose(rm.lengths, np.linalg.norm(d, axis=1))
    seg, cells = dense_cells(raw, rm.nodes[rm.edges[:, 0]], rm.nodes[rm.edges[:, 1]])
    node_cells = np.floor((rm.nodes - raw.origin[:2]) / raw.resolution).astype(np.int64)
    cells = np.concatenate([cells, node_cells])
    inside = ((cells[:, 0] >= 0) & (cells[:, 0] < raw.width)
              & (cells[:, 1] >= 0) & (cells[:, 1] < raw.height))
    assert inside.all(), 'a node or edge leaves the map'
    uniq, inverse = np.unique(cells[:, 1] * raw.width + cells[:, 0], return_inverse=True)
    bad = cells_too_close(raw, np.stack([uniq % raw.width, uniq // raw.width], axis=1),
                          radius, allow_unknown)[inverse]
    assert not bad[len(seg):].any(), f'{bad[len(seg):].sum()} nodes in inflated obstacles'
    assert not bad[:len(seg)].any(), f'{len(np.unique(seg[bad[:len(seg)]]))} edges collide'


def query_success(raw, rm, pairs=300, seed=7, radius=RADIUS):
    """Share of random start/goal pairs in one free region (4-connected) the roadmap joins."""
    from scipy import ndimage
    inflated = raw.inflate(radius)
    labels, _ = ndimage.label(inflated.free_mask())
    flat = labels.ravel()
    free = np.flatnonzero(flat)
    rng = np.random.default_rng(seed)
    a, b = free[rng.integers(0, len(free), (2, 4 * pairs))]
    same = flat[a] == flat[b]
    a, b = a[same][:pairs], b[same][:pairs]
    w = raw.width
    pts = inflated.cell_to_world(np.stack([np.r_[a, b] % w, np.r_[a, b] // w], axis=1))
    joined, ids = rm.connect(pts, inflated)
    comp = joined.components()
    deg = joined.degree()
    s, g = ids[:len(a)], ids[len(a):]
    return float(np.mean((comp[s] == comp[g]) & (deg[s] > 0) & (deg[g] > 0)))


@pytest.fixture(scope='module')
def real_maps():
    return {name: OccupancyGrid.from_yaml(str(MAPS / f'{name}.yaml')) for name in REAL_MAPS}


# ---------------------------------------------------------------------- correctness
@pytest.mark.parametrize('name', REAL_MAPS)
def test_real_map_nodes_and_edges_are_free(real_maps, name):
    raw = real_maps[name]
    rm = build_prm(raw, 3000 if name == 'warehouse' else 1500, seed=1)
    assert rm.n_nodes == (3000 if name == 'warehouse' else 1500)
    assert rm.n_edges > 3 * rm.n_nodes
    assert_roadmap_valid(raw, rm)


@pytest.mark.parametrize('sampler', roadmap_module.SAMPLERS)
def test_generated_maps_nodes_and_edges_are_free(sampler):
    for raw in (maps.rooms_and_doors(rows=2, cols=3, seed=3),
                maps.random_rectangles(15.0, 10.0, 0.05, fill=0.3, seed=4),
                maps.split_by_wall(door_width=0.7)):
        rm = build_prm(raw, 800, seed=2, sampler=sampler, connection='prm_star')
        assert rm.n_nodes == 800
        assert_roadmap_valid(raw, rm)


def test_unknown_is_never_crossed_unless_allowed():
    raw = maps.split_by_wall(door_width=0.0, wall_value=-1)  # the middle wall is unknown
    strict = build_prm(raw, 600, seed=0)
    assert_roadmap_valid(raw, strict)
    assert len(np.unique(strict.components())) == 2
    loose = build_prm(raw, 600, seed=0, allow_unknown=True)
    assert_roadmap_valid(raw, loose, allow_unknown=True)
    assert len(np.unique(loose.components())) == 1
    x_wall = raw.width * raw.resolution / 2.0
    xs = loose.nodes[loose.edges][:, :, 0]
    assert ((xs.min(axis=1) < x_wall) & (xs.max(axis=1) > x_wall)).any()
    with pytest.raises(AssertionError):
        assert_roadmap_valid(raw, loose)  # the reference itself must see those edges


def test_reference_check_catches_a_bad_edge():
    raw = maps.split_by_wall(door_width=0.0)
    y = raw.height * raw.resolution / 2.0
    bad = Roadmap.from_graph([[1.0, y], [9.0, y]], [[0, 1]])
    with pytest.raises(AssertionError):
        assert_roadmap_valid(raw, bad)


# ---------------------------------------------------------------------- behaviour
def test_same_seed_same_roadmap_different_seed_different():
    raw = maps.rooms_and_doors(rows=2, cols=2, seed=1)
    for sampler in roadmap_module.SAMPLERS:
        a = build_prm(raw, 500, seed=5, sampler=sampler)
        b = build_prm(raw, 500, seed=5, sampler=sampler)
        c = build_prm(raw, 500, seed=6, sampler=sampler)
        assert np.array_equal(a.nodes, b.nodes) and np.array_equal(a.edges, b.edges)
        assert np.array_equal(a.lengths, b.lengths)
        assert not np.array_equal(a.nodes, c.nodes)


def test_one_door_connects_both_rooms():
    raw = maps.split_by_wall(10.0, 6.0, 0.05, door_width=0.7)
    inflated = raw.inflate(RADIUS)
    for seed in range(5):
        rm = build_prm(raw, 400, robot_radius=RADIUS, seed=seed)
        joined, ids = rm.connect([[2.0, 1.5], [8.0, 4.5]], inflated)
        comp = joined.components()
        assert comp[ids[0]] == comp[ids[1]]
        dist = csgraph.dijkstra(joined.csr(), indices=ids[0])[ids[1]]
        assert 6.0 < dist < 9.0


def test_wall_split_gives_two_components_and_query_fails_cleanly():
    raw = maps.split_by_wall(door_width=0.0)
    rm = build_prm(raw, 500, seed=0)
    labels = rm.components()
    assert len(np.unique(labels)) == 2
    x_wall = raw.width * raw.resolution / 2.0
    left = rm.nodes[:, 0] < x_wall
    assert len(np.unique(labels[left])) == 1 and len(np.unique(labels[~left])) == 1
    joined, ids = rm.connect([[2.0, 3.0], [8.0, 3.0]], raw.inflate(RADIUS))
    comp = joined.components()
    assert comp[ids[0]] != comp[ids[1]]
    assert np.isinf(csgraph.dijkstra(joined.csr(), indices=ids[0])[ids[1]])


def test_rooms_and_doors_queries_succeed_at_2000():
    uniform = []
    for seed in range(6):
        raw = maps.rooms_and_doors(rows=4, cols=6, room_size=5.0, door_width=0.7, seed=seed)
        assert query_success(raw, build_prm(raw, 2000, seed=seed)) >= 0.99
        uniform.append(query_success(raw, build_prm(raw, 2000, seed=seed, sampler='uniform')))
    # Uniform sampling alone leaves some of these buildings in pieces (why the sampler
    # exists): this checks that the test can fail.
    assert min(uniform) < 0.9


def test_narrow_cells_finds_the_door_not_the_room():
    raw = maps.split_by_wall(10.0, 6.0, 0.05, wall_thickness=0.2, door_width=0.7)
    blocked = raw.inflate(RADIUS).blocked()
    cells = narrow_cells(blocked, 1.0 / 0.05)
    mask = np.zeros(blocked.size, dtype=bool)
    mask[cells] = True
    mask = mask.reshape(blocked.shape)
    assert not (mask & blocked).any()
    rows, cols = np.nonzero(mask)
    assert len(rows) > 20
    # All narrow cells sit at the door (x = 5 m, y = 3 m), none in the open rooms.
    assert np.abs(cols * 0.05 - 5.0).max() < 1.0 and np.abs(rows * 0.05 - 3.0).max() < 1.0


def test_connect_joins_visible_nodes_only():
    raw = maps.split_by_wall(door_width=0.0)
    inflated = raw.inflate(RADIUS)
    rm = build_prm(raw, 400, seed=3)
    points = np.array([[2.0, 3.0], [8.0, 3.0], [5.0, 3.0], [-1.0, 0.0]])  # wall, outside
    joined, ids = rm.connect(points, inflated, k=7)
    assert joined.n_nodes == rm.n_nodes + 4 and ids.tolist() == list(range(400, 404))
    deg = joined.degree()
    assert deg[ids].tolist() == [7, 7, 0, 0]
    new = joined.edges[rm.n_edges:]
    assert (new[:, 1] >= rm.n_nodes).all() and (new[:, 0] < rm.n_nodes).all()
    # The points in the wall and outside have no edge; check the rest independently.
    assert_roadmap_valid(raw, Roadmap(joined.nodes[:-2], joined.edges, joined.lengths))
    x_wall = raw.width * raw.resolution / 2.0
    attached = new[np.isin(new[:, 1], ids[:1]), 0]
    assert (rm.nodes[attached, 0] < x_wall).all()
    # The original roadmap is unchanged.
    assert rm.n_nodes == 400


def test_connect_finds_nodes_beyond_the_k_nearest():
    """A point whose k nearest nodes are all behind a wall still reaches one it sees."""
    data = np.zeros((40, 80), np.int8)
    data[:, 40] = 100
    grid = OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0))
    nodes = np.array([[4.2 + 0.01 * i, 2.0] for i in range(30)] + [[1.0, 2.0]])
    rm = Roadmap.from_graph(nodes, np.zeros((0, 2), np.int64))
    joined, ids = rm.connect([[3.9, 2.0]], grid, k=3)
    assert joined.degree()[ids[0]] == 1
    assert joined.edges[-1].tolist() == [30, 31]


def test_components_are_bridged_beyond_the_k_nearest():
    """Two tight clusters whose k nearest are all their own: the bridge step joins them."""
    grid = OccupancyGrid(np.zeros((40, 40), np.int8), 0.1, (0.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    nodes = np.concatenate([rng.uniform(0.9, 1.1, (6, 2)), rng.uniform(2.9, 3.1, (6, 2))])
    tree = cKDTree(nodes)
    edges = roadmap_module._candidate_edges(tree, 2, np.inf, len(nodes))
    assert len(np.unique(Roadmap.from_graph(nodes, edges).components())) == 2
    joined = roadmap_module._bridge_components(tree, edges, 6, np.inf, grid, False)
    assert len(np.unique(Roadmap.from_graph(nodes, joined).components())) == 1
    assert set(map(tuple, edges.tolist())) <= set(map(tuple, joined.tolist()))
    # A wall between them: nothing to bridge, nothing added.
    walled = np.zeros((40, 40), np.int8)
    walled[:, 20] = 100
    wall = OccupancyGrid(walled, 0.1, (0.0, 0.0, 0.0))
    assert np.array_equal(roadmap_module._bridge_components(tree, edges, 6, np.inf, wall,
                                                            False), edges)


def test_prm_star_and_max_edge_length():
    raw = maps.random_rectangles(10.0, 10.0, 0.05, fill=0.2, seed=1)
    knn = build_prm(raw, 1000, k=5, seed=0, sampler='uniform')
    star = build_prm(raw, 1000, k=5, seed=0, sampler='uniform', connection='prm_star')
    assert prm_star_k(1000) == 29
    assert star.n_edges > 3 * knn.n_edges
    short = build_prm(raw, 1000, seed=0, max_edge_length=0.25)
    assert short.n_edges > 0 and short.lengths.max() <= 0.25
    assert knn.degree().max() <= 5 * 3  # k out + a bounded number of in-links in 2-D


def test_from_graph_normalises_edges():
    nodes = np.array([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0]])
    rm = Roadmap.from_graph(nodes, [[1, 0], [0, 1], [2, 2], [2, 1], [1, 2], [0, 2]])
    assert rm.edges.tolist() == [[0, 1], [0, 2], [1, 2]]
    np.testing.assert_allclose(rm.lengths, [5.0, 10.0, 5.0])
    csr = rm.csr()
    assert (csr != csr.T).nnz == 0 and csr[0, 2] == 10.0
    assert rm.components().tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match='out of range'):
        Roadmap.from_graph(nodes, [[0, 3]])


def test_to_networkx_is_the_same_graph(monkeypatch):
    import networkx as nx
    raw = maps.split_by_wall(10.0, 6.0, 0.05, door_width=0.0)
    rm = build_prm(raw, 400, robot_radius=RADIUS, seed=3)
    g = rm.to_networkx()
    assert g.number_of_nodes() == rm.n_nodes and g.number_of_edges() == rm.n_edges
    assert sorted(sorted(e) for e in g.edges) == rm.edges.tolist()
    assert np.array_equal([g.nodes[i]['pos'] for i in range(rm.n_nodes)], rm.nodes)
    assert [g.edges[i, j]['weight'] for i, j in rm.edges.tolist()] == rm.lengths.tolist()
    assert nx.number_connected_components(g) == len(np.unique(rm.components())) == 2
    ours = csgraph.dijkstra(rm.csr(), indices=0)
    theirs = nx.single_source_dijkstra_path_length(g, 0)
    reached = np.flatnonzero(np.isfinite(ours))
    assert sorted(theirs) == reached.tolist()
    np.testing.assert_allclose([theirs[i] for i in reached], ours[reached], atol=1e-9)
    monkeypatch.setitem(sys.modules, 'networkx', None)  # as if it were not installed
    with pytest.raises(ImportError, match='pip install networkx'):
        rm.to_networkx()


def test_save_load_round_trip(tmp_path):
    raw = maps.rooms_and_doors(rows=1, cols=2, seed=0)
    rm = build_prm(raw, 300, seed=1)
    path = tmp_path / 'rm.npz'
    rm.save(path)
    back = Roadmap.load(path)
    for name in ('nodes', 'edges', 'lengths'):
        assert np.array_equal(getattr(rm, name), getattr(back, name))
    assert back.meta == rm.meta and back.meta['n_samples'] == 300
    (tmp_path / 'junk.npz').write_bytes(b'not a zip')
    with pytest.raises(ValueError):
        Roadmap.load(tmp_path / 'junk.npz')


def test_cache_hit_miss_and_corrupt_file(tmp_path, monkeypatch, caplog):
    raw = maps.rooms_and_doors(rows=1, cols=2, seed=0)
    first = build_prm(raw, 300, seed=1, cache=True, cache_dir=str(tmp_path))
    files = list(tmp_path.glob('*.npz'))
    assert len(files) == 1

    def no_build(*args, **kwargs):
        raise AssertionError('cache hit expected')
    monkeypatch.setattr(roadmap_module, '_build', no_build)
    again = build_prm(raw, 300, seed=1, cache=True, cache_dir=str(tmp_path))
    assert np.array_equal(first.nodes, again.nodes) and np.array_equal(first.edges, again.edges)
    monkeypatch.undo()
    # Another parameter or another map is another entry.
    build_prm(raw, 300, seed=2, cache=True, cache_dir=str(tmp_path))
    other = maps.rooms_and_doors(rows=1, cols=2, seed=1)
    build_prm(other, 300, seed=1, cache=True, cache_dir=str(tmp_path))
    assert len(list(tmp_path.glob('*.npz'))) == 3
    files[0].write_bytes(b'truncated')
    with caplog.at_level(logging.WARNING, logger='mdp_planner.core.roadmap'):
        rebuilt = build_prm(raw, 300, seed=1, cache=True, cache_dir=str(tmp_path))
    assert 'unreadable roadmap cache' in caplog.text
    assert np.array_equal(rebuilt.edges, first.edges)
    assert Roadmap.load(files[0]).n_nodes == 300


def test_cache_keeps_the_most_recently_used(tmp_path, monkeypatch):
    monkeypatch.setattr(roadmap_module, 'CACHE_MAX_FILES', 2)
    raw = maps.split_by_wall(2.0, 2.0, 0.1, wall_thickness=0.2)
    for seed in range(4):
        build_prm(raw, 20, seed=seed, cache=True, cache_dir=str(tmp_path))
    assert len(list(tmp_path.glob('prm_*.npz'))) == 2
    unwritable = tmp_path / 'file'
    unwritable.write_text('not a directory')
    assert build_prm(raw, 20, cache=True, cache_dir=str(unwritable)).n_nodes == 20


def test_default_cache_dir_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path))
    assert roadmap_module.default_cache_dir() == str(tmp_path / 'mdp_planner' / 'roadmaps')


@pytest.mark.parametrize('kwargs, match', [
    ({'n_samples': 0}, 'n_samples'), ({'n_samples': -5}, 'n_samples'),
    ({'n_samples': 2.5}, 'n_samples'), ({'n_samples': True}, 'n_samples'),
    ({'k': 0}, 'k'), ({'robot_radius': -0.1}, 'robot_radius'),
    ({'robot_radius': float('nan')}, 'robot_radius'), ({'seed': -1}, 'seed'),
    ({'connection': 'radius'}, 'connection'), ({'sampler': 'sobol'}, 'sampler'),
    ({'max_edge_length': 0.0}, 'max_edge_length'), ({'max_edge_length': -1}, 'max_edge_length'),
    ({'narrow_fraction': 1.5}, 'narrow_fraction'), ({'passage_width': 0.0}, 'passage_width'),
])
def test_bad_parameters_are_rejected_with_a_reason(kwargs, match):
    raw = maps.split_by_wall()
    args = {'n_samples': 100, **kwargs}
    with pytest.raises(ValueError, match=match):
        build_prm(raw, **args)


def test_bad_grid_is_rejected():
    with pytest.raises(ValueError, match='OccupancyGrid'):
        build_prm(np.zeros((10, 10)), 100)


def test_all_occupied_map_gives_empty_roadmap_and_warning(caplog):
    raw = maps.all_occupied()
    with caplog.at_level(logging.WARNING, logger='mdp_planner.core.roadmap'):
        rm = build_prm(raw, 100)
    assert rm.n_nodes == 0 and rm.n_edges == 0
    assert 'no free cell' in caplog.text
    assert rm.components().shape == (0,) and rm.csr().shape == (0, 0)
    joined, ids = rm.connect([[1.0, 1.0]], raw)
    assert joined.n_nodes == 1 and joined.n_edges == 0 and ids.tolist() == [0]
    # A free map that the inflation closes is empty as well.
    assert build_prm(maps.split_by_wall(1.0, 1.0, 0.05, wall_thickness=0.1), 50,
                     robot_radius=0.5).n_nodes == 0


def test_generated_maps():
    rooms = maps.rooms_and_doors(rows=4, cols=6, room_size=5.0, door_width=0.7,
                                 resolution=0.05, seed=0)
    assert rooms.data.shape == (4 * 100 + 3, 6 * 100 + 3)
    from scipy import ndimage
    _, regions = ndimage.label(rooms.inflate(RADIUS).free_mask())
    assert regions == 1  # a spanning tree of doors: one free region
    assert np.array_equal(rooms.data, maps.rooms_and_doors(seed=0).data)
    assert not np.array_equal(rooms.data, maps.rooms_and_doors(seed=1).data)
    _, two = ndimage.label(maps.split_by_wall().inflate(RADIUS).free_mask())
    assert two == 2
    clutter = maps.random_rectangles(20.0, 20.0, 0.05, fill=0.3, seed=0)
    assert 0.3 <= (clutter.data == 100).mean() < 0.33
    with pytest.raises(ValueError):
        maps.rooms_and_doors(room_size=0.5)
