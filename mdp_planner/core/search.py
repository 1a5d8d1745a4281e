"""Shortest paths on a :class:`~mdp_planner.core.graph.Graph`: Dijkstra, A*, breadth-first.

The algorithms come first as textbooks give them, in plain Python with a heap or a queue:
:func:`dijkstra_heap` (Dijkstra 1959, "A note on two problems in connexion with graphs"),
:func:`astar_heap` (Hart, Nilsson & Raphael 1968) and :func:`bfs_queue` (fewest edges).
The planner runs the fast forms below them, :func:`dijkstra`, :func:`dijkstra_tree`,
:func:`astar`, :func:`bfs`, :func:`bfs_tree` and :func:`shortest_path`, which return the
same costs (test_search.py holds them to it) and exist because they are 15-20x faster at
10k-100k nodes (benchmarks/planner.py, the README's planner figures): each is one or a
few calls of scipy.sparse.csgraph's compiled Dijkstra. Early exit, which scipy lacks,
comes from its distance ``limit``:

* single-pair Dijkstra is bidirectional: one search from each end, each cut at ``lam``;
  the best ``d_s(u) + w(u, v) + d_t(v)`` over edges is exact once it is <= ``2 lam``
  (the edge of the optimal path that straddles its midpoint has both ends settled),
  else ``lam`` grows and the searches rerun;
* A* is Dijkstra on reduced weights ``w(u, v) - h(u) + h(v)`` (Euclidean ``h``, scaled to
  stay consistent), run on the sub-graph of nodes inside the ellipse ``|s-u| + |u-g| <=
  |s-g| + slack`` that can lie on a path within the slack; the slack grows until the goal
  is settled. The graph's Morton node order makes that sub-graph a few contiguous row
  ranges.

Start and goal points join the graph as two virtual nodes (``S``, ``T``) through
:class:`~mdp_planner.core.graph.Attachment` edges, so a query never copies the roadmap.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from mdp_planner.core.graph import Attachment, Graph

LIMIT_EPS = 1e-9           # relative slack on scipy's limit, so ties at the limit are kept
ALGORITHMS = ('dijkstra', 'astar', 'bfs')


# ---------------------------------------------------------------------- results
@dataclass
class PathResult:
    """A single-pair result.

    Attributes
    ----------
    nodes : (K,) int64
        Graph node ids from source to target (virtual start/goal points excluded).
    cost : float
        Sum of the edge weights along the path (inf when unreachable) [m for roadmaps].
    points : (M, 2) float64 or None
        The path's coordinates [m, map frame], attachment points included.
    hops : int
        Number of edges on the path (-1 when unreachable).

    """

    nodes: np.ndarray
    cost: float
    points: Optional[np.ndarray] = None
    hops: int = -1

    @property
    def found(self) -> bool:
        """True when a path exists."""
        return math.isfinite(self.cost)

    @classmethod
    def none(cls) -> 'PathResult':
        """The unreachable result."""
        return cls(np.zeros(0, np.int64), math.inf, np.zeros((0, 2)), -1)


@dataclass
class ShortestPathTree:
    """A full tree from ``source``: ``dist[v]`` (inf if unreachable) and ``pred[v]`` (-1 none).

    For the Dijkstra trees ``dist`` is the path cost; for the BFS trees the hop count.
    ``pred[v]`` is the node before ``v`` on the path from ``source``.
    """

    source: int
    dist: np.ndarray
    pred: np.ndarray
    graph: Graph = field(repr=False)

    def path_to(self, target: int) -> PathResult:
        """Walk the predecessors back from ``target``."""
        target = int(target)
        if not math.isfinite(self.dist[target]):
            return PathResult.none()
        path = [target]
        while path[-1] != self.source:
            path.append(int(self.pred[path[-1]]))
        return _result_from_nodes(self.graph, np.array(path[::-1], dtype=np.int64))


# ---------------------------------------------------------------------- textbook forms
def dijkstra_heap(graph: Graph, source: int, target: Optional[int] = None):
    """Dijkstra (1959) with a binary heap, in plain Python: the algorithm as textbooks give it.

    Nodes are settled in order of their distance from ``source``; each settled node
    relaxes its out-edges. Stops when ``target`` is settled and returns its
    :class:`PathResult`; with ``target`` None runs to the end and returns the
    :class:`ShortestPathTree`. Same costs as :func:`dijkstra`, which is the fast form.
    """
    indptr, indices, weights = _csr_lists(graph)
    s, t = _internal_id(graph, source), _internal_id(graph, target)
    dist = {s: 0.0}
    pred = {s: -1}
    settled = set()
    heap = [(0.0, s)]
    while heap:
        d, u = heapq.heappop(heap)
        if u in settled:
            continue  # a stale entry: u was settled from a shorter one
        settled.add(u)
        if u == t:
            break
        for j in range(indptr[u], indptr[u + 1]):
            v, d_v = indices[j], d + weights[j]
            if d_v < dist.get(v, math.inf):
                dist[v] = d_v
                pred[v] = u
                heapq.heappush(heap, (d_v, v))
    return _textbook_answer(graph, s, t, dist, pred)


def astar_heap(graph: Graph, source: int, target: int) -> PathResult:
    """A* (Hart, Nilsson & Raphael 1968) with a binary heap, in plain Python.

    Dijkstra ordered by ``g(u) + h(u)``: ``g`` the cost so far, ``h(u) = rho * |x_u -
    x_target|`` the straight-line distance [m] scaled by the graph's ``rho`` (the largest
    factor with ``w >= rho * length`` on every edge), so ``h`` is consistent and the
    target's cost is optimal when it is first settled. Needs node coordinates. Same
    costs as :func:`astar`, the fast form.
    """
    if graph._coords is None:
        raise ValueError('A* needs node coordinates')
    indptr, indices, weights = _csr_lists(graph)
    s, t = _internal_id(graph, source), _internal_id(graph, target)
    x, y = graph._coords[:, 0].tolist(), graph._coords[:, 1].tolist()

    def h(u):
        return graph.rho * math.hypot(x[u] - x[t], y[u] - y[t])
    g = {s: 0.0}
    pred = {s: -1}
    settled = set()
    heap = [(h(s), s)]
    while heap:
        _, u = heapq.heappop(heap)
        if u in settled:
            continue
        settled.add(u)
        if u == t:
            break
        for j in range(indptr[u], indptr[u + 1]):
            v, g_v = indices[j], g[u] + weights[j]
            if g_v < g.get(v, math.inf):
                g[v] = g_v
                pred[v] = u
                heapq.heappush(heap, (g_v + h(v), v))
    return _textbook_answer(graph, s, t, g, pred)


def bfs_queue(graph: Graph, source: int, target: Optional[int] = None):
    """Breadth-first search with a FIFO queue: paths of the fewest edges, weights ignored.

    Returns the :class:`PathResult` to ``target`` (``cost``: the summed weights of the
    path found, ``hops`` its edge count) or, with ``target`` None, the
    :class:`ShortestPathTree` of hop counts. Same hop counts as :func:`bfs` and
    :func:`bfs_tree`, the fast forms.
    """
    indptr, indices, _ = _csr_lists(graph)
    s, t = _internal_id(graph, source), _internal_id(graph, target)
    hops = {s: 0}
    pred = {s: -1}
    queue = deque([s])
    while queue:
        u = queue.popleft()
        if u == t:
            break
        for j in range(indptr[u], indptr[u + 1]):
            v = indices[j]
            if v not in hops:
                hops[v] = hops[u] + 1
                pred[v] = u
                queue.append(v)
    return _textbook_answer(graph, s, t, hops, pred)


def _csr_lists(graph):
    """The graph's CSR rows as Python lists (internal node order): fast to index in a loop."""
    b, n = graph._fwd, graph.n_nodes
    return (b.indptr[:n + 1].tolist(), b.indices[:graph.nnz].tolist(),
            b.data[:graph.nnz].tolist())


def _internal_id(graph, node):
    return None if node is None else int(graph._to_internal(np.array([int(node)]))[0])


def _textbook_answer(graph, s, t, dist, pred):
    """The textbook searches' dicts (internal ids) -> PathResult to t, or the tree if t is None."""
    if t is None:
        nodes = np.fromiter(dist, np.int64, len(dist))
        d = np.full(graph.n_nodes, math.inf)
        p = np.full(graph.n_nodes, -1, np.int64)
        d[nodes] = [dist[u] for u in nodes.tolist()]
        p[nodes] = [pred[u] for u in nodes.tolist()]
        return _tree_from_internal(graph, int(graph._to_external(np.array([s]))[0]), d, p)
    if t not in dist:
        return PathResult.none()
    path = [t]
    while path[-1] != s:
        path.append(pred[path[-1]])
    return _result_from_nodes(graph, graph._to_external(np.array(path[::-1], np.int64)))


def _result_from_nodes(graph, nodes):
    """The result of a node path given in caller ids (cost summed from the weights)."""
    internal = graph._to_internal(nodes)
    cost = graph._path_cost(internal)
    pts = None if graph._coords is None else graph._coords[internal]
    return PathResult(np.asarray(nodes, np.int64), cost, pts, len(nodes) - 1)


# ---------------------------------------------------------------------- fast forms
def dijkstra(graph: Graph, source, target=None, limit: float = math.inf):
    """Dijkstra from ``source``: the path to ``target``, or the full tree when it is None.

    ``source`` / ``target`` are node ids or :class:`Attachment` points. Returns a
    :class:`PathResult` (single pair, bidirectional with early exit) or, with ``target``
    None, the :class:`ShortestPathTree` of :func:`dijkstra_tree`.
    """
    if target is None:
        if isinstance(source, Attachment):
            raise ValueError('a full tree needs a node id as its source')
        return dijkstra_tree(graph, source, limit)
    return shortest_path(graph, source, target, 'dijkstra')


def dijkstra_tree(graph: Graph, source: int, limit: float = math.inf) -> ShortestPathTree:
    """Dijkstra shortest-path tree from node ``source`` to every node (one compiled call).

    ``dist[v]`` is the cost of the cheapest path ``source -> v`` (inf when unreachable)
    and ``pred[v]`` the node before ``v`` on it (-1 at the source and where
    unreachable). With symmetric weights (an undirected graph) it is also the tree of the
    paths from every node to ``source``: ``pred[v]`` is then the next node toward it.
    With a finite ``limit`` only the nodes within that cost are settled, the rest read inf.
    """
    return _tree(graph, int(source), unweighted=False, limit=limit)


def astar(graph: Graph, source, target, direct_cost: float = math.inf) -> PathResult:
    """A* with the Euclidean heuristic from ``source`` to ``target`` (ids or Attachments)."""
    return shortest_path(graph, source, target, 'astar', direct_cost)


def bfs_tree(graph: Graph, source: int) -> ShortestPathTree:
    """Breadth-first (hop count) shortest-path tree from node ``source``."""
    return _tree(graph, int(source), unweighted=True)


def bfs(graph: Graph, source, target, direct_cost: float = math.inf) -> PathResult:
    """Fewest-edge path from ``source`` to ``target``; ``cost`` is its summed weight."""
    return shortest_path(graph, source, target, 'bfs', direct_cost)


def shortest_path(graph: Graph, source, target, algorithm: str = 'dijkstra',
                  direct_cost: float = math.inf) -> PathResult:
    """Single-pair search with ``algorithm`` in :data:`ALGORITHMS`.

    ``source`` / ``target``: node ids, or :class:`Attachment` points joined to nodes.
    ``direct_cost``: weight of a straight start-goal edge between two Attachments
    (inf: none). The returned path is optimal for the graph's weights (for ``bfs``: has
    the fewest edges).
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f'algorithm must be one of {ALGORITHMS}, got {algorithm!r}')
    src, s_pt = _endpoint(graph, source)
    dst, t_pt = _endpoint(graph, target)
    if not isinstance(source, Attachment) or not isinstance(target, Attachment):
        direct_cost = math.inf
    direct_cost = float(direct_cost)
    if not direct_cost >= 0.0:
        raise ValueError(f'direct_cost must be >= 0, got {direct_cost}')
    if not _may_connect(graph, src, dst, direct_cost):
        return PathResult.none()
    with graph._lock:
        if algorithm == 'bfs':
            path, cost = _bfs_pair(graph, src, dst, direct_cost)
        elif algorithm == 'astar':
            if graph._coords is None:
                raise ValueError('A* needs node coordinates')
            path, cost = _astar_pair(graph, src, dst, direct_cost, s_pt, t_pt)
        elif graph._coords is None or not graph.structure_symmetric:
            path, cost = _dijkstra_full_pair(graph, src, dst, direct_cost)
        else:
            path, cost = _dijkstra_bidirectional(graph, src, dst, direct_cost, s_pt, t_pt)
    if path is None:
        return PathResult.none()
    return _make_result(graph, path, cost, source, target)


# ---------------------------------------------------------------------- internals
def _endpoint(graph, end):
    """(internal ids, costs) and the point [m] of a node id or an Attachment."""
    if isinstance(end, Attachment):
        return (graph._to_internal(end.nodes), end.costs), end.point
    node = int(end)
    internal = graph._to_internal(np.array([node]))
    pt = None if graph._coords is None else graph._coords[internal[0]]
    return (internal, np.zeros(1)), pt


def _may_connect(graph, src, dst, direct_cost):
    if math.isfinite(direct_cost):
        return True
    if len(src[0]) == 0 or len(dst[0]) == 0:
        return False
    if not graph.structure_symmetric:
        return True
    lab = graph._internal_labels()
    return bool(np.intersect1d(lab[src[0]], lab[dst[0]]).size)


def _make_result(graph, path, cost, source, target):
    """Path of internal ids with virtual ends S=n / T=n+1 -> PathResult in caller ids."""
    n = graph.n_nodes
    path = np.asarray(path, dtype=np.int64)
    hops = len(path) - 1
    real = path[path < n]
    pts = None
    if graph._coords is not None:
        pts = graph._coords[real]
        if isinstance(source, Attachment):
            pts = np.vstack([source.point, pts])
        if isinstance(target, Attachment):
            pts = np.vstack([pts, target.point])
    if not isinstance(source, Attachment):
        hops -= 1  # the zero-cost S -> source link is not an edge of the graph
    if not isinstance(target, Attachment):
        hops -= 1
    return PathResult(graph._to_external(real), float(cost), pts, hops)


def _walk(pred, start, stop):
    """Follow ``pred`` from ``start`` until ``stop``: [start, ..., stop]."""
    out = [int(start)]
    while out[-1] != stop:
        out.append(int(pred[out[-1]]))
    return out


def _tree(graph, source, unweighted, limit=math.inf):
    n = graph.n_nodes
    s = int(graph._to_internal(np.array([source]))[0])
    dist, pred = csgraph.dijkstra(graph._fwd.base(n, graph.nnz), directed=True, indices=s,
                                  return_predecessors=True, unweighted=unweighted,
                                  limit=float(limit))
    return _tree_from_internal(graph, source, dist, pred.astype(np.int64))


def _tree_from_internal(graph, source, dist, pred):
    """Build the tree in caller ids from internal-order ``dist`` and ``pred`` (-1: none)."""
    ok = pred >= 0
    ext_pred = np.full(graph.n_nodes, -1, np.int64)
    ext_pred[ok] = graph._to_external(pred[ok])
    return ShortestPathTree(source, graph._to_external_array(dist),
                            graph._to_external_array(ext_pred), graph)


def _dijkstra_full_pair(graph, src, dst, direct_cost):
    """Unidirectional Dijkstra over everything reachable (graphs without coordinates)."""
    n = graph.n_nodes
    s_cols, s_w = _with_direct(src, direct_cost, n)
    m = graph._fwd.augmented(s_cols, s_w, [], [])
    dist, pred = csgraph.dijkstra(m, directed=True, indices=n, return_predecessors=True)
    return _close_at_goal(dist, pred, dst, n)


def _with_direct(src, direct_cost, n):
    cols, w = src
    if math.isfinite(direct_cost):
        return np.append(cols, n + 1), np.append(w, direct_cost)
    return cols, w


def _close_at_goal(dist, pred, dst, n, offset=None):
    """Best ``dist[g] + c_g`` over the goal's attachment edges (and a direct S->T edge)."""
    cols, w = dst
    total = dist[cols] + w
    if offset is not None:
        total = total - offset
    best = math.inf
    path = None
    if len(total):
        j = int(np.argmin(total))
        if math.isfinite(total[j]):
            best = float(total[j])
            path = _walk(pred, cols[j], n)[::-1] + [n + 1]
    direct = dist[n + 1] if len(dist) > n + 1 else math.inf
    if math.isfinite(direct) and direct <= best:
        best, path = float(direct), [n, n + 1]
    return path, best


def _dijkstra_bidirectional(graph, src, dst, direct_cost, s_pt, t_pt):
    n = graph.n_nodes
    s_cols, s_w = _with_direct(src, direct_cost, n)
    t_cols, t_w = dst
    gap = float(np.hypot(*(np.asarray(s_pt) - np.asarray(t_pt))))
    lam = 0.5 * graph._first_guess() * graph.rho * gap + graph.w_mean
    while True:
        limit = lam * (1.0 + LIMIT_EPS)
        if graph.weight_symmetric:
            m = graph._fwd.augmented(s_cols, s_w, t_cols, t_w)
            dist, pred = csgraph.dijkstra(m, directed=True, indices=[n, n + 1],
                                          return_predecessors=True, limit=limit)
            ds, dt, ps, pt = dist[0], dist[1], pred[0], pred[1]
            fwd = bwd = m
        else:
            fwd = graph._fwd.augmented(s_cols, s_w, [], [])
            ds, ps = csgraph.dijkstra(fwd, directed=True, indices=n,
                                      return_predecessors=True, limit=limit)
            bwd = graph._backward().augmented([], [], t_cols, t_w)
            dt, pt = csgraph.dijkstra(bwd, directed=True, indices=n + 1,
                                      return_predecessors=True, limit=limit)
        mu, meet = _meet(fwd, ds, dt, limit, graph.w_max, n, t_cols, t_w)
        if mu <= 2.0 * limit:
            graph._learn_detour(mu, graph.rho * gap)
            u, v = meet
            head = _walk(ps, u, n)[::-1]
            tail = _walk(pt, v, n + 1) if v != n + 1 else [n + 1]
            return head + tail, mu
        if not math.isfinite(mu):
            # The two balls never met: one unlimited search costs less than regrowing both.
            path, cost = _dijkstra_full_pair(graph, src, dst, direct_cost)
            graph._learn_detour(cost, graph.rho * gap)
            return path, cost
        lam = mu / 2.0  # mu bounds the optimum, so this radius cannot miss again


def _meet(m, ds, dt, limit, w_max, n, t_cols, t_w):
    """Best ``ds[u] + w + dt[v]`` over the edges where the optimum can straddle."""
    best, meet = math.inf, None
    # Goal attachment edges g -> T (the backward search holds them as T -> g).
    if len(t_cols):
        c = ds[t_cols] + t_w
        j = int(np.argmin(c))
        if c[j] < best:
            best, meet = float(c[j]), (int(t_cols[j]), n + 1)
    # The last node of the optimal path settled from S lies in the outer shell.
    ds_real = ds[:n]
    rows = np.flatnonzero(ds_real >= limit - w_max - 1e-12 * max(limit, 1.0))
    rows = rows[np.isfinite(ds_real[rows])]
    rows = np.append(rows, n)
    ptr = m.indptr
    counts = ptr[rows + 1] - ptr[rows]
    pos = _ranges(ptr[rows], counts)
    if len(pos):
        r = np.repeat(rows, counts)
        cols = m.indices[pos]
        c = ds[r] + m.data[pos] + dt[cols]
        j = int(np.argmin(c))
        if c[j] < best:
            best, meet = float(c[j]), (int(r[j]), int(cols[j]))
    return best, meet


def _astar_pair(graph, src, dst, direct_cost, s_pt, t_pt):
    """A* as Dijkstra on reduced weights inside a growing ellipse (see module docstring).

    The sub-graph's local node 0 is a dead end standing for every node outside the
    ellipse, 1..k are the selected nodes and k + 1 is the start S, so edges leaving the
    ellipse need no filtering pass.
    """
    coords = graph._coords
    n = graph.n_nodes
    s_cols, s_w = src
    t_cols, t_w = dst
    s_pt = np.asarray(s_pt, np.float64)
    t_pt = np.asarray(t_pt, np.float64)
    rho = graph.rho
    for cols, w, pt in ((s_cols, s_w, s_pt), (t_cols, t_w, t_pt)):
        # Attachment edges must keep the heuristic consistent too.
        length = np.hypot(*(coords[cols] - pt).T) if len(cols) else np.zeros(0)
        pos = length > 0
        if pos.any():
            rho = min(rho, float(np.min(w[pos] / length[pos])))
    gap = float(np.hypot(*(s_pt - t_pt)))
    if math.isfinite(direct_cost) and gap > 0:
        rho = min(rho, direct_cost / gap)
    h_s = rho * gap
    buckets = graph._buckets_info()
    if graph._loc is None:
        graph._loc = np.zeros(n, np.int64)
    loc = graph._loc
    ptr, ind, data = graph._fwd.indptr, graph._fwd.indices, graph._fwd.data
    c = buckets.centre
    ell = rho * (np.hypot(*(c - s_pt).T) + np.hypot(*(c - t_pt).T) - 2.0 * buckets.radius
                 - gap)
    slack = (graph._first_guess() - 1.0) * h_s + 2.0 * graph.w_mean
    while True:
        limit = slack * (1.0 + LIMIT_EPS)
        starts, stops = _merge_runs(buckets.start[ell <= limit], buckets.stop[ell <= limit])
        idx = _ranges(starts, stops - starts)
        k = len(idx)
        h = np.zeros(k + 2)
        h[1:k + 1] = rho * np.hypot(*(coords[idx] - t_pt).T)
        h[k + 1] = h_s
        loc[idx] = np.arange(1, k + 1)
        try:
            e_lo, e_hi = ptr[starts], ptr[stops]
            cols = loc[np.concatenate([ind[a:b] for a, b in zip(e_lo, e_hi)] or [[]])
                       .astype(np.int64)]
            w = np.concatenate([data[a:b] for a, b in zip(e_lo, e_hi)] or [[]])
            sl = loc[s_cols]
            tl = loc[t_cols]
        finally:
            loc[idx] = 0
        counts = ptr[idx + 1] - ptr[idx]
        red = w + h[cols] - np.repeat(h[1:k + 1], counts)
        s_red = s_w + h[sl] - h_s
        indptr = np.empty(k + 3, np.int64)
        indptr[0] = indptr[1] = 0
        np.cumsum(counts, out=indptr[2:k + 2])
        indptr[k + 2] = indptr[k + 1] + len(sl)
        m = sparse.csr_matrix(
            (np.maximum(np.concatenate([red, s_red]), 0.0),
             np.concatenate([cols, sl]).astype(np.int32), indptr.astype(np.int32)),
            shape=(k + 2, k + 2))
        dist, pred = csgraph.dijkstra(m, directed=True, indices=k + 1,
                                      return_predecessors=True, limit=limit)
        best, path = math.inf, None
        t_ok = tl > 0
        if t_ok.any():
            total = dist[tl[t_ok]] + t_w[t_ok] - h[tl[t_ok]]
            j = int(np.argmin(total))
            if math.isfinite(total[j]):
                best = float(total[j])
                local = np.array(_walk(pred, tl[t_ok][j], k + 1)[::-1][1:], np.int64)
                path = [n] + idx[local - 1].tolist() + [n + 1]
        if math.isfinite(direct_cost) and direct_cost - h_s <= best:
            best, path = direct_cost - h_s, [n, n + 1]
        if best <= limit:
            graph._learn_detour(best + h_s, h_s)
            return path, best + h_s
        if math.isfinite(best):
            slack = best
        elif math.isinf(slack):
            return None, math.inf  # an unlimited search over every node found nothing
        elif k == n:
            slack = math.inf
        else:
            slack *= 4.0


def _merge_runs(starts, stops):
    """Merge touching ranges [start, stop) (sorted) into maximal spans."""
    if len(starts) == 0:
        return starts, stops
    new = np.ones(len(starts), bool)
    new[1:] = starts[1:] != stops[:-1]
    last = np.append(np.flatnonzero(new)[1:] - 1, len(starts) - 1)
    return starts[new], stops[last]


def _bfs_pair(graph, src, dst, direct_cost):
    n = graph.n_nodes
    s_cols, s_w = _with_direct(src, direct_cost, n)
    m = graph._fwd.augmented(s_cols, s_w, [], [])
    hops, pred = csgraph.dijkstra(m, directed=True, indices=n, return_predecessors=True,
                                  unweighted=True)
    path, _ = _close_at_goal(hops, pred, (dst[0], np.ones(len(dst[0]))), n)
    if path is None:
        return None, math.inf
    # Summed weights of the hop-shortest path (virtual edges by their attachment cost).
    cost = 0.0
    s_lookup = dict(zip(s_cols.tolist(), s_w.tolist()))
    t_lookup = dict(zip(dst[0].tolist(), dst[1].tolist()))
    for a, b in zip(path[:-1], path[1:]):
        if a == n:
            cost += s_lookup[b]
        elif b == n + 1:
            cost += t_lookup[a]
        else:
            cost += graph._path_cost(np.array([a, b]))
    return path, cost


def _ranges(starts, counts):
    """Concatenation of ``arange(s, s + c)`` for each pair, vectorised."""
    counts = np.asarray(counts, dtype=np.int64)
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offsets = np.cumsum(counts) - counts
    return np.repeat(np.asarray(starts, np.int64) - offsets, counts) + np.arange(total)
