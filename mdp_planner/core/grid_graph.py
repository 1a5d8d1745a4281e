"""Grid mode: the 8-connected graph of a free-cell mask, no corner cutting (as NavFn).

A diagonal move is allowed only when both cells beside it are free, so a path never
squeezes between two obstacles that touch at a corner; moves cost their length (times a
per-cell keepout grade). The result is a :class:`~mdp_planner.core.graph.Graph`, searched
like a roadmap; test_movingai.py checks it against the MovingAI optimal lengths.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from mdp_planner.core.graph import MORTON_MIN_NODES, Graph, morton_order
from mdp_planner.core.occupancy import OccupancyGrid

SQRT2 = math.sqrt(2.0)
# 8-connected moves (drow, dcol): the four straight ones first, then the diagonals.
MOVES = ((0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))


class GridGraph(Graph):
    """8-connected graph of the free cells of a mask; node ids number free cells row-major.

    ``cell_node[row * W + col]`` is the node of a cell (-1 when blocked) and
    ``node_cells[i]`` the (col, row) of node i.
    """

    shape: tuple
    cell_node: np.ndarray
    node_cells: np.ndarray

    def node_of(self, cells) -> np.ndarray:
        """Node ids (N,) of cells (N, 2) given as (col, row); -1 outside or blocked."""
        c = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        h, w = self.shape
        ok = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
        out = np.full(len(c), -1, np.int64)
        out[ok] = self.cell_node[c[ok, 1] * w + c[ok, 0]]
        return out


def grid_graph(free, resolution: float = 1.0, grid: Optional[OccupancyGrid] = None,
               cell_cost=None) -> GridGraph:
    """NavFn-like grid graph: 8-connected free cells, no corner cutting.

    A straight move costs ``resolution`` [m], a diagonal ``sqrt(2) * resolution``, and a
    diagonal is allowed only when both cells beside it are free. ``cell_cost`` (H, W)
    >= 0 scales a move between cells a and b by ``1 + (cost[a] + cost[b]) / 2`` (keepout
    grades). Coordinates are cell centres: ``grid.cell_to_world`` when ``grid`` is
    given, else ``(col + 0.5, row + 0.5) * resolution``.
    """
    free = np.asarray(free, dtype=bool)
    if free.ndim != 2:
        raise ValueError(f'free mask must be 2-D, got shape {free.shape}')
    h, w = free.shape
    res = float(grid.resolution if grid is not None else resolution)
    flat = np.flatnonzero(free.ravel())
    n = len(flat)
    rows, cols = np.divmod(flat, w)
    cells = np.stack([cols, rows], axis=1)
    coords = grid.cell_to_world(cells) if grid is not None else (cells + 0.5) * res
    perm = morton_order(coords) if n >= MORTON_MIN_NODES else np.arange(n)
    cell_int = np.full(h * w, -1, np.int64)
    cell_int[flat[perm]] = np.arange(n)
    r, c = rows[perm], cols[perm]
    pad = np.zeros((h + 2, w + 2), bool)
    pad[1:-1, 1:-1] = free
    cost = None
    if cell_cost is not None:
        cost = np.zeros((h + 2, w + 2))
        cost[1:-1, 1:-1] = np.asarray(cell_cost, dtype=np.float64)
        if np.any(~np.isfinite(cost)) or np.any(cost < 0):
            raise ValueError('cell_cost must be finite and >= 0')
    valid = np.zeros((n, len(MOVES)), bool)
    nbr = np.zeros((n, len(MOVES)), np.int64)
    weight = np.zeros((n, len(MOVES)))
    for d, (dr, dc) in enumerate(MOVES):
        ok = pad[r + 1 + dr, c + 1 + dc]
        if dr and dc:
            ok &= pad[r + 1 + dr, c + 1] & pad[r + 1, c + 1 + dc]
        valid[:, d] = ok
        nbr[:, d] = cell_int[np.clip(r + dr, 0, h - 1) * w + np.clip(c + dc, 0, w - 1)]
        step = res * (SQRT2 if dr and dc else 1.0)
        if cost is None:
            weight[:, d] = step
        else:
            weight[:, d] = step * (1.0 + 0.5 * (cost[r + 1, c + 1] + cost[r + 1 + dr, c + 1 + dc]))
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(valid.sum(axis=1), out=indptr[1:])
    g = GridGraph(indptr.astype(np.int32), nbr[valid].astype(np.int32), weight[valid],
                  coords[perm], perm)
    g.shape = (h, w)
    ext = np.full(h * w, -1, np.int64)
    ext[flat] = np.arange(n)
    g.cell_node = ext
    g.node_cells = cells
    return g
