"""Procedural occupancy maps for tests and benchmarks: rooms with doors, split rooms, clutter.

Every map is an :class:`OccupancyGrid` with its origin at (0, 0) in the map frame, cells
0 (free) or 100 (occupied) unless a ``wall_value`` says otherwise (-1 makes unknown
walls). Every random choice comes from ``np.random.default_rng(seed)``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from mdp_planner.core.occupancy import FREE, OCCUPIED, OccupancyGrid

WALL_THICKNESS = 0.15  # [m] interior and outer walls of the generated maps


def _cells(length: float, resolution: float, name: str) -> int:
    if not math.isfinite(length) or length < 0.0:
        raise ValueError(f'{name} must be a finite length >= 0 m, got {length}')
    return int(round(length / resolution))


def _check_resolution(resolution: float) -> float:
    resolution = float(resolution)
    if not math.isfinite(resolution) or resolution <= 0.0:
        raise ValueError(f'resolution must be > 0 m/cell, got {resolution}')
    return resolution


def rooms_and_doors(rows: int = 4, cols: int = 6, room_size: float = 5.0,
                    door_width: float = 0.7, resolution: float = 0.05, seed: int = 0,
                    wall_thickness: float = WALL_THICKNESS, extra_doors: float = 0.0,
                    wall_value: int = OCCUPIED) -> OccupancyGrid:
    """A ``rows`` x ``cols`` grid of square rooms of ``room_size`` [m] joined by doors.

    The doors form a random spanning tree of the rooms (a maze: exactly one way from any
    room to any other), plus a door in each remaining interior wall with probability
    ``extra_doors``. A door is an opening of ``door_width`` [m] at a random place along
    its wall, away from the corners. The whole building is surrounded by a wall; the
    map measures ``cols * room_size + wall_thickness`` by ``rows * room_size +
    wall_thickness`` metres.
    """
    resolution = _check_resolution(resolution)
    if rows < 1 or cols < 1:
        raise ValueError(f'rows and cols must be >= 1, got {rows} x {cols}')
    room = _cells(room_size, resolution, 'room_size')
    wall = max(1, _cells(wall_thickness, resolution, 'wall_thickness'))
    door = _cells(door_width, resolution, 'door_width')
    margin = wall + max(1, _cells(0.3, resolution, 'margin'))
    if room - door - 2 * margin < 1:
        raise ValueError(f'a {door_width} m door does not fit a {room_size} m room')
    rng = np.random.default_rng(seed)
    height, width = rows * room + wall, cols * room + wall
    data = np.full((height, width), FREE, dtype=np.int8)
    for r in range(rows + 1):
        data[r * room:r * room + wall, :] = wall_value
    for c in range(cols + 1):
        data[:, c * room:c * room + wall] = wall_value

    # Candidate doors: every interior wall between room (r, c) and its right / upper
    # neighbour. A random spanning tree over them keeps the building one free region.
    ids = np.arange(rows * cols).reshape(rows, cols)
    pairs = np.concatenate([
        np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], axis=1),
        np.stack([ids[:-1, :].ravel(), ids[1:, :].ravel()], axis=1)])
    if len(pairs):
        weight = rng.random(len(pairs)) + 1.0
        tree = csgraph.minimum_spanning_tree(sparse.csr_matrix(
            (weight, (pairs[:, 0], pairs[:, 1])), shape=(rows * cols, rows * cols)))
        in_tree = np.asarray(tree[pairs[:, 0], pairs[:, 1]]).ravel() > 0
        opened = in_tree | (rng.random(len(pairs)) < extra_doors)
        offsets = rng.integers(margin, room - margin - door + 1, len(pairs))
        for (a, b), is_open, off in zip(pairs, opened, offsets):
            if not is_open:
                continue
            ra, ca = divmod(int(a), cols)
            rb, cb = divmod(int(b), cols)
            if ra == rb:  # vertical wall at the left side of room b
                x0 = cb * room
                data[ra * room + off:ra * room + off + door, x0:x0 + wall] = FREE
            else:  # horizontal wall at the bottom of room b
                y0 = rb * room
                data[y0:y0 + wall, ca * room + off:ca * room + off + door] = FREE
    return OccupancyGrid(data, resolution, (0.0, 0.0, 0.0))


def split_by_wall(width: float = 10.0, height: float = 6.0, resolution: float = 0.05,
                  wall_thickness: float = 0.2, door_width: float = 0.0,
                  wall_value: int = OCCUPIED) -> OccupancyGrid:
    """Two rooms side by side, split by a vertical wall in the middle.

    ``door_width`` [m] > 0 opens a door of that width centred in the wall; 0 splits the
    map into two free regions. The map is ``width`` x ``height`` metres with an outer
    wall of ``wall_thickness`` [m]. ``wall_value`` is the value of the *middle* wall only
    (-1 makes it unknown, for ``allow_unknown`` tests).
    """
    resolution = _check_resolution(resolution)
    w = _cells(width, resolution, 'width')
    h = _cells(height, resolution, 'height')
    t = max(1, _cells(wall_thickness, resolution, 'wall_thickness'))
    door = _cells(door_width, resolution, 'door_width')
    if w < 4 * t + 2 or h < 2 * t + door + 2:
        raise ValueError(f'a {width} x {height} m map is too small for its walls and door')
    data = np.full((h, w), FREE, dtype=np.int8)
    data[:t, :] = data[-t:, :] = OCCUPIED
    data[:, :t] = data[:, -t:] = OCCUPIED
    x0 = (w - t) // 2
    data[t:-t, x0:x0 + t] = wall_value
    if door > 0:
        y0 = (h - door) // 2
        data[y0:y0 + door, x0:x0 + t] = FREE
    return OccupancyGrid(data, resolution, (0.0, 0.0, 0.0))


def random_rectangles(width: float = 100.0, height: float = 100.0, resolution: float = 0.05,
                      fill: float = 0.3, min_size: float = 0.5, max_size: float = 5.0,
                      seed: int = 0) -> OccupancyGrid:
    """A ``width`` x ``height`` [m] world cluttered with axis-aligned occupied rectangles.

    Rectangles with sides uniform in ``[min_size, max_size]`` [m] at uniform positions are
    added until at least ``fill`` of the cells are occupied (the last batch may overshoot
    by a fraction of a percent).
    """
    resolution = _check_resolution(resolution)
    if not 0.0 <= fill < 1.0:
        raise ValueError(f'fill must be in [0, 1), got {fill}')
    if not 0.0 < min_size <= max_size:
        raise ValueError(f'need 0 < min_size <= max_size, got {min_size}, {max_size}')
    w = _cells(width, resolution, 'width')
    h = _cells(height, resolution, 'height')
    if w < 1 or h < 1:
        raise ValueError(f'a {width} x {height} m map has no cell')
    rng = np.random.default_rng(seed)
    count = np.zeros((h + 1, w + 1), dtype=np.int32)
    occupied = np.zeros((h, w), dtype=bool)
    lo = max(1, _cells(min_size, resolution, 'min_size'))
    hi = max(lo, _cells(max_size, resolution, 'max_size'))
    mean_area = ((lo + hi) / 2.0) ** 2
    while occupied.mean() < fill:
        # Overlapping rectangles cover 1 - exp(-count * area / map area) of the map: draw
        # 90% of what that predicts is missing, so few rounds and a small overshoot.
        need = -math.log((1.0 - fill) / (1.0 - occupied.mean())) * w * h / mean_area
        m = max(1, int(0.9 * need))
        size = rng.integers(lo, hi + 1, (m, 2))
        x0 = rng.integers(0, w, m)
        y0 = rng.integers(0, h, m)
        x1 = np.minimum(x0 + size[:, 0], w)
        y1 = np.minimum(y0 + size[:, 1], h)
        # Paint all rectangles at once with a 2-D difference array.
        np.add.at(count, (y0, x0), 1)
        np.add.at(count, (y0, x1), -1)
        np.add.at(count, (y1, x0), -1)
        np.add.at(count, (y1, x1), 1)
        occupied = count.cumsum(0).cumsum(1)[:h, :w] > 0
    data = np.where(occupied, OCCUPIED, FREE).astype(np.int8)
    return OccupancyGrid(data, resolution, (0.0, 0.0, 0.0))


def all_occupied(width: float = 5.0, height: float = 5.0,
                 resolution: float = 0.05) -> OccupancyGrid:
    """A ``width`` x ``height`` [m] map with every cell occupied."""
    resolution = _check_resolution(resolution)
    w = max(1, _cells(width, resolution, 'width'))
    h = max(1, _cells(height, resolution, 'height'))
    return OccupancyGrid(np.full((h, w), OCCUPIED, dtype=np.int8), resolution, (0.0, 0.0, 0.0))
