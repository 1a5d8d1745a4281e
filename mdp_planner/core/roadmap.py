"""Probabilistic roadmaps (PRM, Kavraki et al. 1996) over an occupancy grid.

A :class:`Roadmap` is an undirected graph of collision-free milestones in the map frame
(metres) joined by straight, collision-free edges. :func:`build_prm` samples milestones in
the free space of the grid inflated by the robot radius, joins each to its k nearest
neighbours (scipy cKDTree) and checks every candidate edge in one batched pass with
:meth:`OccupancyGrid.segments_free`, which is exact at grid resolution.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from mdp_planner.core.occupancy import OccupancyGrid

logger = logging.getLogger(__name__)

CONNECTIONS = ('knn', 'prm_star')
SAMPLERS = ('uniform',)


class Roadmap:
    """An undirected roadmap: milestones (N, 2) [m, map frame], edges (E, 2), lengths (E,) [m].

    ``edges`` rows are ``(i, j)`` with ``i < j``, unique, sorted lexicographically;
    ``lengths[e]`` is the Euclidean length of edge ``e`` [m].
    """

    def __init__(self, nodes, edges, lengths):
        self.nodes = np.ascontiguousarray(nodes, dtype=np.float64).reshape(-1, 2)
        self.edges = np.ascontiguousarray(edges, dtype=np.int64).reshape(-1, 2)
        self.lengths = np.ascontiguousarray(lengths, dtype=np.float64).reshape(-1)
        if len(self.lengths) != len(self.edges):
            raise ValueError(f'{len(self.edges)} edges but {len(self.lengths)} lengths')
        self._csr = None
        self._components = None

    # ------------------------------------------------------------------ building
    @classmethod
    def from_graph(cls, nodes, edges) -> 'Roadmap':
        """Roadmap from milestones (N, 2) [m] and any list of index pairs.

        Pairs are made ``i < j``, self loops and duplicates are dropped, lengths computed.
        """
        nodes = np.ascontiguousarray(nodes, dtype=np.float64).reshape(-1, 2)
        edges = _normalise_edges(np.asarray(edges, dtype=np.int64).reshape(-1, 2), len(nodes))
        lengths = np.linalg.norm(nodes[edges[:, 1]] - nodes[edges[:, 0]], axis=1)
        return cls(nodes, edges, lengths)

    @classmethod
    def empty(cls) -> 'Roadmap':
        """A roadmap with no milestones."""
        return cls(np.zeros((0, 2)), np.zeros((0, 2), np.int64), np.zeros(0))

    # ------------------------------------------------------------------ graph views
    @property
    def n_nodes(self) -> int:
        """Number of milestones."""
        return len(self.nodes)

    @property
    def n_edges(self) -> int:
        """Number of undirected edges."""
        return len(self.edges)

    def csr(self) -> sparse.csr_matrix:
        """Symmetric (N, N) sparse adjacency, weight = edge length [m]; cached."""
        if self._csr is None:
            n = self.n_nodes
            i, j = self.edges[:, 0], self.edges[:, 1]
            self._csr = sparse.csr_matrix(
                (np.concatenate([self.lengths, self.lengths]),
                 (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))
        return self._csr

    def components(self) -> np.ndarray:
        """(N,) int connected-component label per milestone (labels 0..C-1); cached."""
        if self._components is None:
            if self.n_nodes == 0:
                self._components = np.zeros(0, dtype=np.int64)
            else:
                _, labels = csgraph.connected_components(self.csr(), directed=False)
                self._components = labels.astype(np.int64)
        return self._components

    def degree(self) -> np.ndarray:
        """(N,) number of edges at each milestone."""
        return np.bincount(self.edges.ravel(), minlength=self.n_nodes)

    # ------------------------------------------------------------------ queries
    def connect(self, points, grid: OccupancyGrid, k: int = 10,
                allow_unknown: bool = False) -> tuple:
        """Attach query points (start, goal, ...) to the roadmap.

        Parameters
        ----------
        points : (M, 2) array_like
            Map-frame points [m].
        grid : OccupancyGrid
            The grid the roadmap was built on, *already inflated* by the robot radius.
        k : int
            Each point is joined to up to ``k`` nearest milestones it can see (straight
            segment free in ``grid``). Candidates are tried nearest first, in growing
            rounds, so a point behind a wall still finds the nodes it does see.
        allow_unknown : bool
            Unknown cells count as free.

        Returns
        -------
        (Roadmap, (M,) int64)
            A new roadmap with the points appended as milestones ``N..N+M-1`` and their
            ids. A point that sees no milestone (or is itself not free) gets no edge.

        """
        k = _check_int('k', k)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        n, m = self.n_nodes, len(pts)
        ids = np.arange(n, n + m, dtype=np.int64)
        new_edges = np.zeros((0, 2), np.int64)
        if n > 0 and m > 0:
            new_edges = self._visible_edges(pts, ids, grid, k, allow_unknown)
        nodes = np.concatenate([self.nodes, pts])
        edges = np.concatenate([self.edges, new_edges])
        lengths = np.concatenate(
            [self.lengths, np.linalg.norm(nodes[new_edges[:, 1]] - nodes[new_edges[:, 0]],
                                          axis=1)])
        return Roadmap(nodes, edges, lengths), ids

    def _visible_edges(self, pts, ids, grid, k, allow_unknown):
        tree = cKDTree(self.nodes)
        ok_pts = np.isfinite(pts).all(axis=1) & grid.is_free(pts, allow_unknown)
        found = np.zeros(len(pts), dtype=np.int64)
        chosen = []
        tried = 0
        # Rounds of 4k, 16k, ... nearest candidates until every point has k visible nodes.
        budget = 4 * k
        while True:
            want = ok_pts & (found < k)
            if not want.any() or tried >= self.n_nodes:
                break
            q = min(budget, self.n_nodes)
            rows = np.flatnonzero(want)
            _, nbr = tree.query(pts[rows], k=q)
            nbr = nbr.reshape(len(rows), q)[:, tried:]
            r = np.repeat(rows, nbr.shape[1])
            c = nbr.ravel()
            free = grid.segments_free(pts[r], self.nodes[c], allow_unknown)
            r, c = r[free], c[free]
            # Keep, per point, the nearest (k - found) visible ones of this round.
            rank = np.arange(len(r)) - np.searchsorted(r, r)
            keep = rank < (k - found[r])
            chosen.append(np.stack([c[keep], ids[r[keep]]], axis=1))
            found += np.bincount(r[keep], minlength=len(pts))
            tried = q
            budget *= 4
        if not chosen:
            return np.zeros((0, 2), np.int64)
        return np.concatenate(chosen)

    # ------------------------------------------------------------------ files
    def save(self, path) -> None:
        """Write the roadmap to an ``.npz`` file (arrays ``nodes``, ``edges``, ``lengths``)."""
        with open(path, 'wb') as f:
            np.savez(f, nodes=self.nodes, edges=self.edges, lengths=self.lengths)

    @classmethod
    def load(cls, path) -> 'Roadmap':
        """Read a roadmap written by :meth:`save`; raises ValueError if it is malformed."""
        try:
            with np.load(path, allow_pickle=False) as data:
                nodes, edges, lengths = data['nodes'], data['edges'], data['lengths']
        except KeyError as exc:
            raise ValueError(f'roadmap file {path} lacks array {exc}') from exc
        if nodes.ndim != 2 or nodes.shape[1] != 2 or edges.ndim != 2 or edges.shape[1] != 2:
            raise ValueError(f'roadmap file {path} has bad shapes {nodes.shape}, {edges.shape}')
        if len(edges) and (edges.min() < 0 or edges.max() >= len(nodes)):
            raise ValueError(f'roadmap file {path} has an edge to a missing node')
        return cls(nodes, edges, lengths)

    def __repr__(self):
        return f'Roadmap(nodes={self.n_nodes}, edges={self.n_edges})'


def _normalise_edges(edges: np.ndarray, n: int) -> np.ndarray:
    if len(edges) and (edges.min() < 0 or edges.max() >= n):
        raise ValueError(f'edge index out of range 0..{n - 1}')
    lo = np.minimum(edges[:, 0], edges[:, 1])
    hi = np.maximum(edges[:, 0], edges[:, 1])
    keep = lo != hi
    code = np.unique(lo[keep] * max(n, 1) + hi[keep])
    return np.stack([code // max(n, 1), code % max(n, 1)], axis=1).astype(np.int64)


def _check_int(name, value, minimum=1):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f'{name} must be an integer >= {minimum}, got {value!r}')
    if value < minimum:
        raise ValueError(f'{name} must be >= {minimum}, got {value}')
    return int(value)


def prm_star_k(n: int, dim: int = 2) -> int:
    """PRM* neighbour count k(n) = ceil(e (1 + 1/d) ln n) (Karaman & Frazzoli 2011)."""
    return max(1, int(math.ceil(math.e * (1.0 + 1.0 / dim) * math.log(max(n, 2)))))


def build_prm(grid: OccupancyGrid, n_samples: int, k: int = 10, robot_radius: float = 0.2,
              seed: int = 0, connection: str = 'knn', sampler: str = 'uniform',
              max_edge_length: float = np.inf, allow_unknown: bool = False) -> Roadmap:
    """Build a PRM on the raw ``grid`` inflated by ``robot_radius`` [m].

    Milestones are ``n_samples`` points in free cells of the inflated grid; each is joined
    to its ``k`` nearest neighbours (``connection='knn'``) or to ``prm_star_k(n)`` of them
    (``'prm_star'``), never farther than ``max_edge_length`` [m]; every edge is kept only
    if its straight segment crosses free cells only. Same seed, same roadmap.
    """
    if not isinstance(grid, OccupancyGrid):
        raise ValueError(f'grid must be an OccupancyGrid, got {type(grid).__name__}')
    n_samples = _check_int('n_samples', n_samples)
    k = _check_int('k', k)
    if connection not in CONNECTIONS:
        raise ValueError(f'connection must be one of {CONNECTIONS}, got {connection!r}')
    if sampler not in SAMPLERS:
        raise ValueError(f'sampler must be one of {SAMPLERS}, got {sampler!r}')
    robot_radius = float(robot_radius)
    if not math.isfinite(robot_radius) or robot_radius < 0.0:
        raise ValueError(f'robot_radius must be a finite number >= 0 m, got {robot_radius}')
    max_edge_length = float(max_edge_length)
    if math.isnan(max_edge_length) or max_edge_length <= 0.0:
        raise ValueError(f'max_edge_length must be > 0 m (inf for none), got {max_edge_length}')

    inflated = grid.inflate(robot_radius, allow_unknown)
    free = np.flatnonzero(inflated.free_mask(allow_unknown).ravel())
    if len(free) == 0:
        logger.warning('map has no free cell after inflating by %.3f m: empty roadmap',
                       robot_radius)
        return Roadmap.empty()
    rng = np.random.default_rng(seed)
    cell = free[rng.integers(0, len(free), n_samples)]
    cont = np.stack([cell % grid.width, cell // grid.width], axis=1) + rng.random((n_samples, 2))
    nodes = inflated.cell_to_world(cont - 0.5)
    if connection == 'prm_star':
        k = prm_star_k(n_samples)
    edges = _knn_edges(nodes, k, max_edge_length)
    ok = inflated.segments_free(nodes[edges[:, 0]], nodes[edges[:, 1]], allow_unknown)
    return Roadmap.from_graph(nodes, edges[ok])


def _knn_edges(nodes, k, max_edge_length):
    n = len(nodes)
    kk = min(k + 1, n)
    if kk < 2:
        return np.zeros((0, 2), np.int64)
    dist, nbr = cKDTree(nodes).query(nodes, k=kk, distance_upper_bound=max_edge_length)
    i = np.repeat(np.arange(n), kk - 1)
    j = nbr[:, 1:].ravel()
    ok = j < n
    return _normalise_edges(np.stack([i[ok], j[ok]], axis=1), n)
