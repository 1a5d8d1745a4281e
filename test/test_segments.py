"""Tests of the fast path of OccupancyGrid.segments_free (summed-area table + halving)."""

import numpy as np
import pytest

from conftest import MAPS
from mdp_planner.core import maps
from mdp_planner.core.occupancy import OccupancyGrid, traversed_cells


def traverse_all(grid, p, q, allow_unknown=False):
    """Reference: traverse every segment cell by cell, no shortcut."""
    blocked = grid.blocked(allow_unknown)
    a = grid.world_to_continuous(p)
    b = grid.world_to_continuous(q)
    out = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    idx = np.flatnonzero(out)
    seg, cells = traversed_cells(a[idx], b[idx])
    inside = ((cells[:, 0] >= 0) & (cells[:, 0] < grid.width)
              & (cells[:, 1] >= 0) & (cells[:, 1] < grid.height))
    bad_cell = np.ones(len(cells), dtype=bool)
    bad_cell[inside] = blocked[cells[inside, 1], cells[inside, 0]]
    out[idx[np.unique(seg[bad_cell])]] = False
    return out


@pytest.fixture(scope='module')
def grids():
    warehouse = OccupancyGrid.from_yaml(str(MAPS / 'warehouse.yaml')).inflate(0.2)
    rooms = maps.rooms_and_doors(rows=2, cols=3, seed=1).inflate(0.2)
    clutter = maps.random_rectangles(12.0, 9.0, 0.05, fill=0.3, seed=2)
    rotated = OccupancyGrid(clutter.data, 0.05, (1.0, -2.0, 0.4))
    return [warehouse, rooms, clutter, rotated]


@pytest.mark.parametrize('length', [0.05, 0.5, 2.0, 8.0])
def test_fast_path_matches_full_traversal(grids, length):
    rng = np.random.default_rng(int(length * 100))
    for grid in grids:
        xmin, ymin, xmax, ymax = grid.bounds()
        n = int(min(20000, 4000 / length))
        p = rng.uniform([xmin - 0.3, ymin - 0.3], [xmax + 0.3, ymax + 0.3], (n, 2))
        q = p + rng.normal(0.0, length, p.shape)
        for allow_unknown in (False, True):
            fast = grid.segments_free(p, q, allow_unknown)
            assert np.array_equal(fast, traverse_all(grid, p, q, allow_unknown))
            # The test must see both answers, or it proves nothing.
            assert 0.02 < fast.mean() < 0.98


def test_fast_path_on_axis_aligned_segments():
    """Segments along grid lines and through cell centres, where shortcuts go wrong first."""
    grid = maps.split_by_wall(4.0, 3.0, 0.1, wall_thickness=0.2, door_width=0.6)
    rng = np.random.default_rng(0)
    cells = rng.integers(0, [grid.width, grid.height], (4000, 2)).astype(float)
    offset = rng.choice([0.0, 0.5], (4000, 2))
    a = cells + offset
    b = a.copy()
    axis = rng.integers(0, 2, 4000)
    b[np.arange(4000), axis] += rng.integers(-15, 16, 4000)
    p = grid.cell_to_world(a - 0.5)
    q = grid.cell_to_world(b - 0.5)
    fast = grid.segments_free(p, q)
    assert np.array_equal(fast, traverse_all(grid, p, q))
    assert 0.1 < fast.mean() < 0.9


def test_endpoints_outside_or_not_finite_are_never_free():
    grid = OccupancyGrid(np.zeros((10, 10), np.int8), 1.0, (0.0, 0.0, 0.0))
    p = np.array([[0.0, 0.0], [5.0, 5.0], [5.0, 5.0], [np.nan, 1.0], [1.0, 1.0], [9.99, 9.99]])
    q = np.array([[9.99, 9.99], [10.0, 5.0], [5.0, -0.01], [2.0, 2.0], [1.0, np.inf],
                  [9.99, 9.99]])
    with np.errstate(invalid='ignore'):
        got = grid.segments_free(p, q).tolist()
    assert got == [True, False, False, False, False, True]


def test_single_blocked_cell_found_inside_long_free_box():
    data = np.zeros((200, 200), np.int8)
    data[101, 57] = 100
    grid = OccupancyGrid(data, 0.05, (0.0, 0.0, 0.0))
    # A long diagonal through that one cell, and a parallel one a cell away.
    through = grid.cell_to_world([[57, 101]])[0]
    d = np.array([0.6, 0.8]) * 4.0
    p = np.array([through - d, through - d + [0.07, 0.0]])
    q = np.array([through + d, through + d + [0.07, 0.0]])
    assert grid.segments_free(p, q).tolist() == [False, True]


def test_inflation_with_allow_unknown_blocks_unknown_cells_near_obstacles():
    """With allow_unknown, an unknown cell next to a wall must not be a way past it."""
    data = np.full((11, 11), -1, np.int8)
    data[5, :] = 100
    data[8:, :] = 0
    grid = OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0))
    allowed = grid.inflate(0.2, allow_unknown=True)
    assert (allowed.data[3:8, :] == 100).all()  # rows 3..7: within 2 cells of row 5
    assert (allowed.data[:3, :] == -1).all() and (allowed.data[8:, :] == 0).all()
    strict = grid.inflate(0.2)  # unknown blocks: rows 8, 9 are within 2 cells of row 7
    assert (strict.data[:5, :] == -1).all() and (strict.data[6:8, :] == -1).all()
    assert (strict.data[8:10, :] == 100).all() and (strict.data[10, :] == 0).all()
