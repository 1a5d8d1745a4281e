"""Procedural obstacle layouts for training the local controller (grids, no physics).

Every layout is a square arena with a wall around it, an :class:`OccupancyGrid` with
origin (0, 0); rectangles snap to whole cells so the grid and the boxes built from it
agree exactly. :func:`place_walkers` puts people across the way from a start to a target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from mdp_planner.core.occupancy import OCCUPIED, OccupancyGrid
from mdp_planner.sim.walkers import WALKER_RADIUS

KINDS = ('empty', 'cluttered', 'corridors', 'doors', 'walkers')
ARENA_SIZE = 8.0  # [m] side of the square arena
RESOLUTION = 0.05  # [m/cell]
WALL = 0.1  # [m] wall thickness


@dataclass
class Layout:
    """A generated layout: the grid and, for ``doors``, the dividing wall.

    ``split`` is ``(axis, coordinate)``: the first door wall lies at x = coordinate
    (axis 0) or y = coordinate (axis 1) [m], map frame; None for other kinds.
    """

    grid: OccupancyGrid
    kind: str
    split: Optional[Tuple[int, float]] = None


def _cells(value: float, resolution: float) -> int:
    return int(round(value / resolution))


def _fill(data: np.ndarray, x0: float, y0: float, x1: float, y1: float, resolution: float):
    """Occupy the cells of the rectangle [x0, x1] x [y0, y1] [m], snapped to cells."""
    h, w = data.shape
    c0, c1 = sorted((_cells(x0, resolution), _cells(x1, resolution)))
    r0, r1 = sorted((_cells(y0, resolution), _cells(y1, resolution)))
    c0, r0 = max(c0, 0), max(r0, 0)
    c1, r1 = min(max(c1, c0 + 1), w), min(max(r1, r0 + 1), h)
    data[r0:r1, c0:c1] = OCCUPIED


def make_layout(kind: str, rng: np.random.Generator, density: float = 1.0,
                size: float = ARENA_SIZE, resolution: float = RESOLUTION) -> Layout:
    """Generate a ``kind`` layout from ``rng``.

    Kinds (``KINDS``): ``empty`` (the arena walls only); ``cluttered`` (axis-aligned
    boxes 0.2-0.8 m, 3-16 of them); ``corridors`` (parallel walls 0.8-1.4 m apart with
    gaps, so the way runs along and between corridors); ``doors`` (one or two walls
    across the arena, each with a doorway 0.6-0.9 m wide; ``split`` says where, so start
    and target can be put on opposite sides); ``walkers`` (a hall with a few boxes, up to
    half the clutter of ``cluttered``: the people of :func:`place_walkers` are the
    obstacles that matter). ``density`` in [0, 1] scales how many obstacles a layout gets
    (curriculum).
    """
    if kind not in KINDS:
        raise ValueError(f'kind must be one of {KINDS}, got {kind!r}')
    density = float(np.clip(density, 0.0, 1.0))
    n = _cells(size, resolution)
    data = np.zeros((n, n), dtype=np.int8)
    for x0, y0, x1, y1 in ((0, 0, size, WALL), (0, size - WALL, size, size),
                           (0, 0, WALL, size), (size - WALL, 0, size, size)):
        _fill(data, x0, y0, x1, y1, resolution)
    split = None
    if kind in ('cluttered', 'walkers'):
        scale = 1.0 if kind == 'cluttered' else 0.5 * rng.random()
        count = int(round((3 + 13 * density * rng.uniform(0.6, 1.0)) * scale))
        for _ in range(count):
            sx, sy = rng.uniform(0.2, 0.8, 2)
            cx, cy = rng.uniform(0.5, size - 0.5, 2)
            _fill(data, cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2, resolution)
    elif kind == 'corridors':
        axis = int(rng.integers(2))
        pos = rng.uniform(0.8, 1.4)
        while pos < size - 0.8:
            lo = 0.0
            # Each wall is broken by 1-3 gaps of 0.6-1.2 m.
            cuts = np.sort(rng.uniform(0.5, size - 0.5, int(rng.integers(1, 4))))
            for cut in cuts:
                gap = rng.uniform(0.6, 1.2)
                _wall(data, axis, pos, lo, cut - gap / 2, resolution)
                lo = cut + gap / 2
            _wall(data, axis, pos, lo, size, resolution)
            pos += rng.uniform(0.8, 1.4)
    elif kind == 'doors':
        axis = int(rng.integers(2))
        walls = 1 + int(rng.random() < 0.5 * density)
        coords = (np.sort(rng.uniform(0.3, 0.7, walls)) if walls == 1
                  else np.array([rng.uniform(0.25, 0.4), rng.uniform(0.6, 0.75)])) * size
        for pos in coords:
            door = rng.uniform(0.6, 0.9)
            at = rng.uniform(0.8, size - 0.8)
            _wall(data, axis, pos, 0.0, at - door / 2, resolution)
            _wall(data, axis, pos, at + door / 2, size, resolution)
        split = (axis, float(coords[0]))
        count = int(round(6 * density * rng.random()))
        for _ in range(count):  # a little clutter in the rooms
            sx, sy = rng.uniform(0.2, 0.5, 2)
            cx, cy = rng.uniform(0.5, size - 0.5, 2)
            if np.min(np.abs(coords - (cx if axis == 0 else cy))) < 1.0:
                continue  # keep doorways clear
            _fill(data, cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2, resolution)
    return Layout(OccupancyGrid(data, resolution, (0.0, 0.0, 0.0)), kind, split)


def _wall(data, axis: int, pos: float, lo: float, hi: float, resolution: float):
    """A wall of thickness WALL at x = pos (axis 0) or y = pos (axis 1) from lo to hi [m]."""
    if hi - lo < resolution:
        return
    if axis == 0:
        _fill(data, pos - WALL / 2, lo, pos + WALL / 2, hi, resolution)
    else:
        _fill(data, lo, pos - WALL / 2, hi, pos + WALL / 2, resolution)


WALKER_SPEED = (0.3, 1.2)  # [m/s] walking speeds drawn for scene walkers
WALKER_HALF_LENGTH = (0.8, 2.0)  # [m] half the length of a walker's beat
STANDING_SHARE = 0.25  # share of scene walkers who stand on the way (a blocker off the map)
WALKER_KEEP_OFF = 0.6  # [m] walker beats keep this far from the start and the target
WALKER_CLEARANCE = WALKER_RADIUS + 0.05  # [m] walkers keep this far from walls
WALKER_APART = 0.6  # [m] walkers cross the way at least this far apart
WALKER_MIN_WAY = 2.5  # [m] walker scenes draw start and target at least this far apart


def place_walkers(grid: OccupancyGrid, start, target, rng: np.random.Generator,
                  count: int, tries: int = 30):
    """Up to ``count`` walkers whose beats cross the segment from ``start`` to ``target``.

    Each walker paces a segment of half-length ``WALKER_HALF_LENGTH`` across the way
    (perpendicular to it, +-30 deg) through a point 20-80 % of the way along, at a speed
    in ``WALKER_SPEED``, starting at a random point of its beat; a share
    ``STANDING_SHARE`` instead stands still on the way. Beats stay ``WALKER_CLEARANCE``
    from walls and ``WALKER_KEEP_OFF`` from ``start`` and ``target`` (x, y [m], map
    frame). Returns ``(specs (N, 5) [x0, y0, x1, y1, speed], travelled (N,) [m])`` for
    ``World.set_walkers``; N < ``count`` when the scene has no room (N = 0 on a short way).
    """
    start = np.asarray(start, np.float64)[:2]
    target = np.asarray(target, np.float64)[:2]
    way = target - start
    length = float(np.hypot(*way))
    clearance = grid.clearance()
    specs, travelled = [], []
    if length < 2.0 * WALKER_KEEP_OFF:
        return np.zeros((0, 5)), np.zeros(0)
    heading = math.atan2(way[1], way[0])
    crossings = []
    for _ in range(tries):
        if len(specs) >= count:
            break
        along = rng.uniform(0.2, 0.8)
        if any(abs(along - c) * length < WALKER_APART for c in crossings):
            continue
        centre = start + way * along
        if rng.random() < STANDING_SHARE:
            a = b = centre
            speed = WALKER_SPEED[0]
        else:
            angle = heading + math.pi / 2 + rng.uniform(-math.pi / 6, math.pi / 6)
            direction = np.array([math.cos(angle), math.sin(angle)])
            half = rng.uniform(*WALKER_HALF_LENGTH)
            shift = rng.uniform(-0.5, 0.5) * half  # the crossing need not be mid-beat
            a = centre + direction * (shift - half)
            b = centre + direction * (shift + half)
            speed = float(rng.uniform(*WALKER_SPEED))
        beat = a + np.linspace(0.0, 1.0, 25)[:, None] * (b - a)
        cells = grid.world_to_cell(beat)
        if not grid.in_bounds(cells).all() or \
                clearance[cells[:, 1], cells[:, 0]].min() < WALKER_CLEARANCE:
            continue
        if min(np.hypot(*(beat - p).T).min() for p in (start, target)) < WALKER_KEEP_OFF:
            continue
        crossings.append(along)
        specs.append([a[0], a[1], b[0], b[1], speed])
        travelled.append(float(rng.uniform(0.0, 2.0 * np.hypot(*(b - a)))))
    return np.array(specs, np.float64).reshape(-1, 5), np.array(travelled, np.float64)
