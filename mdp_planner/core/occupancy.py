"""Occupancy grids with Nav2 map_server semantics, inflation and batched collision checks.

``data[row, col]`` is in ROS ``nav_msgs/OccupancyGrid`` order (row 0 at the map origin,
the *bottom* row of the image): 0 free, 100 occupied, -1 unknown, 1..99 in ``scale``
mode. World coordinates are metres in the map frame.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field

import numpy as np
import yaml
from scipy import ndimage

FREE = 0
OCCUPIED = 100
UNKNOWN = -1
LETHAL_THRESHOLD = 65  # [%] occupancy at or above which a cell blocks the robot
MODES = ('trinary', 'scale', 'raw')
SEGMENT_SPLITS = 3  # halvings of a segment near obstacles before cell traversal


class MapLoadError(ValueError):
    """A map file or its YAML description is missing, malformed or inconsistent."""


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
        if not math.isfinite(res) or res <= 0.0:
            raise MapLoadError(f'resolution must be a positive number of metres, got {res}')
        self.resolution = res
        origin = tuple(float(v) for v in self.origin)
        if len(origin) == 2:
            origin = origin + (0.0,)
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise MapLoadError(f'origin must be finite [x, y, yaw], got {self.origin}')
        self.origin = origin
        self._cos = math.cos(origin[2])
        self._sin = math.sin(origin[2])

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_yaml(cls, path: str) -> 'OccupancyGrid':
        """Load a Nav2 map_server map (YAML + image); the image path is relative to the YAML."""
        if not os.path.isfile(path):
            raise MapLoadError(f'map YAML not found: {path}')
        try:
            with open(path, 'r') as f:
                meta = yaml.safe_load(f)
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            raise MapLoadError(f'map YAML {path} is not valid YAML: {exc}') from exc
        if not isinstance(meta, dict):
            raise MapLoadError(f'map YAML {path} must be a mapping, got {type(meta).__name__}')
        for key in ('image', 'resolution', 'origin'):
            if key not in meta:
                raise MapLoadError(f'map YAML {path} has no "{key}" key')
        image = os.path.join(os.path.dirname(os.path.abspath(path)), str(meta['image']))
        mode = str(meta.get('mode', 'trinary')).strip().lower()
        if mode not in MODES:
            raise MapLoadError(f'map YAML {path}: mode "{mode}" is not one of {MODES}')
        try:
            resolution = float(meta['resolution'])
            origin = [float(v) for v in meta['origin']]
            negate = int(meta.get('negate', 0))
            occ_th = float(meta.get('occupied_thresh', 0.65))
            free_th = float(meta.get('free_thresh', 0.25))
        except (TypeError, ValueError) as exc:
            raise MapLoadError(f'map YAML {path} has a non-numeric field: {exc}') from exc
        if not resolution > 0.0:
            raise MapLoadError(f'map YAML {path}: resolution must be > 0, got {resolution}')
        if len(origin) != 3:
            raise MapLoadError(f'map YAML {path}: origin must be [x, y, yaw], got {origin}')
        if not 0.0 <= free_th < occ_th <= 1.0:
            raise MapLoadError(
                f'map YAML {path}: thresholds must satisfy 0 <= free_thresh < occupied_thresh'
                f' <= 1, got free_thresh={free_th}, occupied_thresh={occ_th}')
        pixels, alpha = read_image(image)
        data = pixels_to_occupancy(pixels, alpha, mode, negate, occ_th, free_th)
        return cls(np.flipud(data), resolution, tuple(origin))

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
        with np.errstate(invalid='ignore'):
            return np.floor(np.nan_to_num(c, nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(np.int64)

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
                dist = ndimage.distance_transform_edt(~blocked) * self.resolution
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
        free = self.free_mask(allow_unknown)
        out[ok] = free[cells[ok, 1], cells[ok, 0]]
        return out

    def segments_free(self, p, q, allow_unknown: bool = False) -> np.ndarray:
        """Boolean (N,): the straight segment p[i] -> q[i] (map frame, m) crosses only free cells.

        Exact at grid resolution: every cell the segment passes through, plus the cells of
        both end points, is tested (the cells of an Amanatides & Woo 1987 grid traversal,
        found from the grid-line crossings, vectorised over all segments at once).
        A segment whose cell bounding box holds no blocked cell (an O(1) summed-area
        lookup) is free without traversal; the others are halved a few times so that only
        the pieces near obstacles are traversed cell by cell. Same answer, less work.
        """
        a = self.world_to_continuous(p)
        b = self.world_to_continuous(q)
        n = len(a)
        if n == 0:
            return np.zeros(0, dtype=bool)
        # Both end points inside the (convex) grid put the whole segment inside it; an end
        # point outside lies in a cell that is not free, so such a segment is never free.
        size = np.array([self.width, self.height], dtype=np.float64)
        result = ((a >= 0.0) & (a < size) & (b >= 0.0) & (b < size)).all(axis=1)
        idx = np.flatnonzero(result)
        if len(idx) == 0:
            return result
        blocked = self.blocked(allow_unknown)
        table = self._blocked_table(allow_unknown)
        owner, pa, pb = idx, a[idx], b[idx]
        for _ in range(SEGMENT_SPLITS + 1):
            lo = np.floor(np.minimum(pa, pb)).astype(np.int64)
            hi = np.floor(np.maximum(pa, pb)).astype(np.int64) + 1
            count = (table[hi[:, 1], hi[:, 0]] - table[lo[:, 1], hi[:, 0]]
                     - table[hi[:, 1], lo[:, 0]] + table[lo[:, 1], lo[:, 0]])
            busy = count > 0
            owner, pa, pb = owner[busy], pa[busy], pb[busy]
            if len(owner) == 0 or _ == SEGMENT_SPLITS:
                break
            mid = 0.5 * (pa + pb)
            owner = np.concatenate([owner, owner])
            pa, pb = np.concatenate([pa, mid]), np.concatenate([mid, pb])
        if len(owner):
            seg, cells = traversed_cells(pa, pb)
            hit = blocked.ravel()[cells[:, 1] * self.width + cells[:, 0]]
            result[owner[seg[hit]]] = False
        return result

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


# ---------------------------------------------------------------------- images
def read_image(path: str):
    """Read a map image as grey levels (H, W) float in 0..255 (row 0 = top) and alpha or None.

    Binary (P5) and ASCII (P2) PGM are parsed here, with a clear error on truncation;
    PNG and other formats go through Pillow (colour is averaged to grey, as map_server does).
    """
    if not os.path.isfile(path):
        raise MapLoadError(f'map image not found: {path}')
    with open(path, 'rb') as f:
        head = f.read(2)
    if head in (b'P5', b'P2'):
        return _read_pgm(path), None
    try:
        from PIL import Image, UnidentifiedImageError
    except ImportError as exc:  # pragma: no cover - Pillow comes with matplotlib
        raise MapLoadError(f'cannot read {path}: only PGM is supported without Pillow') from exc
    try:
        with Image.open(path) as img:
            img.load()
            arr = np.asarray(img.convert('RGBA') if img.mode not in ('L', 'I', 'I;16')
                             else img, dtype=np.float64)
            mode = img.mode
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise MapLoadError(f'map image {path} is not a readable image: {exc}') from exc
    if arr.ndim == 2:
        scale = 255.0 / 65535.0 if mode in ('I', 'I;16') else 1.0
        return arr * scale, None
    grey = arr[:, :, :3].mean(axis=2)
    alpha = arr[:, :, 3] if 'A' in mode else None
    return grey, alpha


def _read_pgm(path: str) -> np.ndarray:
    with open(path, 'rb') as f:
        raw = f.read()
    tokens = []
    pos = 0
    # Header: magic, width, height, maxval, separated by whitespace, '#' comments allowed.
    while len(tokens) < 4:
        while pos < len(raw) and raw[pos:pos + 1].isspace():
            pos += 1
        if pos >= len(raw):
            raise MapLoadError(f'PGM {path} is truncated in its header')
        if raw[pos:pos + 1] == b'#':
            while pos < len(raw) and raw[pos:pos + 1] not in (b'\n', b'\r'):
                pos += 1
            continue
        start = pos
        while pos < len(raw) and not raw[pos:pos + 1].isspace() and raw[pos:pos + 1] != b'#':
            pos += 1
        tokens.append(raw[start:pos])
    magic = tokens[0]
    try:
        width, height, maxval = (int(t) for t in tokens[1:])
    except ValueError as exc:
        raise MapLoadError(f'PGM {path} has a malformed header: {tokens}') from exc
    if width <= 0 or height <= 0 or not 0 < maxval < 65536:
        raise MapLoadError(f'PGM {path} has invalid size {width}x{height} or maxval {maxval}')
    count = width * height
    if magic == b'P5':
        pos += 1  # exactly one whitespace byte separates the header from the raster
        dtype = np.dtype('>u2') if maxval > 255 else np.dtype(np.uint8)
        need = count * dtype.itemsize
        body = raw[pos:pos + need]
        if len(body) < need:
            raise MapLoadError(
                f'PGM {path} is truncated: {len(body)} of {need} raster bytes present')
        values = np.frombuffer(body, dtype=dtype).astype(np.float64)
    else:
        try:
            values = np.array(raw[pos:].split(), dtype=np.float64)
        except ValueError as exc:
            raise MapLoadError(f'ASCII PGM {path} has a non-numeric pixel') from exc
        if len(values) < count:
            raise MapLoadError(
                f'PGM {path} is truncated: {len(values)} of {count} pixels present')
        values = values[:count]
    return values.reshape(height, width) * (255.0 / maxval)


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
