"""The static world of an occupancy grid, as merged boxes or as wall segments.

The world is the grid's blocked cells (occupied, and unknown unless ``allow_unknown``),
walled-in pockets too small for the robot (sealed) and a ring of cells around the map
edge (:func:`blocked_cells`). Box and segment coordinates are in the map frame [m].
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
from scipy import ndimage

from mdp_planner.core.occupancy import OccupancyGrid


def _runs(mask: np.ndarray) -> np.ndarray:
    """Length of the run of True cells starting at each cell and going along axis 1."""
    idx = np.arange(mask.shape[1])
    stop = np.where(mask, mask.shape[1], idx)  # the first False at or after each cell
    stop = np.minimum.accumulate(stop[:, ::-1], axis=1)[:, ::-1]
    return (stop - idx).astype(np.int32)


def merge_rectangles(allowed: np.ndarray, required: Optional[np.ndarray] = None) -> np.ndarray:
    """Cover every ``required`` cell with few axis-aligned rectangles of ``allowed`` cells.

    Greedy cover: take the first uncovered required cell in raster order, grow a
    rectangle from it (widest run first, then as high as the run allows; and tallest run
    first, then as wide), keep the one covering more uncovered required cells. Run
    lengths are precomputed, so each rectangle costs a few numpy calls. Rectangles may
    overlap. Returns (N, 4) int ``(row, col, height, width)`` in cells.
    """
    allowed = np.asarray(allowed, dtype=bool)
    req = (allowed if required is None else np.asarray(required, bool) & allowed).copy()
    if not req.any():
        return np.zeros((0, 4), dtype=np.int64)
    right = _runs(allowed)
    up = _runs(allowed.T).T
    rows, cols = np.nonzero(req)  # already in raster order
    rects = []
    for r, c in zip(rows.tolist(), cols.tolist()):
        if not req[r, c]:
            continue
        w = int(right[r, c])
        stop = np.flatnonzero(right[r:, c] < w)
        h_a = int(stop[0]) if len(stop) else allowed.shape[0] - r
        h = int(up[r, c])
        stop = np.flatnonzero(up[r, c:] < h)
        w_b = int(stop[0]) if len(stop) else allowed.shape[1] - c
        n_a = np.count_nonzero(req[r:r + h_a, c:c + w])
        n_b = np.count_nonzero(req[r:r + h, c:c + w_b])
        rect = (r, c, h_a, w) if n_a >= n_b else (r, c, h, w_b)
        req[rect[0]:rect[0] + rect[2], rect[1]:rect[1] + rect[3]] = False
        rects.append(rect)
    return np.asarray(rects, dtype=np.int64)


def blocked_cells(grid: OccupancyGrid, allow_unknown: bool = False, border: bool = True,
                  seal_radius: float = 0.0) -> np.ndarray:
    """The cells the static world is made of: blocked cells, sealed pockets, the map edge.

    Returns a bool array, the grid's shape plus one ring of cells on every side when
    ``border`` (the ring is blocked, so the robot cannot leave the map). With
    ``seal_radius`` [m] > 0, pockets of free space walled in on every side (4-connected
    free components) where a disc of that radius fits nowhere count as blocked: the robot
    can never be in them and no ray reaches into them, so filling them changes nothing but
    the amount of geometry.
    """
    blocked = grid.blocked(allow_unknown)
    if seal_radius > 0.0 and blocked.any():
        labels, n = ndimage.label(~blocked)
        if n:
            # The grid's cached clearance ignores the map edge: it can only overrate a
            # pocket's width, so no pocket the robot fits in is ever sealed.
            widest = np.zeros(n + 1)
            np.maximum.at(widest, labels.ravel(), grid.clearance(allow_unknown).ravel())
            # A disc centred anywhere in a cell is within 0.21 cells of fitting at its
            # centre; 0.25 cells of margin keeps every pocket the robot could be in.
            sealed = widest < seal_radius - 0.25 * grid.resolution
            sealed[0] = False
            blocked = blocked | sealed[labels]
    if border:
        blocked = np.pad(blocked, 1, constant_values=True)
    return blocked


def _cells_to_world(grid: OccupancyGrid, u, v, off: float):
    """Map-frame x, y [m] of grid-frame points given in cells (u along columns)."""
    res = grid.resolution
    u = (np.asarray(u, np.float64) - off) * res
    v = (np.asarray(v, np.float64) - off) * res
    ox, oy, yaw = grid.origin
    c, s = math.cos(yaw), math.sin(yaw)
    return ox + c * u - s * v, oy + s * u + c * v


def grid_boxes(grid: OccupancyGrid, allow_unknown: bool = False, border: bool = True,
               seal_radius: float = 0.0) -> np.ndarray:
    """Static boxes standing for the blocked cells of ``grid`` (see :func:`blocked_cells`).

    Returns (N, 5) float ``(cx, cy, sx, sy, yaw)``: centre [m] and size [m] in the map
    frame, yaw [rad] the grid's. Only blocked cells next to free space (8-neighbourhood)
    must be covered, so deep inside a solid region there may be no box.
    """
    blocked = blocked_cells(grid, allow_unknown, border, seal_radius)
    free = ~blocked
    required = blocked & ndimage.binary_dilation(free, structure=np.ones((3, 3), bool))
    rects = merge_rectangles(blocked, required).astype(np.float64)
    if len(rects) == 0:
        return np.zeros((0, 5))
    cx, cy = _cells_to_world(grid, rects[:, 1] + rects[:, 3] / 2.0,
                             rects[:, 0] + rects[:, 2] / 2.0, 1.0 if border else 0.0)
    res = grid.resolution
    return np.stack([cx, cy, rects[:, 3] * res, rects[:, 2] * res,
                     np.full(len(rects), grid.origin[2])], axis=1)


def _face_runs(faces: np.ndarray) -> np.ndarray:
    """Maximal runs of True along axis 1: (N, 3) int ``(line, start, stop)``."""
    pad = np.zeros((faces.shape[0], 1), dtype=bool)
    edge = np.diff(np.concatenate([pad, faces, pad], axis=1).astype(np.int8), axis=1)
    line, start = np.nonzero(edge == 1)
    _, stop = np.nonzero(edge == -1)  # same raster order: pairs with the starts
    return np.stack([line, start, stop], axis=1)


def wall_segments(blocked: np.ndarray) -> np.ndarray:
    """The boundary of the blocked cells as few straight segments, in cells.

    A face between a blocked and a free cell is a wall; collinear neighbouring faces
    merge into one segment (the mask's outside counts as blocked, so a blocked cell on the
    array edge has no face there). Returns (N, 4) int ``(u0, v0, u1, v1)``, u along
    columns, v along rows, cell (r, c) spanning u in [c, c + 1] and v in [r, r + 1].
    """
    b = np.asarray(blocked, dtype=bool)
    # Horizontal faces at v = r + 1, between rows r and r + 1; vertical at u = c + 1.
    h = _face_runs(b[1:, :] != b[:-1, :])
    v = _face_runs((b[:, 1:] != b[:, :-1]).T)
    return np.concatenate([np.stack([h[:, 1], h[:, 0] + 1, h[:, 2], h[:, 0] + 1], axis=1),
                           np.stack([v[:, 0] + 1, v[:, 1], v[:, 0] + 1, v[:, 2]], axis=1)])


class GridWalls:
    """The static world of a grid as wall segments, plus a lookup of its solid cells.

    Parameters
    ----------
    grid : OccupancyGrid
    allow_unknown, border, seal_radius
        As :func:`blocked_cells`.

    Attributes
    ----------
    blocked : (rows, cols) bool
        :func:`blocked_cells` of the grid (one ring larger with ``border``).
    segments : (N, 4) float
        ``(x0, y0, x1, y1)`` [m] in the map frame: the boundary between blocked and free
        (:func:`wall_segments`).

    """

    def __init__(self, grid: OccupancyGrid, allow_unknown: bool = False, border: bool = True,
                 seal_radius: float = 0.0):
        self.blocked = blocked_cells(grid, allow_unknown, border, seal_radius)
        self._off = 1.0 if border else 0.0
        self._res = grid.resolution
        self._origin = grid.origin
        cells = wall_segments(self.blocked)
        x0, y0 = _cells_to_world(grid, cells[:, 0], cells[:, 1], self._off)
        x1, y1 = _cells_to_world(grid, cells[:, 2], cells[:, 3], self._off)
        self.segments = np.stack([x0, y0, x1, y1], axis=1)

    def solid(self, x: float, y: float) -> bool:
        """Whether the point (x, y) [m] lies in a blocked cell (or beyond the map edge)."""
        ox, oy, yaw = self._origin
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = x - ox, y - oy
        u = (c * dx + s * dy) / self._res + self._off
        v = (-s * dx + c * dy) / self._res + self._off
        rows, cols = self.blocked.shape
        if not (0.0 <= u < cols and 0.0 <= v < rows):
            return self._off > 0.0
        return bool(self.blocked[int(v), int(u)])

    def distance(self, x: float, y: float) -> float:
        """Distance [m] from the point (x, y) to the nearest wall segment (exact)."""
        if len(self.segments) == 0:
            return math.inf
        x0, y0, x1, y1 = self.segments.T
        ex, ey = x1 - x0, y1 - y0
        t = np.clip(((x - x0) * ex + (y - y0) * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        return float(np.hypot(x0 + t * ex - x, y0 + t * ey - y).min())


def wall_mesh(segments: np.ndarray, height: float):
    """Vertical quads over wall ``segments`` (N, 4) [m], z in [0, height] [m], as triangles.

    Returns ``(vertices (V, 3) float, indices (6 N,) int)``; quads share their vertices.
    """
    n = len(segments)
    x0, y0, x1, y1 = np.asarray(segments, np.float64).reshape(-1, 4).T
    lo, hi = np.zeros(n), np.full(n, float(height))
    corners = np.stack([np.stack([x0, y0, lo], 1), np.stack([x1, y1, lo], 1),
                        np.stack([x1, y1, hi], 1), np.stack([x0, y0, hi], 1)], axis=1)
    vertices, index = np.unique(corners.reshape(-1, 3), axis=0, return_inverse=True)
    return vertices, index.reshape(n, 4)[:, [0, 1, 2, 0, 2, 3]].ravel()
