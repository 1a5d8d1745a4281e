"""The graph every search runs on: a directed CSR matrix with non-negative weights.

A :class:`Graph` is built once per roadmap (:meth:`Graph.from_roadmap`, or
:meth:`Graph.from_edges`; grids: :mod:`mdp_planner.core.grid_graph`). Nodes are stored in
Morton (Z-curve) order of coarse buckets, so a region of the map is a few contiguous row
ranges and the searches of :mod:`mdp_planner.core.search` walk memory in order; every
public method speaks the caller's node ids. Start and goal points join the graph as
:class:`Attachment` edges (:func:`attach`), so a query never copies the roadmap.

Shaping (:meth:`Graph.shaped`): entering node v costs
``w'(u, v) = max(w(u, v) + P(v) - R(v), min_factor * w(u, v))`` [m], with penalty ``P >= 0``
and reward ``R >= 0`` in metres. The floor keeps every weight positive, so Dijkstra's
optimum is the optimum of the shaped costs and no reward cycle can pay for itself.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

BUCKET_NODES = 24          # mean nodes per spatial bucket (Morton order granularity)
MORTON_MIN_NODES = 512     # smaller graphs keep their own node order


@dataclass
class Attachment:
    """A query point joined to graph nodes: ``point`` [m], ``nodes`` (k,) ids, ``costs`` (k,)."""

    point: np.ndarray
    nodes: np.ndarray
    costs: np.ndarray

    def __post_init__(self):
        self.point = np.asarray(self.point, dtype=np.float64).reshape(2)
        self.nodes = np.asarray(self.nodes, dtype=np.int64).reshape(-1)
        self.costs = np.asarray(self.costs, dtype=np.float64).reshape(-1)
        if len(self.nodes) != len(self.costs):
            raise ValueError(f'{len(self.nodes)} attachment nodes but {len(self.costs)} costs')
        if np.any(~np.isfinite(self.costs)) or np.any(self.costs < 0.0):
            raise ValueError('attachment costs must be finite and >= 0 (drop forbidden edges)')


# ---------------------------------------------------------------------- the graph
class Graph:
    """A directed graph with non-negative weights, held as CSR in a spatial node order.

    Build it with :meth:`from_edges`, :meth:`from_roadmap` or
    :func:`~mdp_planner.core.grid_graph.grid_graph`; node ids in every public method are
    the caller's ids (the internal order is hidden).
    ``coords`` (N, 2) [m] enable A*, attachments and the bidirectional early exit.
    """

    def __init__(self, indptr, indices, weights, coords=None, perm=None,
                 structure_symmetric=True, weight_symmetric=True):
        n = len(indptr) - 1
        self.n_nodes = n
        self.nnz = int(indptr[-1])
        self._perm = None if perm is None else np.asarray(perm, dtype=np.int64)
        if self._perm is None:
            self._rank = None
        else:
            self._rank = np.empty(n, np.int64)
            self._rank[self._perm] = np.arange(n)
        self._coords = None if coords is None else np.ascontiguousarray(coords, np.float64)
        self.structure_symmetric = bool(structure_symmetric)
        self.weight_symmetric = bool(weight_symmetric) and self.structure_symmetric
        self._lock = threading.Lock()
        self._fwd = _Buffer(indptr, indices, weights)
        self._bwd = None
        self._labels = None
        self._tree = None
        self._buckets = None
        self._loc = None
        w = self._fwd.data[:self.nnz]
        self.w_max = float(w.max()) if self.nnz else 0.0
        self.w_mean = float(w.mean()) if self.nnz else 0.0
        self.rho = self._heuristic_scale()
        # Running mean and mean deviation of cost / (rho * distance): the first radius of
        # the early-exit searches (affects speed only, never results).
        self._detour = 1.1
        self._detour_dev = 0.1

    def _first_guess(self) -> float:
        return self._detour + self._detour_dev

    def _learn_detour(self, cost, lower_bound):
        if lower_bound > 0 and math.isfinite(cost):
            ratio = min(max(cost / lower_bound, 1.0), 10.0)
            self._detour_dev = 0.8 * self._detour_dev + 0.2 * abs(ratio - self._detour)
            self._detour = 0.8 * self._detour + 0.2 * ratio

    # -------------------------------------------------------------- construction
    @classmethod
    def from_edges(cls, n, edges, weights=None, coords=None, directed=False,
                   reverse_weights=None, order='morton') -> 'Graph':
        """Graph on ``n`` nodes from an (E, 2) list of pairs ``(u, v)``.

        ``weights`` (E,) are the costs of ``u -> v`` (default: Euclidean length from
        ``coords``, else 1). Undirected (``directed=False``) adds ``v -> u`` with
        ``reverse_weights`` (default the same weight). An inf weight drops that direction;
        negative or NaN weights raise ValueError; self loops are dropped and of duplicate
        pairs the cheapest is kept. ``order='morton'`` stores nodes in spatial order when
        coordinates are given (faster searches), ``None`` keeps the given order.
        """
        n = int(n)
        edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        if len(edges) and (edges.min() < 0 or edges.max() >= n):
            raise ValueError(f'edge index out of range 0..{n - 1}')
        if coords is not None:
            coords = np.asarray(coords, dtype=np.float64).reshape(-1, 2)
            if len(coords) != n:
                raise ValueError(f'{len(coords)} coordinates for {n} nodes')
        if weights is None:
            if coords is not None:
                weights = np.linalg.norm(coords[edges[:, 1]] - coords[edges[:, 0]], axis=1)
            else:
                weights = np.ones(len(edges))
        weights = _check_weights(weights, len(edges), 'weights')
        u, v, w = edges[:, 0], edges[:, 1], weights
        if not directed:
            back = w if reverse_weights is None else _check_weights(
                reverse_weights, len(edges), 'reverse_weights')
            weight_symmetric = reverse_weights is None
            u, v, w = np.concatenate([u, v]), np.concatenate([v, u]), np.concatenate([w, back])
        else:
            weight_symmetric = False
        keep = (u != v) & np.isfinite(w)
        if not keep.all():
            u, v, w = u[keep], v[keep], w[keep]
        perm = None
        if order == 'morton' and coords is not None and n >= MORTON_MIN_NODES:
            perm = morton_order(coords)
            rank = np.empty(n, np.int64)
            rank[perm] = np.arange(n)
            u, v = rank[u], rank[v]
            coords = coords[perm]
        indptr, indices, data = _csr_min(n, u, v, w)
        structure_symmetric = not directed
        if directed:
            structure_symmetric = _is_structure_symmetric(n, indptr, indices)
        elif reverse_weights is not None:
            # One direction may have been dropped (inf) without the other.
            structure_symmetric = _is_structure_symmetric(n, indptr, indices)
        return cls(indptr, indices, data, coords, perm, structure_symmetric, weight_symmetric)

    @classmethod
    def from_roadmap(cls, roadmap, weights=None) -> 'Graph':
        """Undirected graph of a :class:`~mdp_planner.core.roadmap.Roadmap`.

        ``weights`` (E,) per edge [m] default to the edge lengths; inf removes an edge
        (a keepout-forbidden one, say).
        """
        w = roadmap.lengths if weights is None else weights
        return cls.from_edges(roadmap.n_nodes, roadmap.edges, w, coords=roadmap.nodes)

    def shaped(self, reward=None, penalty=None, min_factor: float = 0.1) -> 'Graph':
        """A copy whose weights include the cost of entering each node.

        ``w'(u, v) = max(w(u, v) + penalty[v] - reward[v], min_factor * w(u, v))`` with
        ``reward``, ``penalty`` (N,) >= 0 [m] (None: zero) and ``0 < min_factor <= 1``.
        """
        if not 0.0 < min_factor <= 1.0:
            raise ValueError(f'min_factor must be in (0, 1], got {min_factor}')
        delta = np.zeros(self.n_nodes)
        for name, values, sign in (('penalty', penalty, 1.0), ('reward', reward, -1.0)):
            if values is None:
                continue
            values = np.asarray(values, dtype=np.float64).reshape(-1)
            if len(values) != self.n_nodes or not np.all(np.isfinite(values)) \
                    or np.any(values < 0):
                raise ValueError(f'{name} must be {self.n_nodes} finite values >= 0 [m]')
            delta += sign * self._to_internal_array(values)
        b = self._fwd
        w = b.data[:self.nnz]
        new = np.maximum(w + delta[b.indices[:self.nnz]], min_factor * w)
        g = Graph(b.indptr[:self.n_nodes + 1].copy(), b.indices[:self.nnz].copy(), new,
                  self._coords, self._perm, self.structure_symmetric, weight_symmetric=False)
        g._labels = self._labels
        return g

    # -------------------------------------------------------------- views
    @property
    def coords(self) -> Optional[np.ndarray]:
        """(N, 2) node coordinates [m] in caller order, or None."""
        if self._coords is None:
            return None
        return self._coords if self._rank is None else self._coords[self._rank]

    def to_csr(self) -> sparse.csr_matrix:
        """The (N, N) weight matrix in caller ids (for comparisons and tests)."""
        n = self.n_nodes
        b = self._fwd
        m = sparse.csr_matrix((b.data[:self.nnz].copy(), b.indices[:self.nnz].copy(),
                               b.indptr[:n + 1].copy()), shape=(n, n))
        if self._perm is None:
            return m
        p = sparse.csr_matrix((np.ones(n), (self._perm, np.arange(n))), shape=(n, n))
        out = (p @ m @ p.T).tocsr()
        out.sort_indices()
        return out

    def components(self) -> np.ndarray:
        """(N,) weakly connected component label per node, caller order; cached."""
        return self._to_external_array(self._internal_labels())

    def _internal_labels(self):
        if self._labels is None:
            if self.n_nodes == 0:
                self._labels = np.zeros(0, np.int64)
            else:
                _, lab = csgraph.connected_components(self._fwd.base(self.n_nodes, self.nnz),
                                                      directed=True, connection='weak')
                self._labels = lab.astype(np.int64)
        return self._labels

    def kdtree(self) -> cKDTree:
        """The KD-tree (scipy cKDTree) of the node coordinates, internal order; cached."""
        if self._coords is None:
            raise ValueError('this graph has no node coordinates')
        if self._tree is None:
            self._tree = cKDTree(self._coords)
        return self._tree

    # -------------------------------------------------------------- id maps
    def _to_internal(self, ids):
        ids = np.asarray(ids, dtype=np.int64)
        if len(ids.reshape(-1)) and (ids.min() < 0 or ids.max() >= self.n_nodes):
            raise ValueError(f'node id out of range 0..{self.n_nodes - 1}')
        return ids if self._rank is None else self._rank[ids]

    def _to_external(self, ids):
        ids = np.asarray(ids, dtype=np.int64)
        return ids if self._perm is None else self._perm[ids]

    def _to_internal_array(self, values):
        return values if self._perm is None else values[self._perm]

    def _to_external_array(self, values):
        return values if self._rank is None else values[self._rank]

    def _path_cost(self, internal) -> float:
        b = self._fwd
        total = 0.0
        for a, c in zip(internal[:-1], internal[1:]):
            lo, hi = b.indptr[a], b.indptr[a + 1]
            hit = np.flatnonzero(b.indices[lo:hi] == c)
            if len(hit) == 0:
                return math.inf
            total += float(b.data[lo + hit].min())
        return total

    def _heuristic_scale(self) -> float:
        """Largest ``rho <= 1`` with ``w(u, v) >= rho * |x_u - x_v|`` on every edge."""
        if self._coords is None or self.nnz == 0:
            return 1.0
        b = self._fwd
        rows = np.repeat(np.arange(self.n_nodes), np.diff(b.indptr[:self.n_nodes + 1]))
        d = self._coords[b.indices[:self.nnz]] - self._coords[rows]
        length = np.hypot(d[:, 0], d[:, 1])
        pos = length > 0
        if not pos.any():
            return 1.0
        return float(min(1.0, np.min(b.data[:self.nnz][pos] / length[pos])))

    def _backward(self):
        """Buffer of the transposed graph (the graph itself when weights are symmetric)."""
        if self.weight_symmetric:
            return self._fwd
        if self._bwd is None:
            t = self._fwd.base(self.n_nodes, self.nnz).T.tocsr()
            t.sort_indices()
            self._bwd = _Buffer(t.indptr, t.indices, t.data)
        return self._bwd

    def _buckets_info(self):
        if self._buckets is None:
            self._buckets = _Buckets(self._coords)
        return self._buckets


class _Buffer:
    """CSR arrays with two spare rows (virtual S = n, T = n + 1) and spare entry capacity."""

    def __init__(self, indptr, indices, data, spare=256):
        n = len(indptr) - 1
        nnz = int(indptr[-1])
        self.n = n
        self.indptr = np.empty(n + 3, np.int32)
        self.indptr[:n + 1] = indptr
        self.indptr[n + 1:] = nnz
        self.indices = np.empty(nnz + spare, np.int32)
        self.indices[:nnz] = indices[:nnz]
        self.data = np.empty(nnz + spare, np.float64)
        self.data[:nnz] = data[:nnz]
        self._base = None

    def base(self, n, nnz):
        """The (n, n) matrix without the virtual rows (shares memory)."""
        if self._base is None:
            self._base = sparse.csr_matrix(
                (self.data[:nnz], self.indices[:nnz], self.indptr[:n + 1]), shape=(n, n))
        return self._base

    def augmented(self, s_cols, s_w, t_cols, t_w):
        """(n+2, n+2) matrix whose rows S and T hold the given edges; valid until next call."""
        n = self.n
        nnz = int(self.indptr[n])
        k1, k2 = len(s_cols), len(t_cols)
        need = nnz + k1 + k2
        if need > len(self.indices):
            grow = max(need - nnz, 256) * 2
            self.indices = np.concatenate([self.indices[:nnz], np.empty(grow, np.int32)])
            self.data = np.concatenate([self.data[:nnz], np.empty(grow, np.float64)])
            self._base = None
        self.indices[nnz:nnz + k1] = s_cols
        self.data[nnz:nnz + k1] = s_w
        self.indices[nnz + k1:need] = t_cols
        self.data[nnz + k1:need] = t_w
        self.indptr[n + 1] = nnz + k1
        self.indptr[n + 2] = need
        return sparse.csr_matrix((self.data[:need], self.indices[:need], self.indptr),
                                 shape=(n + 2, n + 2))


class _Buckets:
    """Coarse square buckets of the (Morton-ordered) nodes: contiguous index ranges."""

    def __init__(self, coords):
        n = len(coords)
        lo = coords.min(axis=0)
        span = np.maximum(coords.max(axis=0) - lo, 1e-9)
        # Power-of-two fractions of the span, as in morton_order, so a bucket is one run.
        want = math.sqrt(span[0] * span[1] * BUCKET_NODES / max(n, 1))
        level = int(np.clip(math.floor(math.log2(span.max() / max(want, 1e-12))), 0, 12))
        size = float(span.max()) * (1.0 + 1e-12) / 2 ** level
        cell = np.floor((coords - lo) / size).astype(np.int64)
        key = cell[:, 1] * (int(cell[:, 0].max()) + 1) + cell[:, 0]
        # In Morton order each bucket's nodes are consecutive except where the curve
        # re-enters it; runs of equal keys are the ranges.
        change = np.flatnonzero(np.diff(key)) + 1
        self.start = np.concatenate([[0], change]).astype(np.int64)
        self.stop = np.concatenate([change, [n]]).astype(np.int64)
        run_cell = cell[self.start]
        self.centre = lo + (run_cell + 0.5) * size
        self.radius = size * math.sqrt(0.5)


def _check_weights(weights, n, name):
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(w) != n:
        raise ValueError(f'{name} has {len(w)} values for {n} edges')
    if np.any(np.isnan(w)) or np.any(w < 0):
        raise ValueError(f'{name} must be >= 0 (NaN and negative weights break Dijkstra)')
    return w


def _csr_min(n, u, v, w):
    """CSR arrays (int32 indices, sorted rows) keeping the minimum weight of duplicates."""
    # scipy's coo -> csr is a counting sort (several times faster than sorting the pairs),
    # but it sums duplicates: only when there are none is its answer ours.
    m = sparse.csr_matrix((w, (u, v)), shape=(n, n))
    if m.nnz == len(u):
        m.sort_indices()
        return m.indptr.astype(np.int32), m.indices.astype(np.int32), m.data.astype(np.float64)
    key = u * n + v
    order = np.argsort(key, kind='stable')
    key, v, w = key[order], v[order], w[order]
    first = np.ones(len(key), bool)
    first[1:] = key[1:] != key[:-1]
    starts = np.flatnonzero(first)
    key, v, w = key[starts], v[starts], np.minimum.reduceat(w, starts)
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(key // n, minlength=n), out=indptr[1:])
    return indptr.astype(np.int32), v.astype(np.int32), w.astype(np.float64)


def _is_structure_symmetric(n, indptr, indices):
    m = sparse.csr_matrix((np.ones(len(indices)), indices, indptr), shape=(n, n))
    return (m != m.T).nnz == 0


def morton_order(coords, bits: int = 16) -> np.ndarray:
    """Permutation sorting points (N, 2) along a Morton (Z-order) curve, ``bits`` per axis."""
    coords = np.asarray(coords, dtype=np.float64).reshape(-1, 2)
    lo = coords.min(axis=0)
    span = np.maximum(coords.max(axis=0) - lo, 1e-12)
    q = np.floor((coords - lo) / span.max() * (2 ** bits - 1)).astype(np.uint64)
    return np.argsort(_spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << np.uint64(1)),
                      kind='stable')


def _spread_bits(x):
    """Insert a zero bit between the low 16 bits of each value (Morton interleave)."""
    x = x & np.uint64(0xFFFF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x00FF00FF)
    x = (x | (x << np.uint64(4))) & np.uint64(0x0F0F0F0F)
    x = (x | (x << np.uint64(2))) & np.uint64(0x33333333)
    x = (x | (x << np.uint64(1))) & np.uint64(0x55555555)
    return x


# ---------------------------------------------------------------------- query points
def attach(graph: Graph, point, segments_free, k: int = 10, cost=None) -> Attachment:
    """Join ``point`` [m] to up to ``k`` nearest graph nodes it can see.

    Candidates are tried nearest first in growing rounds (4k, 16k, ...), each round's
    segments checked in one ``segments_free(p, q)`` call; ``cost(p, q)`` gives the edge
    costs (default: length; inf drops the edge). Uses the graph's cached KD-tree, so
    the roadmap is never copied.
    """
    point = np.asarray(point, dtype=np.float64).reshape(2)
    n = graph.n_nodes
    if n == 0 or k < 1:
        return Attachment(point, np.zeros(0, np.int64), np.zeros(0))
    tree = graph.kdtree()
    coords = graph._coords
    chosen, costs = [], []
    tried, want = 0, min(4 * k, n)
    while True:
        _, nb = tree.query(point, k=want)
        cand = np.atleast_1d(nb)[tried:want]
        src = np.repeat(point[None], len(cand), axis=0)
        c = cost(src, coords[cand]) if cost is not None else np.hypot(
            *(coords[cand] - point).T)
        ok = segments_free(src, coords[cand]) & np.isfinite(c)
        need = k - sum(len(x) for x in chosen)
        chosen.append(cand[ok][:need])
        costs.append(c[ok][:need])
        if sum(len(x) for x in chosen) >= k or want >= n:
            break
        tried, want = want, min(4 * want, n)
    nodes = np.concatenate(chosen)
    return Attachment(point, graph._to_external(nodes), np.concatenate(costs))
