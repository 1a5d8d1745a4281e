"""Keepout zones from a Nav2 keepout-filter mask (``nav_msgs/OccupancyGrid`` format).

A lethal cell (100) forbids any edge or grid move that crosses it; a graded cell (1..99,
value ``m``) makes each metre in it cost ``1 + weight * m / 100`` m; 0 and unknown have
no effect. The mask has its own resolution and origin and is looked up in the map frame.
"""

from __future__ import annotations

import numpy as np

from mdp_planner.core.occupancy import OCCUPIED, OccupancyGrid, traversed_cells

LETHAL = 100  # mask value that forbids a cell (Nav2: 100 -> LETHAL_OBSTACLE)


def segment_keepout(mask: OccupancyGrid, p, q) -> tuple:
    """Keepout along segments p[i] -> q[i] (map frame, m).

    Returns ``(forbidden, graded)``: bool (N,) some crossed mask cell is lethal, and
    float (N,) the mean graded value / 100 (0..0.99) over the crossed mask cells (cells
    outside the mask or unknown count as 0).
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
    q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
    n = len(p)
    forbidden = np.zeros(n, bool)
    graded = np.zeros(n)
    if n == 0:
        return forbidden, graded
    a = mask.world_to_continuous(p)
    b = mask.world_to_continuous(q)
    ok = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return forbidden, graded
    seg, cells = traversed_cells(a[idx], b[idx])
    inside = ((cells[:, 0] >= 0) & (cells[:, 0] < mask.width)
              & (cells[:, 1] >= 0) & (cells[:, 1] < mask.height))
    value = np.zeros(len(cells), np.int64)
    value[inside] = mask.data[cells[inside, 1], cells[inside, 0]]
    lethal = value >= LETHAL
    forbidden[idx] = np.bincount(seg, weights=lethal, minlength=len(idx)) > 0
    grade = np.where((value > 0) & ~lethal, value, 0) / 100.0
    count = np.bincount(seg, minlength=len(idx))
    graded[idx] = np.bincount(seg, weights=grade, minlength=len(idx)) / np.maximum(count, 1)
    return forbidden, graded


def segment_costs(mask, p, q, weight: float = 1.0) -> np.ndarray:
    """Cost [m] of segments p[i] -> q[i]: length * (1 + weight * graded), inf if forbidden.

    ``mask`` None gives plain lengths.
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
    q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
    d = q - p
    length = np.hypot(d[:, 0], d[:, 1])
    if mask is None:
        return length
    forbidden, graded = segment_keepout(mask, p, q)
    cost = length * (1.0 + float(weight) * graded)
    cost[forbidden] = np.inf
    return cost


def cell_keepout(mask: OccupancyGrid, grid: OccupancyGrid) -> tuple:
    """The mask sampled at the centres of ``grid``'s cells.

    Returns ``(lethal, graded)``: bool (H, W) and float (H, W) value / 100 in 0..0.99.
    """
    rows, cols = np.indices(grid.data.shape)
    centres = grid.cell_to_world(np.stack([cols.ravel(), rows.ravel()], axis=1))
    cells = mask.world_to_cell(centres)
    inside = mask.in_bounds(cells)
    value = np.zeros(len(cells), np.int64)
    value[inside] = mask.data[cells[inside, 1], cells[inside, 0]]
    lethal = (value >= LETHAL).reshape(grid.data.shape)
    graded = np.where((value > 0) & (value < LETHAL), value, 0).reshape(grid.data.shape) / 100.0
    return lethal, graded


def apply_lethal(grid: OccupancyGrid, mask) -> OccupancyGrid:
    """A copy of ``grid`` with every cell whose centre lies in a lethal mask cell occupied."""
    if mask is None:
        return grid
    lethal, _ = cell_keepout(mask, grid)
    if not lethal.any():
        return grid
    data = grid.data.copy()
    data[lethal] = OCCUPIED
    return OccupancyGrid(data, grid.resolution, grid.origin)
