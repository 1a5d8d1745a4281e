"""Occupancy grids with Nav2 map_server semantics, inflation and batched collision checks.

``data[row, col]`` is in ROS ``nav_msgs/OccupancyGrid`` order (row 0 at the map origin,
the *bottom* row of the image): 0 free, 100 occupied, -1 unknown, 1..99 in ``scale``
mode. World coordinates are metres in the map frame.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import yaml

FREE = 0
OCCUPIED = 100
UNKNOWN = -1
LETHAL_THRESHOLD = 65  # [%] occupancy at or above which a cell blocks the robot
MODES = ('trinary', 'scale', 'raw')
SEGMENT_PIECE = 8.0  # [cells] segments_free counts the box of pieces this long a side

# Limits of what a map file (or message) may hold. A real building at 5 cm is a few
# million cells; the limits stop a crafted file from taking the host's memory or time.
MAX_CELLS = 100_000_000      # cells: 100 MB as int8 (inflation and roadmaps need ~10x)
MAX_IMAGE_BYTES = 1 << 30    # [bytes] map image file (a 100 M-cell 8-bit PGM is 100 MB)
MAX_YAML_BYTES = 64 << 10    # [bytes] map YAML (a real one is a few lines)
MAX_YAML_DEPTH = 8           # nested collections in a map YAML (origin is depth 2)
MAX_YAML_NODES = 10_000      # YAML nodes after alias expansion (an alias bomb has billions)
RESOLUTION_RANGE = (1e-4, 1e3)  # [m/cell] 0.1 mm .. 1 km: exact enough as float32
MAX_COORDINATE = 1e7         # [m] bound on |origin x, y| and on the map's extent
HEADER_BYTES = 64 << 10      # [bytes] most a PGM header (with comments) may take
CHUNK_CELLS = 1 << 20        # cells converted at a time (bounds the index temporaries)
CELL_INDEX_BOUND = float(1 << 62)  # |cell index| clip: far outside any grid, inside int64


class MapLoadError(ValueError):
    """A map file or its YAML description is missing, malformed, inconsistent or too large."""


@dataclass(frozen=True)
class MapLimits:
    """Bounds a map file must keep before it is decoded (cells, image and YAML bytes)."""

    max_cells: int = MAX_CELLS
    max_image_bytes: int = MAX_IMAGE_BYTES
    max_yaml_bytes: int = MAX_YAML_BYTES


def resolution_error(resolution) -> Optional[str]:
    """Why ``resolution`` [m/cell] is unusable, or None.

    It must be finite and within RESOLUTION_RANGE: 1e-300 passes ``> 0`` but is 0 as
    float32 (the message type) and overflows cell indices.
    """
    lo, hi = RESOLUTION_RANGE
    try:
        res = float(resolution)
    except (TypeError, ValueError):
        return f'resolution must be a number [m/cell], got {resolution!r}'
    if not (math.isfinite(res) and lo <= res <= hi):
        return f'resolution must be > 0 and within [{lo:g}, {hi:g}] m/cell, got {res!r}'
    return None


def origin_error(origin) -> Optional[str]:
    """Why ``origin`` (x [m], y [m], yaw [rad]) is unusable, or None (finite, |x|, |y| bounded)."""
    if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
        return f'origin must be finite [x, y, yaw], got {list(origin)}'
    if max(abs(origin[0]), abs(origin[1])) > MAX_COORDINATE:
        return f'origin {list(origin)[:2]} lies more than {MAX_COORDINATE:g} m from 0'
    return None


def extent_error(shape, resolution: float) -> Optional[str]:
    """Why a grid of ``shape`` (rows, cols) at ``resolution`` [m/cell] is too large, or None."""
    extent = max(shape) * resolution if len(shape) else 0.0
    if extent > MAX_COORDINATE:
        return f'the map spans {extent:g} m, more than {MAX_COORDINATE:g} m'
    return None


def distance_to_true_reference(mask: np.ndarray) -> np.ndarray:
    """Float64 (H, W): Euclidean distance [cells] from each cell to the nearest True cell.

    The specification of :func:`distance_to_true`: scipy's exact EDT (Maurer et al. 2003).
    """
    # Imported here: scipy.ndimage costs ~0.3 s of start-up in every process that only
    # converts grids (controller, navigator, the bringup).
    from scipy import ndimage
    return ndimage.distance_transform_edt(~mask)


def distance_to_true(mask: np.ndarray) -> np.ndarray:
    """:func:`distance_to_true_reference`, bit for bit, about 6x faster where ``edt`` is.

    seung-lab's ``edt`` (Felzenszwalb & Huttenlocher 2012) gives squared distances in
    float32: integers, so exact below 2**24, and their float64 square root is scipy's.
    Every node that inflates a map pays this at start-up (0.17 s against 0.03 s on
    warehouse). Grids whose diagonal could pass that bound, or a host without ``edt``
    (a distro install), take scipy's.
    """
    try:
        import edt
    except ImportError:
        return distance_to_true_reference(mask)
    if mask.ndim != 2 or mask.shape[0] ** 2 + mask.shape[1] ** 2 >= 1 << 24 or not mask.any():
        return distance_to_true_reference(mask)
    squared = edt.edtsq(np.ascontiguousarray(~mask), black_border=False, parallel=1)
    return np.sqrt(squared, dtype=np.float64)


@dataclass
class OccupancyGrid:
    """A 2-D occupancy grid in the map frame.

    Attributes
    ----------
    data : (H, W) int8
        Occupancy per cell, ROS order (row 0 at the origin).
    resolution : float
        Cell edge length [m/cell].
    origin : tuple of float
        Pose of the lower-left corner of cell (0, 0): x [m], y [m], yaw [rad].

    """

    data: np.ndarray
    resolution: float
    origin: tuple = (0.0, 0.0, 0.0)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        self.data = np.ascontiguousarray(self.data, dtype=np.int8)
        if self.data.ndim != 2:
            raise MapLoadError(f'occupancy data must be 2-D, got shape {self.data.shape}')
        res = float(self.resolution)
        error = resolution_error(res) or extent_error(self.data.shape, res)
        if error:
            raise MapLoadError(error)
        self.resolution = res
        origin = tuple(float(v) for v in self.origin)
        if len(origin) == 2:
            origin = origin + (0.0,)
        error = origin_error(origin)
        if error:
            raise MapLoadError(error)
        self.origin = origin
        self._cos = math.cos(origin[2])
        self._sin = math.sin(origin[2])

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_yaml(cls, path: str, limits: 'MapLimits' = None) -> 'OccupancyGrid':
        """Load a Nav2 map_server map (YAML + image); the image path is relative to the YAML.

        Raises MapLoadError with the reason for a missing, malformed or oversized file
        (``limits``, default :class:`MapLimits`).
        """
        return MapFile.read(path, limits).decode()

    def to_yaml(self, path: str) -> str:
        """Save as a map_server map (YAML + binary PGM beside it), as Nav2's map_saver does.

        Trinary: free -> 254, occupied (>= LETHAL_THRESHOLD) -> 0, anything else -> 205,
        with thresholds 0.65 / 0.1 (205 is 0.196 occupied), so :meth:`from_yaml` reads back
        0 / 100 / -1 exactly. Returns the YAML path.
        """
        base = os.path.splitext(path)[0]
        image = base + '.pgm'
        pixels = np.full(self.data.shape, 205, dtype=np.uint8)
        pixels[self.data == FREE] = 254
        pixels[self.data >= LETHAL_THRESHOLD] = 0
        with open(image, 'wb') as f:
            f.write(b'P5\n%d %d\n255\n' % (self.width, self.height))
            f.write(np.flipud(pixels).tobytes())
        meta = {'image': os.path.basename(image), 'mode': 'trinary',
                'resolution': self.resolution, 'origin': list(self.origin), 'negate': 0,
                'occupied_thresh': 0.65, 'free_thresh': 0.1}
        with open(path, 'w') as f:
            yaml.safe_dump(meta, f, default_flow_style=None)
        return path

    # ------------------------------------------------------------------ geometry
    @property
    def height(self) -> int:
        """Number of rows."""
        return self.data.shape[0]

    @property
    def width(self) -> int:
        """Number of columns."""
        return self.data.shape[1]

    def content_hash(self) -> str:
        """SHA-1 of the cells, resolution and origin: a cache key for derived data."""
        h = hashlib.sha1(self.data.tobytes())
        h.update(np.asarray(self.data.shape + (0,), np.int64).tobytes())
        h.update(np.asarray((self.resolution,) + self.origin, np.float64).tobytes())
        return h.hexdigest()

    def world_to_continuous(self, points) -> np.ndarray:
        """Map-frame points (N, 2) [m] -> continuous cell coordinates (N, 2), (col, row)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        dx = p[:, 0] - self.origin[0]
        dy = p[:, 1] - self.origin[1]
        u = (self._cos * dx + self._sin * dy) / self.resolution
        v = (-self._sin * dx + self._cos * dy) / self.resolution
        return np.stack([u, v], axis=1)

    def world_to_cell(self, points) -> np.ndarray:
        """Map-frame points (N, 2) [m] -> integer cells (N, 2) as (col, row); may be outside."""
        c = self.world_to_continuous(points)
        c = np.nan_to_num(c, nan=-1.0, posinf=-1.0, neginf=-1.0)
        # A finite but huge coordinate (1e300 m) must stay outside, not wrap around int64.
        return np.floor(np.clip(c, -CELL_INDEX_BOUND, CELL_INDEX_BOUND)).astype(np.int64)

    def cell_to_world(self, cells) -> np.ndarray:
        """Cells (N, 2) as (col, row) -> map-frame coordinates (N, 2) of the cell centres [m]."""
        c = np.asarray(cells, dtype=np.float64).reshape(-1, 2) + 0.5
        u = c[:, 0] * self.resolution
        v = c[:, 1] * self.resolution
        x = self.origin[0] + self._cos * u - self._sin * v
        y = self.origin[1] + self._sin * u + self._cos * v
        return np.stack([x, y], axis=1)

    def in_bounds(self, cells) -> np.ndarray:
        """Boolean (N,): cell (col, row) lies inside the grid."""
        c = np.asarray(cells).reshape(-1, 2)
        return (c[:, 0] >= 0) & (c[:, 0] < self.width) & (c[:, 1] >= 0) & (c[:, 1] < self.height)

    def bounds(self) -> tuple:
        """Axis-aligned map-frame bounding box ``(xmin, ymin, xmax, ymax)`` [m] of the grid."""
        corners = self.cell_to_world(
            np.array([[0, 0], [self.width, 0], [0, self.height], [self.width, self.height]])
            - 0.5)
        return (*corners.min(axis=0), *corners.max(axis=0))

    # ------------------------------------------------------------------ free space
    def blocked(self, allow_unknown: bool = False) -> np.ndarray:
        """Boolean (H, W): the cell blocks the robot (occupied, or unknown unless allowed)."""
        key = ('blocked', bool(allow_unknown))
        if key not in self._cache:
            mask = self.data >= LETHAL_THRESHOLD
            if not allow_unknown:
                mask = mask | (self.data < 0)
            self._cache[key] = mask
        return self._cache[key]

    def free_mask(self, allow_unknown: bool = False) -> np.ndarray:
        """Boolean (H, W): the robot's centre may be in this cell."""
        return ~self.blocked(allow_unknown)

    def clearance(self, allow_unknown: bool = False) -> np.ndarray:
        """Float (H, W): distance [m] from each cell centre to the nearest blocked cell centre.

        Blocked cells have 0; a grid with no blocked cell has +inf everywhere.
        """
        key = ('clearance', bool(allow_unknown))
        if key not in self._cache:
            blocked = self.blocked(allow_unknown)
            if not blocked.any():
                dist = np.full(self.data.shape, np.inf)
            else:
                dist = distance_to_true(blocked) * self.resolution
            self._cache[key] = dist
        return self._cache[key]

    def inflate(self, robot_radius: float, allow_unknown: bool = False) -> 'OccupancyGrid':
        """Return a copy with every cell near a blocked cell occupied.

        A cell whose centre is within ``robot_radius`` [m] of a blocked cell centre
        becomes occupied (100), as Nav2's inscribed inflation does.
        Unknown cells stay -1 so that ``allow_unknown`` keeps its meaning on the result;
        with ``allow_unknown``, unknown cells within ``robot_radius`` of a lethal cell
        become occupied too (else the robot could pass that close to it through them).
        """
        if not math.isfinite(robot_radius) or robot_radius < 0.0:
            raise ValueError(f'robot_radius must be >= 0 m, got {robot_radius}')
        data = self.data.copy()
        if robot_radius > 0.0:
            near = self.clearance(allow_unknown) <= robot_radius
            data[near & ((data >= 0) | bool(allow_unknown))] = OCCUPIED
        return OccupancyGrid(data, self.resolution, self.origin)

    def is_free(self, points, allow_unknown: bool = False) -> np.ndarray:
        """Boolean (N,): each map-frame point [m] is inside the map in a free cell.

        Non-finite coordinates are never free.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        cells = self.world_to_cell(p)
        ok = self.in_bounds(cells) & np.isfinite(p).all(axis=1)
        out = np.zeros(len(p), dtype=bool)
        # Index the cached mask: free_mask() would build a whole-map array on every call.
        out[ok] = ~self.blocked(allow_unknown)[cells[ok, 1], cells[ok, 0]]
        return out

    def segments_free(self, p, q, allow_unknown: bool = False) -> np.ndarray:
        """Boolean (N,): the straight segment p[i] -> q[i] (map frame, m) crosses only free cells.

        Exact at grid resolution: every cell the segment passes through, plus the cells of
        both end points, is tested (the cells of an Amanatides & Woo 1987 grid traversal,
        found from the grid-line crossings, vectorised over all segments at once).
        Boxes first: each segment's cell bounding box is counted in O(1) (a summed-area
        table). A box with no blocked cell clears its segment; one with only blocked cells
        blocks it (the segment crosses at least its own end cell). The others are cut
        into pieces of at most ``SEGMENT_PIECE`` cells a side, whose boxes are counted the
        same way, and only the pieces still mixed are traversed cell by cell.
        :meth:`segments_free_plain` traverses every segment whole: the same answer, the
        specification this is tested equal to.
        """
        a = self.world_to_continuous(p)
        b = self.world_to_continuous(q)
        result = self._inside(a, b)
        owner = np.flatnonzero(result)
        table = self._blocked_table(allow_unknown)
        owner, a, b = _box_test(table, result, owner, a[owner], b[owner])
        if len(owner):
            owner, a, b = _box_test(table, result, *_pieces(owner, a, b))
        self._traverse(result, owner, a, b, allow_unknown)
        return result

    def segments_free_plain(self, p, q, allow_unknown: bool = False) -> np.ndarray:
        """:meth:`segments_free` by traversing every segment whole (its specification)."""
        a = self.world_to_continuous(p)
        b = self.world_to_continuous(q)
        result = self._inside(a, b)
        owner = np.flatnonzero(result)
        self._traverse(result, owner, a[owner], b[owner], allow_unknown)
        return result

    def _traverse(self, result, owner, a, b, allow_unknown: bool):
        """Set ``result[owner[i]]`` False where a[i] -> b[i] [cells] crosses a blocked cell."""
        if len(owner):
            seg, cells = traversed_cells(a, b)
            hit = self.blocked(allow_unknown).ravel()[cells[:, 1] * self.width + cells[:, 0]]
            result[owner[seg[hit]]] = False

    def _inside(self, a, b) -> np.ndarray:
        """Boolean (N,): both ends (continuous cell coordinates) lie inside the grid.

        The grid is convex, so such a segment lies inside; an end outside lies in a cell
        that is not free, so any other segment is never free.
        """
        size = np.array([self.width, self.height], dtype=np.float64)
        return ((a >= 0.0) & (a < size) & (b >= 0.0) & (b < size)).all(axis=1)

    def _blocked_table(self, allow_unknown: bool) -> np.ndarray:
        """Summed-area table (H+1, W+1) of ``blocked``: ``t[r, c]`` counts rows < r, cols < c."""
        key = ('blocked_table', bool(allow_unknown))
        if key not in self._cache:
            # Rows first into a contiguous array, then columns in place: 3x faster than
            # writing either pass into the strided view of the padded table.
            inner = np.cumsum(self.blocked(allow_unknown), axis=1, dtype=np.int32)
            np.cumsum(inner, axis=0, out=inner)
            table = np.zeros((self.height + 1, self.width + 1), dtype=np.int32)
            table[1:, 1:] = inner
            self._cache[key] = table
        return self._cache[key]


def _pieces(owner, a, b):
    """Segments a[i] -> b[i] [cells] cut into parts of at most SEGMENT_PIECE cells a side.

    Returns ``(owner of each part, part starts, part ends)``.
    """
    k = np.maximum(np.ceil(np.abs(b - a).max(axis=1) / SEGMENT_PIECE), 1).astype(np.int64)
    kk = np.repeat(k, k)
    j = np.arange(len(kk)) - np.repeat(np.cumsum(k) - k, k)  # part 0..k-1 of its segment
    ra, rd = np.repeat(a, k, axis=0), np.repeat(b - a, k, axis=0)
    # Both ends from the same fractions, so neighbouring parts share an end exactly.
    pa = ra + (j / kk)[:, None] * rd
    pb = np.where((j + 1 == kk)[:, None], np.repeat(b, k, axis=0),
                  ra + ((j + 1) / kk)[:, None] * rd)
    return np.repeat(owner, k), pa, pb


def _box_test(table, result, owner, a, b):
    """Decide segments (or pieces) a[i] -> b[i] [cells] of segment ``owner[i]`` by their box.

    Counts the blocked cells of each cell bounding box in the summed-area ``table``: none
    leaves ``result`` as it is, all of them sets ``result[owner]`` False. Returns
    ``(owner, a, b)`` of the mixed boxes whose segment is still free: those need a closer look.
    """
    lo = np.floor(np.minimum(a, b)).astype(np.int64)
    hi = np.floor(np.maximum(a, b)).astype(np.int64) + 1
    count = (table[hi[:, 1], hi[:, 0]] - table[lo[:, 1], hi[:, 0]]
             - table[hi[:, 1], lo[:, 0]] + table[lo[:, 1], lo[:, 0]])
    area = (hi[:, 0] - lo[:, 0]) * (hi[:, 1] - lo[:, 1])
    result[owner[count == area]] = False
    mixed = (count > 0) & (count < area) & result[owner]
    return owner[mixed], a[mixed], b[mixed]


def traversed_cells(a: np.ndarray, b: np.ndarray):
    """Cells crossed by segments a[i] -> b[i] given in continuous cell coordinates.

    Returns ``(seg, cells)``: for every crossed cell the index of its segment and the
    integer (col, row), duplicates allowed. A segment enters every cell it visits through
    a grid line, so the two cells on either side of each grid-line crossing, plus the
    start cell, are exactly the visited cells (a crossing through a lattice corner also
    lists the diagonal neighbours it touches: conservative). No sorting is needed.
    """
    n = len(a)
    fa = np.floor(a)
    fb = np.floor(b)
    d = b - a
    counts = np.abs(fb - fa).astype(np.int64)  # grid lines crossed per axis, (n, 2)
    segs = [np.arange(n), np.arange(n)]
    cells = [fa.astype(np.int64), fb.astype(np.int64)]
    for axis in (0, 1):
        other = 1 - axis
        c = counts[:, axis]
        total = int(c.sum())
        if total == 0:
            continue
        seg = np.repeat(np.arange(n), c)
        start = np.cumsum(c) - c
        k = np.arange(total) - np.repeat(start, c)  # 0..c-1 within each segment
        step = np.sign(d[seg, axis])
        # Going up, the first line crossed is floor(a) + 1; going down it is floor(a).
        line = fa[seg, axis] + (step > 0) + step * k
        t = (line - a[seg, axis]) / d[seg, axis]
        across = np.floor(a[seg, other] + t * d[seg, other]).astype(np.int64)
        line = line.astype(np.int64)
        for side in (line - 1, line):
            cell = np.empty((total, 2), dtype=np.int64)
            cell[:, axis] = side
            cell[:, other] = across
            cells.append(cell)
            segs.append(seg)
    return np.concatenate(segs), np.concatenate(cells)


# ---------------------------------------------------------------------- map files
@dataclass(frozen=True)
class MapFile:
    """A map_server YAML read and checked, with its image's size: all but the raster.

    :meth:`read` is cheap (a few ms: the YAML within limits, the image header), so a
    parameter callback can reject a bad file with the reason; :meth:`decode` does the
    heavy part and may run on a worker thread.
    """

    path: str
    image: str
    mode: str
    resolution: float
    origin: tuple
    negate: int
    occupied_thresh: float
    free_thresh: float
    width: int
    height: int
    limits: MapLimits = MapLimits()

    @classmethod
    def read(cls, path: str, limits: Optional[MapLimits] = None) -> 'MapFile':
        """Read and check the YAML at ``path`` and the header of its image; MapLoadError if bad."""
        limits = limits or MapLimits()
        meta = _read_map_yaml(path, limits)
        for key in ('image', 'resolution', 'origin'):
            if key not in meta:
                raise MapLoadError(f'map YAML {path} has no "{key}" key')
        if not isinstance(meta['image'], str) or not meta['image'].strip():
            raise MapLoadError(f'map YAML {path}: image must be a file name, '
                               f'got {_brief(meta["image"])}')
        image = os.path.join(os.path.dirname(os.path.abspath(path)), meta['image'])
        mode = meta.get('mode', 'trinary')
        if not isinstance(mode, str) or mode.strip().lower() not in MODES:
            raise MapLoadError(f'map YAML {path}: mode {_brief(mode)} is not one of {MODES}')
        origin = meta['origin']
        if not isinstance(origin, list) or len(origin) != 3:
            raise MapLoadError(f'map YAML {path}: origin must be [x, y, yaw], '
                               f'got {_brief(origin)}')
        try:
            resolution = _number(meta['resolution'])
            origin = tuple(_number(v) for v in origin)
            negate = int(_number(meta.get('negate', 0)))
            occ_th = _number(meta.get('occupied_thresh', 0.65))
            free_th = _number(meta.get('free_thresh', 0.25))
        except (TypeError, ValueError) as exc:
            raise MapLoadError(f'map YAML {path} has a non-numeric field: {exc}') from exc
        error = resolution_error(resolution) or origin_error(origin)
        if error:
            raise MapLoadError(f'map YAML {path}: {error}')
        if not 0.0 <= free_th < occ_th <= 1.0:
            raise MapLoadError(
                f'map YAML {path}: thresholds must satisfy 0 <= free_thresh < occupied_thresh'
                f' <= 1, got free_thresh={free_th}, occupied_thresh={occ_th}')
        width, height = probe_image(image, limits)
        error = extent_error((height, width), resolution)
        if error:
            raise MapLoadError(f'map {path}: {error}')
        return cls(path, image, mode.strip().lower(), resolution, origin, negate, occ_th,
                   free_th, width, height, limits)

    def decode(self) -> OccupancyGrid:
        """Decode the image into an OccupancyGrid (int8, ROS row order); MapLoadError if bad.

        Memory-lean: the raster is read as integer grey levels and mapped through a
        per-level table, one bounded chunk of rows at a time, never as float64 images.
        """
        levels, grey, alpha = read_levels(self.image, self.limits)
        if levels.shape != (self.height, self.width):
            raise MapLoadError(f'map image {self.image} changed while loading')
        table = pixels_to_occupancy(grey, None, self.mode, self.negate,
                                    self.occupied_thresh, self.free_thresh)
        h, w = levels.shape
        data = np.empty((h, w), dtype=np.int8)
        rows = max(1, CHUNK_CELLS // max(w, 1))
        # Image row 0 is the top; grid row 0 is the bottom (at the origin): fill flipped.
        for r0 in range(0, h, rows):
            r1 = min(h, r0 + rows)
            chunk = table[levels[r0:r1]]
            if alpha is not None and self.mode == 'scale':
                chunk[alpha[r0:r1] < 255] = UNKNOWN
            data[h - r1:h - r0] = chunk[::-1]
        return OccupancyGrid(data, self.resolution, self.origin)


def _brief(value, limit: int = 60) -> str:
    """A short repr of a YAML value (never the full expansion of a nested structure)."""
    if isinstance(value, (list, dict)):
        return f'a {type(value).__name__} of {len(value)} items'
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + '...'


def _number(value) -> float:
    """``value`` as a float; lists, mappings and None are rejected (TypeError)."""
    if value is None or isinstance(value, (list, dict)):
        raise TypeError(f'expected a number, got {_brief(value)}')
    return float(value)


def _read_map_yaml(path: str, limits: MapLimits) -> dict:
    """The mapping in a map YAML, checked for size, nesting and alias expansion first."""
    _check_file(path, 'map YAML', limits.max_yaml_bytes)
    try:
        with open(path, 'rb') as f:
            text = f.read(limits.max_yaml_bytes + 1).decode('utf-8')
        _check_yaml_shape(text)
        meta = yaml.safe_load(text)
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise MapLoadError(f'map YAML {path} is not valid YAML: {exc}') from exc
    except _YamlTooLarge as exc:
        raise MapLoadError(f'map YAML {path} is rejected: {exc}') from exc
    if not isinstance(meta, dict):
        raise MapLoadError(f'map YAML {path} must be a mapping, got {type(meta).__name__}')
    return meta


def _check_file(path: str, what: str, max_bytes: int) -> int:
    """The size [bytes] of the file ``path``; MapLoadError if missing or over ``max_bytes``."""
    if not os.path.isfile(path):
        raise MapLoadError(f'{what} not found: {path}')
    size = os.path.getsize(path)
    if size > max_bytes:
        raise MapLoadError(f'{what} {path} is {size} bytes, more than the limit of {max_bytes}')
    return size


class _YamlTooLarge(Exception):
    pass


def _check_yaml_shape(text: str):
    """Raise _YamlTooLarge for nesting beyond MAX_YAML_DEPTH or expansion beyond MAX_YAML_NODES.

    Walks the parser's events (no objects are built) and counts every node with aliases
    expanded, so a "billion laughs" document is refused after MAX_YAML_NODES steps
    instead of being expanded by whoever formats or walks the loaded value.
    """
    open_counts = []   # [nodes so far, anchor] per open collection
    anchors = {}       # anchor -> expanded node count
    total = 0

    def finish(count, anchor):
        nonlocal total
        if anchor is not None:
            anchors[anchor] = count
        if open_counts:
            open_counts[-1][0] += count
            count = open_counts[-1][0]
        else:
            total += count
            count = total
        if count > MAX_YAML_NODES:
            raise _YamlTooLarge(f'more than {MAX_YAML_NODES} YAML nodes with aliases '
                                'expanded (an alias bomb?)')

    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.ScalarEvent):
            finish(1, event.anchor)
        elif isinstance(event, yaml.AliasEvent):
            finish(anchors.get(event.anchor, 1), None)
        elif isinstance(event, yaml.CollectionStartEvent):
            open_counts.append([1, event.anchor])
            if len(open_counts) > MAX_YAML_DEPTH:
                raise _YamlTooLarge(f'nested deeper than {MAX_YAML_DEPTH} levels')
        elif isinstance(event, yaml.CollectionEndEvent):
            finish(*open_counts.pop())


# ---------------------------------------------------------------------- images
def probe_image(path: str, limits: Optional[MapLimits] = None):
    """``(width, height)`` of a map image from its header, checked against ``limits``.

    Raises MapLoadError for a missing, oversized, truncated (binary PGM) or unreadable
    file, or one with more cells than ``limits.max_cells``. Reads only the header.
    """
    limits = limits or MapLimits()
    size = _check_file(path, 'map image', limits.max_image_bytes)
    with open(path, 'rb') as f:
        head = f.read(HEADER_BYTES)
    if head[:2] in (b'P5', b'P2'):
        magic, width, height, maxval, pos = _pgm_header(head, path)
        _check_cells(path, width, height, limits)
        if magic == b'P5':
            need = width * height * (2 if maxval > 255 else 1)
            if size - pos < need:
                raise MapLoadError(f'PGM {path} is truncated: {max(0, size - pos)} of {need}'
                                   ' raster bytes present')
        return width, height
    with _open_pillow(path) as img:
        width, height = img.size
    _check_cells(path, width, height, limits)
    return width, height


def _check_cells(path, width, height, limits):
    if width * height > limits.max_cells:
        raise MapLoadError(f'map image {path} is {width} x {height} = {width * height} cells, '
                           f'more than the limit of {limits.max_cells} (max_map_cells)')


def _open_pillow(path):
    """Open ``path`` with Pillow (header only); decompression bombs become MapLoadError."""
    try:
        from PIL import Image, UnidentifiedImageError
    except ImportError as exc:  # pragma: no cover - Pillow comes with matplotlib
        raise MapLoadError(f'cannot read {path}: only PGM is supported without Pillow') from exc
    try:
        return Image.open(path)
    except Image.DecompressionBombError as exc:
        raise MapLoadError(f'map image {path} is too large (more cells than Pillow '
                           f'decodes): {exc}') from exc
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise MapLoadError(f'map image {path} is not a readable image: {exc}') from exc


def read_levels(path: str, limits: Optional[MapLimits] = None):
    """Read a map image as integer levels, the grey value of each level, and alpha.

    Returns ``(levels, grey, alpha)``: ``levels`` (H, W) uint8 or uint16 with row 0 the
    top row, ``grey[level]`` its grey value in 0..255 (float; colour averages R, G and
    B, as map_server does; 16-bit scales by 255 / 65535) and ``alpha`` (H, W) uint8 or
    None. Binary (P5) and ASCII (P2) PGM are parsed here, other formats by Pillow.
    """
    probe_image(path, limits)
    with open(path, 'rb') as f:
        head = f.read(2)
    if head in (b'P5', b'P2'):
        return _read_pgm(path) + (None,)
    with _open_pillow(path) as img:
        try:
            img.load()
            return _pillow_levels(img)
        except (OSError, SyntaxError, ValueError) as exc:
            raise MapLoadError(f'map image {path} is not a readable image: {exc}') from exc


def _pillow_levels(img):
    mode = img.mode
    width, height = img.size
    if mode == 'L':
        return np.asarray(img, dtype=np.uint8), np.arange(256, dtype=np.float64), None
    if mode in ('I', 'I;16', 'I;16B', 'I;16L', 'I;16N'):
        levels = np.clip(np.asarray(img), 0, 65535).astype(np.uint16)
        return levels, np.arange(65536, dtype=np.float64) * (255.0 / 65535.0), None
    # Colour (and palette, 1-bit, ...): the sum R + G + B is the level, grey = sum / 3.
    levels = np.empty((height, width), dtype=np.uint16)
    alpha = np.empty((height, width), dtype=np.uint8) if 'A' in mode else None
    rows = max(1, CHUNK_CELLS // max(width, 1))
    for r0 in range(0, height, rows):
        r1 = min(height, r0 + rows)
        rgba = np.asarray(img.crop((0, r0, width, r1)).convert('RGBA'), dtype=np.uint8)
        levels[r0:r1] = rgba[:, :, :3].sum(axis=2, dtype=np.uint16)
        if alpha is not None:
            alpha[r0:r1] = rgba[:, :, 3]
    return levels, np.arange(766, dtype=np.float64) / 3.0, alpha


def _pgm_header(raw: bytes, path: str):
    """Parse a PGM header: ``(magic, width, height, maxval, offset of the raster)``."""
    tokens = []
    pos = 0
    # Magic, width, height, maxval, separated by whitespace, '#' comments allowed.
    while len(tokens) < 4:
        while pos < len(raw) and raw[pos:pos + 1].isspace():
            pos += 1
        if pos >= len(raw):
            break
        if raw[pos:pos + 1] == b'#':
            while pos < len(raw) and raw[pos:pos + 1] not in (b'\n', b'\r'):
                pos += 1
            continue
        start = pos
        while pos < len(raw) and not raw[pos:pos + 1].isspace() and raw[pos:pos + 1] != b'#':
            pos += 1
        tokens.append(raw[start:pos])
    if len(tokens) < 4 or pos >= len(raw):
        if len(raw) >= HEADER_BYTES:
            raise MapLoadError(f'PGM {path} has a header longer than {HEADER_BYTES} bytes')
        raise MapLoadError(f'PGM {path} is truncated in its header')
    try:
        width, height, maxval = (int(t) for t in tokens[1:])
    except ValueError as exc:
        raise MapLoadError(f'PGM {path} has a malformed header: {tokens}') from exc
    if width <= 0 or height <= 0 or not 0 < maxval < 65536:
        raise MapLoadError(f'PGM {path} has invalid size {width}x{height} or maxval {maxval}')
    # Exactly one whitespace byte separates the header from the raster.
    return tokens[0], width, height, maxval, pos + 1


def _read_pgm(path: str):
    """Levels (H, W) and grey per level of a binary (P5) or ASCII (P2) PGM."""
    with open(path, 'rb') as f:
        magic, width, height, maxval, pos = _pgm_header(f.read(HEADER_BYTES), path)
        f.seek(pos)
        count = width * height
        if magic == b'P5':
            dtype = np.dtype('>u2') if maxval > 255 else np.dtype(np.uint8)
            values = np.fromfile(f, dtype=dtype, count=count)
            if len(values) < count:
                raise MapLoadError(f'PGM {path} is truncated: {len(values) * dtype.itemsize}'
                                   f' of {count * dtype.itemsize} raster bytes present')
            values = values.astype(np.uint16 if maxval > 255 else np.uint8, copy=False)
        else:
            values = _ascii_pixels(f.read(), count, maxval, path)
    # A level above maxval is malformed but possible in P5: the table covers the dtype.
    grey = np.arange(256 if maxval <= 255 else 65536, dtype=np.float64) * (255.0 / maxval)
    return values.reshape(height, width), grey


def _ascii_pixels(body: bytes, count: int, maxval: int, path: str) -> np.ndarray:
    """The first ``count`` pixels of an ASCII PGM raster, parsed a bounded chunk at a time."""
    out = np.empty(count, dtype=np.uint16)
    filled = start = 0
    space = re.compile(rb'\s')
    while filled < count and start < len(body):
        end = min(len(body), start + 8 * CHUNK_CELLS)
        if end < len(body):
            match = space.search(body, end)  # never split a number
            end = match.start() if match else len(body)
        try:
            chunk = np.array(body[start:end].split(), dtype=np.int64)
        except ValueError as exc:
            raise MapLoadError(f'ASCII PGM {path} has a non-numeric pixel') from exc
        chunk = chunk[:count - filled]
        if len(chunk) and (chunk.min() < 0 or chunk.max() > maxval):
            raise MapLoadError(f'ASCII PGM {path} has a pixel outside 0..{maxval}')
        out[filled:filled + len(chunk)] = chunk
        filled += len(chunk)
        start = end
    if filled < count:
        raise MapLoadError(f'PGM {path} is truncated: {filled} of {count} pixels present')
    return out


def pixels_to_occupancy(pixels, alpha, mode, negate, occupied_thresh, free_thresh):
    """Nav2 map_server's pixel -> occupancy rule; rows stay in image order (row 0 = top).

    As nav2_map_server's ``map_io.cpp``: ``occ = (255 - pixel) / 255`` (``shade`` when
    ``negate``), then by ``mode``: trinary (``occ > occupied_thresh`` occupied, ``occ <
    free_thresh`` free, else unknown), scale (in between is ``rint(100 * (occ - free) /
    (occupied - free))``; transparent pixels unknown) or raw (the pixel value itself when
    0..100, else unknown).
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    shade = pixels / 255.0
    occ = shade if negate else 1.0 - shade
    out = np.full(pixels.shape, UNKNOWN, dtype=np.int8)
    if mode == 'raw':
        value = np.round(pixels)
        ok = (value >= 0) & (value <= 100)
        out[ok] = value[ok].astype(np.int8)
        return out
    out[occ > occupied_thresh] = OCCUPIED
    out[occ < free_thresh] = FREE
    if mode == 'scale':
        between = (occ <= occupied_thresh) & (occ >= free_thresh)
        scaled = np.rint((occ - free_thresh) / (occupied_thresh - free_thresh) * 100.0)
        out[between] = scaled[between].astype(np.int8)
        if alpha is not None:
            out[alpha < 255] = UNKNOWN
    return out
