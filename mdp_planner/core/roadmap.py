"""Probabilistic roadmaps (PRM, Kavraki et al. 1996) over an occupancy grid.

A :class:`Roadmap` is an undirected graph of collision-free milestones in the map frame
[m] joined by straight, collision-free edges; :func:`build_prm` builds one on the grid
inflated by the robot radius and can cache it on disk; :func:`build_roadmap` builds the
one map_node publishes, from its :class:`RoadmapSettings`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import tempfile

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.settings import known_fields

logger = logging.getLogger(__name__)

CONNECTIONS = ('knn', 'prm_star')
SAMPLERS = ('uniform', 'gaussian', 'bridge', 'passage')
DEFAULT_SAMPLER = 'passage'  # the most reliable through 0.7 m doors (benchmarks/prm.py)
NARROW_FRACTION = 0.2  # share of the milestones a narrow-passage sampler places
PASSAGE_WIDTH = 1.0  # [m] free width (after inflation) at or below which space is narrow
BRIDGE_K_FACTOR = 3  # milestones outside the largest component try this many times k
SAMPLER_ROUNDS = 20  # batches a rejection sampler (gaussian, bridge) may draw
CACHE_VERSION = 1  # bump when build_prm changes what it builds for the same parameters
CACHE_MAX_FILES = 64  # roadmaps kept in a cache directory; the least recently used go
AUTO_PER_SQRT_M2 = 200.0  # milestones per sqrt(m^2) of free space (n_samples_by_area)
AUTO_RANGE = (300, 20000)  # milestone count limits of n_samples_by_area


def default_cache_dir() -> str:
    """Roadmap cache directory: ``$XDG_CACHE_HOME/mdp_planner/roadmaps`` (~/.cache/...)."""
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return os.path.join(base, 'mdp_planner', 'roadmaps')


class Roadmap:
    """An undirected roadmap: milestones (N, 2) [m, map frame], edges (E, 2), lengths (E,) [m].

    ``edges`` rows are ``(i, j)`` with ``i < j``, no duplicates, no self loops (sorted
    lexicographically when made by :meth:`from_graph` or :func:`build_prm`);
    ``lengths[e]`` is the Euclidean length of edge ``e`` [m]. ``meta`` holds the
    parameters it was built with (a dict, saved with the roadmap).
    """

    def __init__(self, nodes, edges, lengths, meta=None):
        self.nodes = np.ascontiguousarray(nodes, dtype=np.float64).reshape(-1, 2)
        self.edges = np.ascontiguousarray(edges, dtype=np.int64).reshape(-1, 2)
        self.lengths = np.ascontiguousarray(lengths, dtype=np.float64).reshape(-1)
        self.meta = dict(meta or {})
        if len(self.lengths) != len(self.edges):
            raise ValueError(f'{len(self.edges)} edges but {len(self.lengths)} lengths')
        self._csr = None
        self._components = None

    # ------------------------------------------------------------------ building
    @classmethod
    def from_graph(cls, nodes, edges, meta=None) -> 'Roadmap':
        """Roadmap from milestones (N, 2) [m] and any list of index pairs.

        Pairs are made ``i < j``, self loops and duplicates are dropped, lengths computed.
        Raises ValueError for an index outside ``0..N-1``.
        """
        nodes = np.ascontiguousarray(nodes, dtype=np.float64).reshape(-1, 2)
        edges = _normalise_edges(np.asarray(edges, dtype=np.int64).reshape(-1, 2), len(nodes))
        return cls(nodes, edges, _edge_lengths(nodes, edges), meta)

    @classmethod
    def empty(cls, meta=None) -> 'Roadmap':
        """A roadmap with no milestones."""
        return cls(np.zeros((0, 2)), np.zeros((0, 2), np.int64), np.zeros(0), meta)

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
        """Symmetric (N, N) sparse adjacency, weight = edge length [m]; cached.

        A zero-length edge (two coincident milestones) is stored as 1e-12 m so that it
        stays an edge for scipy's graph routines.
        """
        if self._csr is None:
            n = self.n_nodes
            i, j = self.edges[:, 0], self.edges[:, 1]
            w = np.maximum(self.lengths, 1e-12)
            self._csr = sparse.csr_matrix(
                (np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                shape=(n, n))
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

    def to_networkx(self):
        """The roadmap as a ``networkx.Graph``, for analysis with networkx's algorithms.

        Node ``i`` is milestone ``i`` with attribute ``pos = (x, y)`` [m, map frame]; each
        edge has ``weight`` = its length [m]. networkx is not a runtime dependency of the
        planner: this is the one method that needs it (ImportError otherwise).
        """
        try:
            import networkx as nx
        except ImportError as exc:
            raise ImportError('Roadmap.to_networkx needs networkx: pip install networkx '
                              '(or apt install python3-networkx)') from exc
        graph = nx.Graph()
        graph.add_nodes_from((i, {'pos': (x, y)}) for i, (x, y) in enumerate(self.nodes.tolist()))
        graph.add_weighted_edges_from(zip(self.edges[:, 0].tolist(), self.edges[:, 1].tolist(),
                                          self.lengths.tolist()))
        return graph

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
            segment free in ``grid``). Candidates are tried nearest first in growing
            rounds (4k, 16k, ... nearest), so a point behind a corner still finds the
            milestones it does see.
        allow_unknown : bool
            Unknown cells count as free.

        Returns
        -------
        (Roadmap, (M,) int64)
            A new roadmap with the points appended as milestones ``N..N+M-1`` and their
            ids. A point that sees no milestone (or is itself not free) gets no edge, so
            it is a component of its own. The query points are not joined to each other.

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
        lengths = np.concatenate([self.lengths, _edge_lengths(nodes, new_edges)])
        return Roadmap(nodes, edges, lengths, self.meta), ids

    def _visible_edges(self, pts, ids, grid, k, allow_unknown):
        tree = cKDTree(self.nodes)
        with np.errstate(invalid='ignore'):
            want = grid.is_free(pts, allow_unknown)
        found = np.zeros(len(pts), dtype=np.int64)
        chosen = []
        tried = 0
        budget = 4 * k
        while tried < self.n_nodes:
            rows = np.flatnonzero(want & (found < k))
            if len(rows) == 0:
                break
            q = min(budget, self.n_nodes)
            _, nbr = tree.query(pts[rows], k=q)
            nbr = nbr.reshape(len(rows), q)[:, tried:]
            r = np.repeat(rows, nbr.shape[1])
            c = nbr.ravel()
            free = grid.segments_free(pts[r], self.nodes[c], allow_unknown)
            r, c = r[free], c[free]
            # r is sorted and each row's candidates are nearest first: keep the first
            # (k - found) visible ones of every row.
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
        """Write the roadmap to ``path`` as ``.npz``: nodes, edges, lengths and meta (JSON)."""
        with open(path, 'wb') as f:
            np.savez(f, nodes=self.nodes, edges=self.edges, lengths=self.lengths,
                     meta=np.array(json.dumps(self.meta)))

    @classmethod
    def load(cls, path) -> 'Roadmap':
        """Read a roadmap written by :meth:`save`; raises ValueError if it is malformed."""
        try:
            with np.load(path, allow_pickle=False) as data:
                nodes, edges, lengths = data['nodes'], data['edges'], data['lengths']
                meta = json.loads(str(data['meta'])) if 'meta' in data else {}
        except KeyError as exc:
            raise ValueError(f'roadmap file {path} lacks array {exc}') from exc
        except (OSError, EOFError, json.JSONDecodeError) as exc:
            raise ValueError(f'roadmap file {path} is not a readable .npz: {exc}') from exc
        if (nodes.ndim != 2 or nodes.shape[1] != 2 or edges.ndim != 2 or edges.shape[1] != 2
                or lengths.shape != (len(edges),)):
            raise ValueError(f'roadmap file {path} has bad shapes '
                             f'{nodes.shape}, {edges.shape}, {lengths.shape}')
        if len(edges) and (edges.min() < 0 or edges.max() >= len(nodes)):
            raise ValueError(f'roadmap file {path} has an edge to a missing node')
        return cls(nodes, edges, lengths, meta)

    def __repr__(self):
        return f'Roadmap(nodes={self.n_nodes}, edges={self.n_edges})'


# ---------------------------------------------------------------------- build
@dataclasses.dataclass(frozen=True)
class RoadmapSettings:
    """What map_node's roadmap is built by; its parameters of the same names."""

    robot_radius: float = 0.2          # [m] obstacles are inflated by this
    allow_unknown: bool = False        # milestones and edges may lie in unknown cells
    n_samples_by_area: bool = True     # milestones: AUTO_PER_SQRT_M2 x sqrt(free m^2)
    n_samples: int = 2000              # milestones when n_samples_by_area is false
    k_neighbors: int = 10              # neighbours per milestone (knn)
    connection: str = 'knn'            # one of CONNECTIONS
    sampler: str = DEFAULT_SAMPLER     # one of SAMPLERS
    narrow_fraction: float = NARROW_FRACTION
    passage_width: float = PASSAGE_WIDTH  # [m]
    max_edge_length: float = 5.0       # [m]
    seed: int = 0
    use_cache: bool = True             # reuse a roadmap built before (default_cache_dir)

    @classmethod
    def from_dict(cls, values: dict) -> 'RoadmapSettings':
        """Settings from a parameter dict; names that are not settings are ignored."""
        return cls(**known_fields(cls, values))


def auto_samples(grid: OccupancyGrid, robot_radius: float, allow_unknown: bool) -> int:
    """Milestone count that grows with the square root of the free area [m^2].

    Large maps are mostly open space where few milestones do; small maps need a dense
    roadmap so the decision layer has detours (tb3_sandbox: ~14 m^2 -> 740, warehouse:
    ~1200 m^2 -> 6900).
    """
    free = grid.inflate(robot_radius, allow_unknown).free_mask(allow_unknown).sum()
    area = float(free) * grid.resolution ** 2
    return int(np.clip(AUTO_PER_SQRT_M2 * np.sqrt(area), *AUTO_RANGE))


def build_roadmap(grid: OccupancyGrid, settings: RoadmapSettings = RoadmapSettings(),
                  cache_dir=None) -> Roadmap:
    """The roadmap map_node builds on ``grid`` (the raw map) with ``settings``."""
    s = settings
    n = (auto_samples(grid, s.robot_radius, s.allow_unknown) if s.n_samples_by_area
         else s.n_samples)
    return build_prm(grid, n_samples=n, k=s.k_neighbors, robot_radius=s.robot_radius,
                     seed=s.seed, connection=s.connection, sampler=s.sampler,
                     max_edge_length=s.max_edge_length, allow_unknown=s.allow_unknown,
                     narrow_fraction=s.narrow_fraction, passage_width=s.passage_width,
                     cache=s.use_cache, cache_dir=cache_dir)


def prm_star_k(n: int, dim: int = 2) -> int:
    """PRM* neighbour count k(n) = ceil(e (1 + 1/d) ln n) (Karaman & Frazzoli 2011)."""
    return max(1, int(math.ceil(math.e * (1.0 + 1.0 / dim) * math.log(max(n, 2)))))


def build_prm(grid: OccupancyGrid, n_samples: int, k: int = 10, robot_radius: float = 0.2,
              seed: int = 0, connection: str = 'knn', sampler: str = DEFAULT_SAMPLER,
              max_edge_length: float = math.inf, allow_unknown: bool = False,
              narrow_fraction: float = NARROW_FRACTION, passage_width: float = PASSAGE_WIDTH,
              cache: bool = False, cache_dir=None) -> Roadmap:
    """Build a PRM on the raw ``grid``, inflated here by ``robot_radius``.

    Steps: inflate; sample milestones in free cells; join each to its k nearest
    (cKDTree), narrow-passage milestones also to their k nearest uniform ones; check every
    candidate edge in one batched exact pass; then let milestones outside the largest
    component try their ``BRIDGE_K_FACTOR * k`` nearest for an edge to another component.

    Parameters
    ----------
    grid : OccupancyGrid
        The raw map (not inflated).
    n_samples : int
        Milestones, >= 1. Every milestone lies in a free cell of the inflated grid.
    k : int
        Neighbours per milestone for ``connection='knn'``, >= 1.
    robot_radius : float
        Inflation radius [m], >= 0.
    seed : int
        Seed of every random choice: same seed, same roadmap.
    connection : str
        ``'knn'`` (k nearest, Kavraki et al. 1996) or ``'prm_star'``
        (k = ceil(e (1 + 1/2) ln n), Karaman & Frazzoli 2011; ``k`` is then ignored).
    sampler : str
        ``'uniform'`` over the free area; or ``'passage'`` (the bridge test of every free
        cell, exact on the grid: a cell whose free run along its row or column is at
        most ``passage_width`` is narrow; one random narrow cell per block of
        ``passage_width / 4``), ``'bridge'`` (random bridge test, Hsu et al. 2003) or
        ``'gaussian'`` (Boor et al. 1999), which place ``narrow_fraction`` of the
        milestones in narrow space and the rest uniformly. Narrow-space milestones are
        also joined to their k nearest uniform milestones (see ``_candidate_edges``).
    max_edge_length : float
        Longest edge [m], > 0 (``inf``: no limit).
    allow_unknown : bool
        Unknown cells count as free (for sampling and for edges).
    narrow_fraction : float
        Share of milestones from the narrow-passage sampler, in [0, 1].
    passage_width : float
        [m] > 0: free width (after inflation) at or below which space is narrow; also
        the length scale of the bridge and gaussian samplers.
    cache : bool
        Reuse / store the roadmap in ``cache_dir`` keyed by the map's content hash and
        every parameter above.
    cache_dir : str or None
        Cache directory; None means :func:`default_cache_dir`.

    Returns
    -------
    Roadmap
        Empty (with a logged warning) when the inflated map has no free cell.

    """
    params = _check_params(grid, n_samples, k, robot_radius, seed, connection, sampler,
                           max_edge_length, allow_unknown, narrow_fraction, passage_width)
    path = None
    if cache:
        key = json.dumps({'map': grid.content_hash(), 'version': CACHE_VERSION, **params},
                         sort_keys=True)
        path = os.path.join(cache_dir or default_cache_dir(),
                            f'prm_{hashlib.sha1(key.encode()).hexdigest()}.npz')
        if os.path.isfile(path):
            try:
                roadmap = Roadmap.load(path)
                if roadmap.meta == params:
                    os.utime(path)  # recently used: the last to be pruned
                    return roadmap
            except ValueError as exc:
                logger.warning('ignoring unreadable roadmap cache %s: %s', path, exc)
    roadmap = _build(grid, params)
    if path is not None:
        _store(roadmap, path)
    return roadmap


def _build(grid, params):
    n = params['n_samples']
    allow_unknown = params['allow_unknown']
    inflated = grid.inflate(params['robot_radius'], allow_unknown)
    blocked = inflated.blocked(allow_unknown)
    if blocked.all():
        logger.warning('map has no free cell once inflated by %.3f m: empty roadmap',
                       params['robot_radius'])
        return Roadmap.empty(params)
    rng = np.random.default_rng(params['seed'])
    sampler = params['sampler']
    width = params['passage_width'] / grid.resolution  # [cells]
    narrow = np.zeros((0, 2))
    if sampler != 'uniform':
        n_narrow = int(round(params['narrow_fraction'] * n))
        narrow = NARROW_SAMPLERS[sampler](blocked, n_narrow, width, rng)
    cells = np.concatenate([_uniform_free(blocked, n - len(narrow), rng), narrow])
    # Keep every point a hair (1e-6 cell) inside its cell, so that rounding in the
    # cell -> map frame -> cell round trip can never move a milestone to a neighbour.
    whole = np.floor(cells)
    cells = whole + np.clip(cells - whole, 1e-6, 1.0 - 1e-6)
    nodes = inflated.cell_to_world(cells - 0.5)
    k = prm_star_k(n) if params['connection'] == 'prm_star' else params['k']
    tree = cKDTree(nodes)
    edges = _candidate_edges(tree, k, params['max_edge_length'], n - len(narrow))
    edges = edges[inflated.segments_free(nodes[edges[:, 0]], nodes[edges[:, 1]],
                                         allow_unknown)]
    edges = _bridge_components(tree, edges, BRIDGE_K_FACTOR * k, params['max_edge_length'],
                               inflated, allow_unknown)
    return Roadmap(nodes, edges, _edge_lengths(nodes, edges), params)


def _store(roadmap, path):
    """Write atomically (temporary file + rename), then prune the least recently used.

    A reader never sees half a file; a directory we cannot write is a warning, not an error.
    """
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix='.npz.tmp', dir=os.path.dirname(path))
        os.close(fd)
        roadmap.save(tmp)
        os.replace(tmp, path)
        folder = os.path.dirname(path)
        files = [os.path.join(folder, f) for f in os.listdir(folder)
                 if f.startswith('prm_') and f.endswith('.npz')]
        files.sort(key=os.path.getmtime)
        for old in files[:-CACHE_MAX_FILES]:
            os.remove(old)
    except OSError as exc:
        logger.warning('cannot write roadmap cache %s: %s', path, exc)


# ---------------------------------------------------------------------- samplers
# Samplers work in continuous cell coordinates (col, row) of the inflated grid.
def _uniform(free_cells, width, n, rng):
    """Draw n points uniformly over the given cells: a random cell, a random point in it."""
    return _offsets(free_cells[rng.integers(0, len(free_cells), n)], width, rng)


def _uniform_free(blocked, n, rng):
    """Draw n points uniformly over the free cells of ``blocked`` (which has one or more).

    Rejection from the whole grid costs O(n / free share), not O(cells); a grid that is
    mostly blocked lists its free cells instead.
    """
    h, w = blocked.shape
    share = 1.0 - np.count_nonzero(blocked) / blocked.size
    if share < 0.05:
        return _uniform(np.flatnonzero(~blocked.ravel()), w, n, rng)
    got, total = [], 0
    flat = blocked.ravel()
    while total < n:
        cell = rng.integers(0, blocked.size, int(1.1 * (n - total) / share) + 64)
        cell = cell[~flat[cell]][:n - total]
        got.append(cell)
        total += len(cell)
    return _offsets(np.concatenate(got), w, rng)


def _offsets(cells, w, rng):
    """Uniform random points (continuous cell coordinates) inside the given flat cells."""
    return np.stack([cells % w, cells // w], axis=1) + rng.random((len(cells), 2))


def _lookup(blocked, c):
    """(blocked, inside) per continuous cell point c (M, 2)."""
    h, w = blocked.shape
    col = np.floor(c[:, 0]).astype(np.int64)
    row = np.floor(c[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.zeros(len(c), dtype=bool)
    out[inside] = blocked[row[inside], col[inside]]
    return out, inside


def _rejection(draw, n, rng):
    """Collect n accepted points from ``draw(m, rng)`` batches (at most SAMPLER_ROUNDS)."""
    got, total = [], 0
    for _ in range(SAMPLER_ROUNDS):
        if total >= n:
            break
        pts = draw(max(4096, 8 * (n - total)), rng)
        got.append(pts)
        total += len(pts)
    if total < n:
        logger.info('narrow-passage sampler found %d of %d milestones', total, n)
    return np.concatenate(got)[:n] if got else np.zeros((0, 2))


def _gaussian(blocked, n, width, rng):
    """Boor et al. 1999: of a pair (x, x + N(0, s)), keep the free one if the other is not."""
    sigma = 0.5 * width

    def draw(m, rng):
        x = rng.random((m, 2)) * blocked.shape[::-1]
        y = x + rng.normal(0.0, sigma, (m, 2))
        xb, xin = _lookup(blocked, x)
        yb, yin = _lookup(blocked, y)
        both = xin & yin
        keep_x, keep_y = both & ~xb & yb, both & xb & ~yb
        return np.concatenate([x[keep_x], y[keep_y]])
    return _rejection(draw, n, rng) if n else np.zeros((0, 2))


def _bridge(blocked, n, width, rng):
    """Hsu et al. 2003 bridge test: both ends of a short bridge blocked, its middle free."""
    sigma = 0.5 * width
    blocked_cells = np.flatnonzero(blocked.ravel())
    if n == 0 or len(blocked_cells) == 0:
        return np.zeros((0, 2))

    def draw(m, rng):
        x = _uniform(blocked_cells, blocked.shape[1], m, rng)
        y = x + rng.normal(0.0, sigma, (m, 2))
        mid = 0.5 * (x + y)
        yb, _ = _lookup(blocked, y)
        mb, min_ = _lookup(blocked, mid)
        return mid[yb & min_ & ~mb]
    return _rejection(draw, n, rng)


def narrow_cells(blocked: np.ndarray, width: float) -> np.ndarray:
    """Flat indices (sorted) of free cells whose free run along their row or column is short.

    A cell is narrow when the run of free cells through it, along its row or along its
    column, is at most ``width`` cells long. This is the bridge test of Hsu et al. 2003
    applied to every cell with axis-aligned bridges: blocked cells (or the map edge) lie
    on both sides within ``width``. Door openings and narrow corridors are narrow; the
    middle of a room is not. Runs are found from the free/blocked transitions only.
    """
    h, w = blocked.shape
    found = []
    for axis in (1, 0):
        b = blocked if axis == 1 else np.ascontiguousarray(blocked.T)
        rows, cols = b.shape
        # Pad every line with a blocked cell at both ends: flattened, the transitions then
        # alternate run start, run end, and runs never wrap from one line to the next.
        pad = np.ones((rows, cols + 2), dtype=bool)
        pad[:, 1:-1] = b
        flat = pad.ravel()
        change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
        start, length = change[0::2], change[1::2] - change[0::2]
        short = length <= width
        start, length = start[short], length[short]
        offset = np.arange(length.sum()) - np.repeat(np.cumsum(length) - length, length)
        idx = np.repeat(start, length) + offset
        line, pos = idx // (cols + 2), idx % (cols + 2) - 1
        found.append(line * w + pos if axis == 1 else pos * w + line)
    cells = np.sort(np.concatenate(found))
    keep = np.ones(len(cells), dtype=bool)
    keep[1:] = cells[1:] != cells[:-1]
    return cells[keep]


def _passage(blocked, n, width, rng):
    """Up to n milestones in narrow cells, spread out: one random narrow cell per block."""
    cells = narrow_cells(blocked, width)
    if n == 0 or len(cells) == 0:
        return np.zeros((0, 2))
    w = blocked.shape[1]
    size = max(1, int(round(width / 4.0)))  # [cells] block edge
    row, col = cells // w, cells % w
    block = (row // size) * (w // size + 1) + col // size
    # One sort of (block, random tie-break) puts a random cell first in every block.
    order = np.argsort(block * (1 << 20) + rng.integers(0, 1 << 20, len(cells)))
    first = np.ones(len(order), dtype=bool)
    first[1:] = block[order][1:] != block[order][:-1]
    picked = cells[order[first]]
    # More than one milestone per block adds little: the rest of the budget goes uniform.
    if len(picked) > n:
        picked = np.sort(rng.choice(picked, n, replace=False))
    return _offsets(picked, w, rng)


NARROW_SAMPLERS = {'gaussian': _gaussian, 'bridge': _bridge, 'passage': _passage}


# ---------------------------------------------------------------------- edges
def _candidate_edges(tree, k, max_edge_length, n_uniform):
    """Unique pairs i < j: every node with its k nearest; narrow ones also with uniform ones.

    Milestones ``n_uniform..N-1`` come from a narrow-passage sampler. They are dense where
    the passages are, so their k nearest are mostly each other and a passage could end up
    a component of its own: each one also takes its k nearest *uniform* milestones, which
    ties the passage to the open space on both of its sides.
    """
    n, nodes = tree.n, tree.data
    if n < 2:
        return np.zeros((0, 2), np.int64)
    pairs = [_knn_pairs(tree, np.arange(n), min(k, n - 1), max_edge_length)]
    narrow = np.arange(n_uniform, n)
    if len(narrow) and n_uniform > 0:
        pairs.append(_knn_pairs(cKDTree(nodes[:n_uniform]), narrow, min(k, n_uniform),
                                max_edge_length, points=nodes[narrow]))
    return _normalise_edges(np.concatenate(pairs), n, checked=True)


def _bridge_components(tree, edges, k, max_edge_length, inflated, allow_unknown):
    """Add the free edges from milestones outside the largest component to other components.

    With k nearest neighbours a cluster of milestones can miss a neighbour it sees just
    beyond its k nearest (a corridor dense with passage milestones, a sparse corner). Only
    the milestones outside the largest component look again, at their k nearest here
    (``BRIDGE_K_FACTOR`` times the connection k), and only pairs that would join two
    components are checked, so a connected roadmap costs one component labelling.
    """
    n = tree.n
    if n < 2:
        return edges
    graph = sparse.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    count, labels = csgraph.connected_components(graph, directed=False)
    if count == 1:
        return edges
    largest = np.argmax(np.bincount(labels))
    ids = np.flatnonzero(labels != largest)
    pairs = _knn_pairs(tree, ids, min(k, n - 1), max_edge_length)
    pairs = _normalise_edges(pairs[labels[pairs[:, 0]] != labels[pairs[:, 1]]], n, checked=True)
    nodes = tree.data
    ok = inflated.segments_free(nodes[pairs[:, 0]], nodes[pairs[:, 1]], allow_unknown)
    return _normalise_edges(np.concatenate([edges, pairs[ok]]), n, checked=True)


def _knn_pairs(tree, ids, k, max_edge_length, points=None):
    """Pairs (id, neighbour) to the k nearest tree points; ``points`` not in the tree."""
    n = tree.n
    if points is None:  # the ids are tree points: skip each one's own entry
        _, nbr = tree.query(tree.data[ids], k=k + 1, distance_upper_bound=max_edge_length)
        nbr = nbr[:, 1:]
    else:
        _, nbr = tree.query(points, k=k, distance_upper_bound=max_edge_length)
        nbr = nbr.reshape(len(ids), k)
    i = np.repeat(ids, k)
    j = nbr.ravel()
    ok = j < n  # cKDTree marks "no neighbour within the bound" with index n
    return np.stack([i[ok], j[ok]], axis=1)


def _normalise_edges(edges: np.ndarray, n: int, checked: bool = False) -> np.ndarray:
    """Pairs -> sorted unique (i, j) with i < j, no self loops (sort-based, no hashing)."""
    if not checked and len(edges) and (edges.min() < 0 or edges.max() >= n):
        raise ValueError(f'edge index out of range 0..{n - 1}')
    lo = np.minimum(edges[:, 0], edges[:, 1])
    hi = np.maximum(edges[:, 0], edges[:, 1])
    code = np.sort((lo * max(n, 1) + hi)[lo != hi])
    if len(code):
        keep = np.ones(len(code), dtype=bool)
        keep[1:] = code[1:] != code[:-1]
        code = code[keep]
    return np.stack([code // max(n, 1), code % max(n, 1)], axis=1).astype(np.int64)


def _edge_lengths(nodes, edges):
    d = nodes[edges[:, 1]] - nodes[edges[:, 0]]
    return np.hypot(d[:, 0], d[:, 1])


# ---------------------------------------------------------------------- parameters
def _check_int(name, value, minimum=1):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f'{name} must be an integer >= {minimum}, got {value!r}')
    if value < minimum:
        raise ValueError(f'{name} must be >= {minimum}, got {value}')
    return int(value)


def _check_float(name, value, lo, hi=math.inf, lo_open=False, finite=True):
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number, got {value!r}') from None
    if math.isnan(value) or (finite and math.isinf(value)):
        raise ValueError(f'{name} must be a finite number, got {value}')
    if value < lo or (lo_open and value == lo) or value > hi:
        bound = f'> {lo}' if lo_open else f'>= {lo}'
        raise ValueError(f'{name} must be {bound}' + (f' and <= {hi}' if hi < math.inf else '')
                         + f', got {value}')
    return value


def _check_params(grid, n_samples, k, robot_radius, seed, connection, sampler,
                  max_edge_length, allow_unknown, narrow_fraction, passage_width):
    if not isinstance(grid, OccupancyGrid):
        raise ValueError(f'grid must be an OccupancyGrid, got {type(grid).__name__}')
    if connection not in CONNECTIONS:
        raise ValueError(f'connection must be one of {CONNECTIONS}, got {connection!r}')
    if sampler not in SAMPLERS:
        raise ValueError(f'sampler must be one of {SAMPLERS}, got {sampler!r}')
    return {
        'n_samples': _check_int('n_samples', n_samples),
        'k': _check_int('k', k),
        'robot_radius': _check_float('robot_radius', robot_radius, 0.0),
        'seed': _check_int('seed', seed, minimum=0),
        'connection': connection,
        'sampler': sampler,
        'max_edge_length': _check_float('max_edge_length', max_edge_length, 0.0,
                                        lo_open=True, finite=False),
        'allow_unknown': bool(allow_unknown),
        'narrow_fraction': _check_float('narrow_fraction', narrow_fraction, 0.0, 1.0),
        'passage_width': _check_float('passage_width', passage_width, 0.0, lo_open=True),
    }
