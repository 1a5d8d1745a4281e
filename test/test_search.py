"""Graph search: the seed's worked example, textbook vs fast forms, shaping, keepout, networkx."""

import itertools
import math

import networkx as nx
import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import MAPS
from mdp_planner.core import keepout
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.roadmap import build_prm
from mdp_planner.core.global_planner import GlobalPlanner, PlanSettings, snap_to_free
from mdp_planner.core.graph import Attachment, Graph, attach
from mdp_planner.core.grid_graph import grid_graph
from mdp_planner.core.search import (astar, astar_heap, bfs, bfs_queue, bfs_tree, dijkstra,
                                     dijkstra_heap, dijkstra_tree, shortest_path)

# The seed's graph: A-E with AB=2, AC=4, BC=1, BD=7, CD=3, CE=5, DE=2.
A, B, C, D, E = range(5)
SEED_EDGES = [(A, B, 2), (A, C, 4), (B, C, 1), (B, D, 7), (C, D, 3), (C, E, 5), (D, E, 2)]


def seed_graph(**kw):
    e = np.array([(u, v) for u, v, _ in SEED_EDGES])
    w = np.array([w for _, _, w in SEED_EDGES], float)
    return Graph.from_edges(5, e, w, **kw)


def nx_cost(g, nodes, weight='weight'):
    return sum(g[a][b][weight] for a, b in zip(nodes[:-1], nodes[1:]))


# ---------------------------------------------------------------------- seed example
def test_seed_graph_shortest_a_to_e_is_8():
    g = seed_graph()
    r = dijkstra(g, A, E)
    assert r.cost == pytest.approx(8.0)  # the seed's 11 and 9 are wrong
    assert r.nodes.tolist() in ([A, B, C, D, E], [A, B, C, E])
    tree = dijkstra(g, A)
    assert tree.dist.tolist() == pytest.approx([0, 2, 3, 6, 8])
    assert tree.path_to(E).cost == pytest.approx(8.0)
    # A* with an all-zero heuristic (coordinates in one point) is Dijkstra.
    ga = seed_graph(coords=np.zeros((5, 2)))
    assert astar(ga, A, E).cost == pytest.approx(8.0)
    assert dijkstra_heap(g, A, E).cost == pytest.approx(8.0)
    assert astar_heap(ga, A, E).cost == pytest.approx(8.0)
    assert dijkstra_heap(g, A).dist.tolist() == pytest.approx([0, 2, 3, 6, 8])


def test_seed_graph_bfs_tree():
    g = seed_graph()
    tree = bfs_tree(g, A)
    assert tree.dist.tolist() == [0, 1, 1, 2, 2]
    assert tree.pred[A] == -1
    assert tree.pred[B] == A and tree.pred[C] == A and tree.pred[E] == C
    assert tree.pred[D] in (B, C)  # two 2-hop routes to D
    r = bfs(g, A, E)
    assert r.nodes.tolist() == [A, C, E] and r.hops == 2 and r.cost == pytest.approx(9.0)
    assert bfs_queue(g, A).dist.tolist() == [0, 1, 1, 2, 2]
    r = bfs_queue(g, A, E)
    assert r.nodes.tolist() == [A, C, E] and r.hops == 2 and r.cost == pytest.approx(9.0)


def test_reward_and_penalty_examples():
    g = seed_graph()
    # A penalty of 4 on entering C makes A-B-D-E (11) the unique optimum.
    pen = np.zeros(5)
    pen[C] = 4.0
    r = dijkstra(g.shaped(penalty=pen), A, E)
    assert r.nodes.tolist() == [A, B, D, E] and r.cost == pytest.approx(11.0)
    # A reward of 2 at D: entering D from C costs 3 - 2 = 1, so A-B-C-D-E costs 6.
    rew = np.zeros(5)
    rew[D] = 2.0
    r = dijkstra(g.shaped(reward=rew), A, E)
    assert r.nodes.tolist() == [A, B, C, D, E] and r.cost == pytest.approx(6.0)
    # A reward larger than the edges into D is floored at min_factor * w: entering D
    # costs 0.1 * 3 from C and 0.1 * 7 from B, never less than zero. A-B-D-E = 2 + 0.7 + 2
    # now beats A-B-C-D-E = 2 + 1 + 0.3 + 2.
    rew[D] = 10.0
    sg = g.shaped(reward=rew, min_factor=0.1)
    assert sg.to_csr().data.min() > 0
    r = dijkstra(sg, A, E)
    assert r.cost == pytest.approx(4.7) and r.nodes.tolist() == [A, B, D, E]


def test_shaped_optimum_matches_exhaustive_search():
    """Rewards that would create negative cycles are floored; Dijkstra still finds the
    optimum of the shaped costs (checked against every simple path)."""
    rng = np.random.default_rng(3)
    for _ in range(40):
        n = 7
        edges = np.array([(i, j) for i, j in itertools.combinations(range(n), 2)
                          if rng.random() < 0.5])
        if len(edges) == 0:
            continue
        w = rng.uniform(0.5, 3.0, len(edges))
        g = Graph.from_edges(n, edges, w)
        rew = rng.uniform(0, 4, n) * (rng.random(n) < 0.5)
        pen = rng.uniform(0, 2, n) * (rng.random(n) < 0.5)
        sg = g.shaped(reward=rew, penalty=pen, min_factor=0.05)
        m = sg.to_csr().tocoo()
        assert np.all(m.data > 0)
        dg = nx.DiGraph()
        dg.add_weighted_edges_from(zip(m.row.tolist(), m.col.tolist(), m.data.tolist()))
        for s, t in [(0, n - 1), (1, n - 2), (2, 3)]:
            if s not in dg or t not in dg:
                continue
            costs = [nx_cost(dg, p) for p in nx.all_simple_paths(dg, s, t)]
            r = dijkstra(sg, s, t)
            if not costs:
                assert not r.found
                continue
            assert r.cost == pytest.approx(min(costs))
            assert nx_cost(dg, r.nodes.tolist()) == pytest.approx(min(costs))
            # The documented formula: entering v costs max(w + P(v) - R(v), 0.05 w).
            for a, b in zip(r.nodes[:-1], r.nodes[1:]):
                base = g.to_csr()[a, b]
                assert dg[a][b]['weight'] == pytest.approx(
                    max(base + pen[b] - rew[b], 0.05 * base))


def test_bad_weights_are_rejected():
    with pytest.raises(ValueError):
        Graph.from_edges(3, [(0, 1)], [-1.0])
    with pytest.raises(ValueError):
        Graph.from_edges(3, [(0, 1)], [math.nan])
    with pytest.raises(ValueError):
        seed_graph().shaped(reward=-np.ones(5))
    with pytest.raises(ValueError):
        shortest_path(seed_graph(), A, E, 'greedy')


# ---------------------------------------------------------------------- vs networkx
def random_graph(rng, kind):
    n = int(rng.integers(2, 600))
    pts = rng.random((n, 2)) * 10.0
    k = int(rng.integers(1, 6))
    _, nb = cKDTree(pts).query(pts, k=min(k + 1, n))
    nb = nb.reshape(n, -1)
    e = np.stack([np.repeat(np.arange(n), nb.shape[1] - 1), nb[:, 1:].ravel()], axis=1)
    e = np.concatenate([e, rng.integers(0, n, (n // 10 + 1, 2))])
    e = e[e[:, 0] != e[:, 1]]
    length = np.linalg.norm(pts[e[:, 0]] - pts[e[:, 1]], axis=1)
    if kind == 'euclidean':
        return n, e, length, pts
    if kind == 'stretched':
        return n, e, length * rng.uniform(1.0, 2.0, len(e)), pts
    return n, e, rng.uniform(0.0, 5.0, len(e)), None


# ---------------------------------------------------------------------- textbook = fast
def edge_weights(g):
    """{(u, v): w} of a graph's edges, caller ids."""
    m = g.to_csr().tocoo()
    return dict(zip(zip(m.row.tolist(), m.col.tolist()), m.data.tolist()))


def assert_valid_path(weights, r, s, t):
    """``r`` runs from s to t over edges of the graph, and its cost is their summed weight."""
    nodes = r.nodes.tolist()
    assert nodes[0] == s and nodes[-1] == t and r.hops == len(nodes) - 1
    assert all((a, b) in weights for a, b in zip(nodes[:-1], nodes[1:]))
    total = sum(weights[a, b] for a, b in zip(nodes[:-1], nodes[1:]))
    assert total == pytest.approx(r.cost, rel=1e-9, abs=1e-12)


def assert_valid_tree(weights, tree, s):
    """Every reached node's distance is its predecessor's plus the edge between them."""
    reached = np.flatnonzero(np.isfinite(tree.dist))
    assert tree.dist[s] == 0 and tree.pred[s] == -1
    for v in reached[reached != s].tolist():
        u = int(tree.pred[v])
        assert (u, v) in weights and np.isfinite(tree.dist[u])
    unreached = np.flatnonzero(~np.isfinite(tree.dist))
    assert np.all(tree.pred[unreached] == -1)


def assert_forms_agree(g, pairs):
    """The textbook forms and the fast forms: equal costs and hop counts, valid paths."""
    weights = edge_weights(g)
    for s, t in pairs:
        forms = [(dijkstra_heap, dijkstra)]
        if g.coords is not None:
            forms.append((astar_heap, astar))
        for plain, fast in forms:
            a, b = plain(g, s, t), fast(g, s, t)
            assert a.found == b.found
            if a.found:
                assert a.cost == pytest.approx(b.cost, rel=1e-9, abs=1e-12)
                assert_valid_path(weights, a, s, t)
                assert_valid_path(weights, b, s, t)
        a, b = bfs_queue(g, s, t), bfs(g, s, t)
        assert a.hops == b.hops
        if a.found:
            assert_valid_path(weights, a, s, t)
            assert_valid_path(weights, b, s, t)
        for plain, fast, exact in ((dijkstra_heap, dijkstra_tree, False),
                                   (bfs_queue, bfs_tree, True)):
            a, b = plain(g, s), fast(g, s)
            assert np.array_equal(np.isfinite(a.dist), np.isfinite(b.dist))
            ok = np.isfinite(a.dist)
            if exact:
                assert np.array_equal(a.dist[ok], b.dist[ok])
            else:
                assert a.dist[ok] == pytest.approx(b.dist[ok], rel=1e-9, abs=1e-12)
            assert_valid_tree(weights, a, s)
            assert_valid_tree(weights, b, s)


@pytest.mark.parametrize('kind', ['euclidean', 'stretched', 'abstract', 'directed'])
def test_textbook_and_fast_forms_agree_on_random_graphs(kind):
    """The spec of the fast searches: the textbook heap / queue loops' answers.

    100 random graphs x 3 queries per kind (with and without coordinates, directed,
    disconnected ones among them): costs equal, hop counts equal, every path and tree
    made of the graph's edges.
    """
    rng = np.random.default_rng({'euclidean': 20, 'stretched': 21, 'abstract': 22,
                                 'directed': 23}[kind])
    for _ in range(100):
        n, e, w, pts = random_graph(rng, 'stretched' if kind == 'directed' else kind)
        g = Graph.from_edges(n, e, w, coords=pts, directed=kind == 'directed')
        assert_forms_agree(g, rng.integers(0, n, (3, 2)).tolist())


def test_textbook_and_fast_forms_agree_on_a_real_roadmap():
    """On depot's 3,000-node roadmap (stored in Morton order) and a shaped copy of it."""
    grid = OccupancyGrid.from_yaml(str(MAPS / 'depot.yaml'))
    rm = build_prm(grid, 3000, k=10, robot_radius=0.2, seed=0)
    g = Graph.from_roadmap(rm)
    assert g._perm is not None   # the caller's ids differ from the internal order
    rng = np.random.default_rng(7)
    assert_forms_agree(g, rng.integers(0, rm.n_nodes, (20, 2)).tolist())
    shaped = g.shaped(reward=rng.uniform(0, 0.3, rm.n_nodes),
                      penalty=rng.uniform(0, 0.3, rm.n_nodes))
    assert_forms_agree(shaped, rng.integers(0, rm.n_nodes, (10, 2)).tolist())


@pytest.mark.parametrize('kind', ['euclidean', 'stretched', 'abstract', 'directed'])
def test_agrees_with_networkx(kind):
    """300 random graphs x 3 queries per kind: Dijkstra, A*, BFS and trees vs networkx."""
    rng = np.random.default_rng({'euclidean': 0, 'stretched': 1, 'abstract': 2,
                                 'directed': 3}[kind])
    checked = 0
    for _ in range(300):
        n, e, w, pts = random_graph(rng, 'stretched' if kind == 'directed' else kind)
        directed = kind == 'directed'
        g = Graph.from_edges(n, e, w, coords=pts, directed=directed)
        ref = nx.DiGraph() if directed else nx.Graph()
        ref.add_nodes_from(range(n))
        for (a, b), x in zip(e.tolist(), w.tolist()):
            if not ref.has_edge(a, b) or ref[a][b]['weight'] > x:
                ref.add_edge(a, b, weight=x)
        for s, t in rng.integers(0, n, (3, 2)).tolist():
            try:
                want = nx.dijkstra_path_length(ref, s, t)
                hops = nx.shortest_path_length(ref, s, t)
            except nx.NetworkXNoPath:
                want, hops = math.inf, -1
            results = [dijkstra(g, s, t)]
            if pts is not None:
                results.append(astar(g, s, t))
            for r in results:
                if math.isinf(want):
                    assert not r.found
                    continue
                assert r.cost == pytest.approx(want, rel=1e-9, abs=1e-12)
                assert r.nodes[0] == s and r.nodes[-1] == t
                got = nx_cost(ref, r.nodes.tolist())
                assert got == pytest.approx(want, rel=1e-9, abs=1e-12)
            assert bfs(g, s, t).hops == hops
            assert dijkstra(g, s).dist[t] == pytest.approx(want, rel=1e-9, abs=1e-12)
            checked += 1
    assert checked == 900


def test_shaped_asymmetric_graph_agrees_with_networkx():
    """Node rewards make weights direction-dependent (the backward search's transpose)."""
    rng = np.random.default_rng(11)
    for _ in range(60):
        n, e, w, pts = random_graph(rng, 'euclidean')
        g = Graph.from_edges(n, e, w, coords=pts)
        sg = g.shaped(reward=rng.uniform(0, 0.5, n), penalty=rng.uniform(0, 0.5, n))
        m = sg.to_csr().tocoo()
        ref = nx.DiGraph()
        ref.add_nodes_from(range(n))
        ref.add_weighted_edges_from(zip(m.row.tolist(), m.col.tolist(), m.data.tolist()))
        for s, t in rng.integers(0, n, (5, 2)).tolist():
            try:
                want = nx.dijkstra_path_length(ref, s, t)
            except nx.NetworkXNoPath:
                want = math.inf
            for r in (dijkstra(sg, s, t), astar(sg, s, t)):
                assert r.cost == pytest.approx(want, rel=1e-9) if r.found else math.isinf(want)


def test_attachment_queries_match_networkx_with_explicit_virtual_nodes():
    rng = np.random.default_rng(5)
    for _ in range(80):
        n, e, w, pts = random_graph(rng, 'euclidean')
        g = Graph.from_edges(n, e, w, coords=pts)
        ref = nx.Graph()
        ref.add_nodes_from(range(n))
        ref.add_weighted_edges_from(zip(e[:, 0].tolist(), e[:, 1].tolist(), w.tolist()))
        for _ in range(3):
            sp, tp = rng.random((2, 2)) * 10
            sn = rng.choice(n, min(n, 4), replace=False)
            tn = rng.choice(n, min(n, 4), replace=False)
            sa = Attachment(sp, sn, np.linalg.norm(pts[sn] - sp, axis=1))
            ta = Attachment(tp, tn, np.linalg.norm(pts[tn] - tp, axis=1))
            direct = float(np.linalg.norm(sp - tp)) if rng.random() < 0.3 else math.inf
            h = ref.copy()
            h.add_weighted_edges_from([('S', int(v), c) for v, c in zip(sn, sa.costs)])
            h.add_weighted_edges_from([('T', int(v), c) for v, c in zip(tn, ta.costs)])
            if math.isfinite(direct):
                h.add_edge('S', 'T', weight=direct)
            try:
                want = nx.dijkstra_path_length(h, 'S', 'T')
            except nx.NetworkXNoPath:
                want = math.inf
            for alg in ('dijkstra', 'astar'):
                r = shortest_path(g, sa, ta, alg, direct)
                if math.isinf(want):
                    assert not r.found
                else:
                    assert r.cost == pytest.approx(want, rel=1e-9)
                    assert np.allclose(r.points[0], sp) and np.allclose(r.points[-1], tp)
                    seg = np.linalg.norm(np.diff(r.points, axis=0), axis=1).sum()
                    assert seg == pytest.approx(want, rel=1e-9)


# ---------------------------------------------------------------------- grid mode
def test_grid_graph_forbids_corner_cutting():
    free = np.array([[1, 0],
                     [1, 1]], bool)  # row 0 is the top; (0,0) -> (1,1) would cut (0,1)
    g = grid_graph(free)
    s, t = g.node_of([[0, 0], [1, 1]])
    r = dijkstra(g, int(s), int(t))
    assert r.cost == pytest.approx(2.0) and r.hops == 2
    free[0, 1] = True
    g = grid_graph(free)
    s, t = g.node_of([[0, 0], [1, 1]])
    assert dijkstra(g, int(s), int(t)).cost == pytest.approx(math.sqrt(2))
    free = np.array([[1, 0], [0, 1]], bool)
    g = grid_graph(free)
    s, t = g.node_of([[0, 0], [1, 1]])
    assert not dijkstra(g, int(s), int(t)).found
    assert not astar(g, int(s), int(t)).found


def test_grid_cell_cost_scales_moves():
    g = grid_graph(np.ones((1, 3), bool), resolution=0.5, cell_cost=np.array([[0, 1, 0]]))
    s, t = g.node_of([[0, 0], [2, 0]])
    # Each move touches the cost-1 cell: 0.5 * (1 + 0.5) twice.
    assert dijkstra(g, int(s), int(t)).cost == pytest.approx(1.5)


# ---------------------------------------------------------------------- keepout
def _mask(values, resolution=0.1):
    return OccupancyGrid(np.asarray(values, np.int8), resolution, (0.0, 0.0, 0.0))


def test_keepout_segments_lethal_and_graded():
    data = np.zeros((10, 10), np.int8)
    data[:, 5] = 100          # a lethal wall at x in [0.5, 0.6)
    data[0:2, 0:3] = 50       # a graded patch bottom-left
    data[5, 8] = -1           # unknown: no effect
    mask = _mask(data)
    p = np.array([[0.05, 0.55], [0.05, 0.05], [0.75, 0.55]])
    q = np.array([[0.95, 0.55], [0.25, 0.05], [0.95, 0.55]])
    forbidden, graded = keepout.segment_keepout(mask, p, q)
    assert forbidden.tolist() == [True, False, False]
    assert graded[1] == pytest.approx(0.5) and graded[2] == 0.0
    cost = keepout.segment_costs(mask, p, q, weight=2.0)
    assert math.isinf(cost[0]) and cost[1] == pytest.approx(0.2 * (1 + 2 * 0.5))
    assert cost[2] == pytest.approx(0.2)


def test_keepout_cells_on_another_resolution():
    data = np.zeros((4, 4), np.int8)
    data[1, 2] = 100
    data[3, 0] = 40
    mask = _mask(data, resolution=0.2)
    grid = OccupancyGrid(np.zeros((8, 8), np.int8), 0.1)
    lethal, graded = keepout.cell_keepout(mask, grid)
    assert lethal.sum() == 4 and lethal[2:4, 4:6].all()
    assert graded[6:8, 0:2] == pytest.approx(0.4)
    blocked = keepout.apply_lethal(grid, mask)
    assert (blocked.data == 100).sum() == 4


# ---------------------------------------------------------------------- planner core
def _room_map():
    """6 m x 4 m room split by a wall with one door, plus a sealed-off closet."""
    data = np.zeros((80, 120), np.int8)
    data[[0, -1], :] = 100
    data[:, [0, -1]] = 100
    data[:, 60] = 100
    data[30:50, 60] = 0            # a 1 m door in the middle wall
    data[60:79, 100] = 100         # closet walls (bottom-right is row 0 side)
    data[60, 100:] = 100
    return OccupancyGrid(data, 0.05, (0.0, 0.0, 0.0))


def test_snap_to_free_within_tolerance_only():
    grid = _room_map().inflate(0.2)
    assert np.allclose(snap_to_free(grid, (1.0, 1.0), 0.25), (1.0, 1.0))
    p = snap_to_free(grid, (3.02, 0.5), 0.35)   # in the inflated middle wall
    assert p is not None and grid.is_free(p[None])[0]
    assert abs(p[0] - 3.02) <= 0.35
    assert snap_to_free(grid, (3.02, 0.5), 0.1) is None


def test_global_planner_roadmap_and_grid_plans_are_collision_free():
    grid = _room_map()
    planner = GlobalPlanner()
    planner.set_map(grid)
    planner.set_roadmap(build_prm(grid, 600, k=10, robot_radius=0.2, seed=1))
    inflated = grid.inflate(0.2)
    for graph in ('roadmap', 'grid'):
        for alg in ('dijkstra', 'astar', 'bfs'):
            for sm in ('none', 'shortcut', 'pso'):
                s = PlanSettings(graph=graph, algorithm=alg, smoothing=sm)
                plan = planner.plan((1.0, 1.0), (5.0, 1.5), s)
                assert plan.ok, plan.error
                assert plan.graph == graph
                assert np.allclose(plan.points[0], (1.0, 1.0))
                assert np.allclose(plan.points[-1], (5.0, 1.5))
                assert inflated.segments_free(plan.points[:-1], plan.points[1:]).all()
                # Through the door: never shorter than the straight-line bound.
                assert plan.length >= 4.0


def test_global_planner_bad_inputs():
    grid = _room_map()
    planner = GlobalPlanner()
    assert 'no map' in planner.plan((1, 1), (2, 2)).error
    planner.set_map(grid)
    planner.set_roadmap(build_prm(grid, 600, k=10, robot_radius=0.2, seed=1))
    s = PlanSettings()
    assert 'outside the map' in planner.plan((1, 1), (7.0, 1.0), s).error
    assert 'not finite' in planner.plan((1, 1), (math.nan, 1.0), s).error
    assert 'obstacle' in planner.plan((1, 1), (3.0, 0.5), PlanSettings(goal_tolerance=0.05)).error
    assert 'unreachable' in planner.plan((1, 1), (5.5, 3.5), s).error   # the closet
    snapped = planner.plan((1, 1), (3.0, 0.5), PlanSettings(goal_tolerance=0.4))
    assert snapped.ok and snapped.notes
    assert 'unreachable' in planner.plan((1, 1), (5.5, 3.5), PlanSettings(graph='grid')).error
    # No roadmap: the grid is used instead.
    planner.set_roadmap(None)
    plan = planner.plan((1, 1), (5.0, 1.5), s)
    assert plan.ok and plan.graph == 'grid'


def test_keepout_mask_is_respected_on_depot():
    grid = OccupancyGrid.from_yaml(str(MAPS / 'depot.yaml'))
    mask = OccupancyGrid.from_yaml(str(MAPS / 'depot_keepout.yaml'))
    planner = GlobalPlanner()
    planner.set_map(grid)
    planner.set_roadmap(build_prm(grid, 4000, k=10, robot_radius=0.2, seed=0))
    planner.set_keepout(mask)
    s = PlanSettings()
    cgrid = planner.collision_grid(s)
    free = np.argwhere(cgrid.free_mask())
    rng = np.random.default_rng(0)
    plans = 0
    for _ in range(20):
        a, b = free[rng.integers(len(free), size=2)]
        pa, pb = cgrid.cell_to_world(np.array([a[::-1], b[::-1]]))
        for graph in ('roadmap', 'grid'):
            plan = planner.plan(pa, pb, PlanSettings(graph=graph))
            if not plan.ok:
                assert 'unreachable' in plan.error
                continue
            plans += 1
            forbidden, _ = keepout.segment_keepout(mask, plan.points[:-1], plan.points[1:])
            assert not forbidden.any()
    assert plans >= 20


def test_graded_keepout_steers_the_plan():
    data = np.zeros((40, 100), np.int8)
    grid = OccupancyGrid(data, 0.05, (0.0, 0.0, 0.0))
    graded = np.zeros_like(data)
    graded[12:28, 30:70] = 80  # a costly band in the middle of the straight route
    mask = OccupancyGrid(graded, 0.05, (0.0, 0.0, 0.0))
    planner = GlobalPlanner()
    planner.set_map(grid)
    planner.set_keepout(mask)
    for weight, crosses in ((0.0, True), (5.0, False)):
        plan = planner.plan((0.5, 1.0), (4.5, 1.0),
                            PlanSettings(graph='grid', keepout_weight=weight, smoothing='none'))
        assert plan.ok
        cells = mask.world_to_cell(plan.points)
        assert bool((mask.data[cells[:, 1], cells[:, 0]] > 0).any()) == crosses


def test_attach_uses_visible_nodes_only():
    grid = _room_map().inflate(0.2)
    rm = build_prm(_room_map(), 400, k=10, robot_radius=0.2, seed=2)
    g = Graph.from_roadmap(rm)
    a = attach(g, (1.5, 1.0), lambda p, q: grid.segments_free(p, q), k=8)
    assert 0 < len(a.nodes) <= 8
    assert np.all(rm.nodes[a.nodes][:, 0] < 3.0)  # nothing behind the middle wall
    assert np.allclose(a.costs, np.linalg.norm(rm.nodes[a.nodes] - (1.5, 1.0), axis=1))
    assert grid.segments_free(np.repeat([[1.5, 1.0]], len(a.nodes), 0), rm.nodes[a.nodes]).all()
