"""Seeded scenarios on a map, for end-to-end tests and the drive benchmarks.

Start/goal pairs, poses and goal tours in one free component, and walkers that cross the
straight line between a start and a goal.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.polyline import point_segment_distance
from mdp_planner.sim.robot import RobotConfig
from mdp_planner.sim.walkers import WALKER_RADIUS

WALKER_SPEED = (0.5, 1.0)  # [m/s] a person's walk
WALKER_HALF_LENGTH = (0.6, 1.5)  # [m] each side of the start-goal line
WALKER_SKEW = np.radians(30.0)  # [rad] largest angle between a walk and the line's normal
WALKER_END_CLEARANCE = 0.3  # [m] a walk keeps this far from the robot's start and goal
WALKER_SPACING = 0.6  # [m] between two walks' crossings of the line: no wall of people


def _candidates(grid, robot_radius, min_clearance, allow_unknown):
    """Flat indices of the cells a pose may be drawn from, and the free space's labels."""
    clear = grid.clearance(allow_unknown) > max(min_clearance, robot_radius)
    labels, _ = ndimage.label(grid.inflate(robot_radius, allow_unknown)
                              .free_mask(allow_unknown))
    cells = np.flatnonzero(clear.ravel() & (labels.ravel() > 0))
    if len(cells) == 0:
        raise ValueError('no cell has the required clearance')
    return cells, labels


def sample_start_goal(grid: OccupancyGrid, n_pairs: int, seed: int = 0,
                      robot_radius: float = 0.2, min_clearance: float = 0.35,
                      min_distance: float = 2.0, max_distance: float = 5.0,
                      allow_unknown: bool = False) -> np.ndarray:
    """Return ``(n_pairs, 2, 3)`` rows of start and goal poses ``[x, y, yaw]`` (m, rad).

    Both poses of a pair lie in the same 4-connected component of the free space inflated
    by ``robot_radius``, at least ``min_clearance`` [m] from any blocked cell, and
    ``min_distance``..``max_distance`` [m] apart (straight line). Raises ValueError when
    the map has no such pair.
    """
    cells, labels = _candidates(grid, robot_radius, min_clearance, allow_unknown)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(200 * n_pairs):
        a, b = cells[rng.integers(0, len(cells), 2)]
        if labels.flat[a] != labels.flat[b]:
            continue
        pa, pb = grid.cell_to_world(np.array([[a % grid.width, a // grid.width],
                                              [b % grid.width, b // grid.width]]))
        if min_distance <= np.linalg.norm(pb - pa) <= max_distance:
            yaw = rng.uniform(-np.pi, np.pi, 2)
            out.append([[pa[0], pa[1], yaw[0]], [pb[0], pb[1], yaw[1]]])
            if len(out) == n_pairs:
                return np.round(np.array(out), 3)
    raise ValueError(f'found only {len(out)} of {n_pairs} start/goal pairs')


def _largest_component_points(grid, robot_radius, min_clearance, allow_unknown):
    """(N, 2) centres [m] of the candidate cells in the largest free component."""
    cells, labels = _candidates(grid, robot_radius, min_clearance, allow_unknown)
    cell_labels = labels.flat[cells]
    cells = cells[cell_labels == np.bincount(cell_labels).argmax()]
    return grid.cell_to_world(np.stack([cells % grid.width, cells // grid.width], axis=1))


def sample_poses(grid: OccupancyGrid, n: int, seed: int = 0, robot_radius: float = 0.2,
                 min_clearance: float = 0.35, allow_unknown: bool = False) -> np.ndarray:
    """Return ``(n, 3)`` poses ``[x, y, yaw]`` (m, rad), each reachable from every other.

    All lie in the largest 4-connected component of the free space inflated by
    ``robot_radius``, at least ``min_clearance`` [m] from any blocked cell.
    """
    points = _largest_component_points(grid, robot_radius, min_clearance, allow_unknown)
    rng = np.random.default_rng(seed)
    xy = points[rng.integers(0, len(points), n)]
    return np.round(np.hstack([xy, rng.uniform(-np.pi, np.pi, (n, 1))]), 3)


def sample_tour(grid: OccupancyGrid, n_goals: int, seed: int = 0, robot_radius: float = 0.2,
                min_clearance: float = 0.35, min_distance: float = 2.0,
                max_distance: float = 5.0, allow_unknown: bool = False) -> np.ndarray:
    """Return ``(n_goals + 1, 3)`` poses ``[x, y, yaw]`` (m, rad): a start, then goals.

    A robot driving from each pose to the next: every pose lies where
    :func:`sample_poses` draws them, ``min_distance``..``max_distance`` [m] (straight
    line) from the pose before it.
    """
    points = _largest_component_points(grid, robot_radius, min_clearance, allow_unknown)
    rng = np.random.default_rng(seed)
    here = points[rng.integers(len(points))]
    out = [here]
    for _ in range(n_goals):
        d = np.linalg.norm(points - here, axis=1)
        near = np.flatnonzero((d >= min_distance) & (d <= max_distance))
        if len(near) == 0:
            raise ValueError(f'no pose {min_distance}..{max_distance} m from {here.tolist()}')
        here = points[near[rng.integers(len(near))]]
        out.append(here)
    yaw = rng.uniform(-np.pi, np.pi, (len(out), 1))
    return np.round(np.hstack([np.array(out), yaw]), 3)


def walkers_across(free_grid: OccupancyGrid, start, goal, n: int, rng,
                   tries: int = 500, robot_radius: float = RobotConfig.radius) -> list:
    """Up to ``n`` walkers ``[x0, y0, x1, y1, speed]`` [m, m/s] crossing the start-goal line.

    Each walk crosses the straight line from ``start`` to ``goal`` at a point of its middle
    third, within ``WALKER_SKEW`` of square to it, ``WALKER_HALF_LENGTH`` to either side,
    at ``WALKER_SPEED``, starting from either end. Walkers go through walls, so the whole
    walk must be free in ``free_grid`` (the map inflated by the walker's radius), and it
    keeps ``WALKER_END_CLEARANCE`` (plus the walker's radius and ``robot_radius`` [m]) off
    the robot's start and goal and crosses ``WALKER_SPACING`` from the others' crossings.
    Where a wall (or another walk) takes the middle third, the second half of the
    ``tries`` draws may cross anywhere on the line; a walker that finds no walk even so is
    left out. The i-th walker depends only on ``rng``'s state, so n = 1 and n = 2 share
    the first.
    """
    s, g = np.asarray(start, np.float64)[:2], np.asarray(goal, np.float64)[:2]
    heading = np.arctan2(*(g - s)[::-1])
    keep_off = WALKER_END_CLEARANCE + WALKER_RADIUS + robot_radius
    out, crossings = [], []
    for _ in range(n):
        # All draws at once (the same number per walker, so the nesting holds): the first
        # valid one wins.
        share = np.where(np.arange(tries) < tries // 2, 1 / 3, 0.0)
        cross = s + (share + rng.uniform(0, 1, tries) * (1 - 2 * share))[:, None] * (g - s)
        angle = heading + np.pi / 2 + rng.uniform(-WALKER_SKEW, WALKER_SKEW, tries)
        half = rng.uniform(*WALKER_HALF_LENGTH, tries)[:, None]
        speed = rng.uniform(*WALKER_SPEED, tries)
        sign = np.where(rng.random(tries) < 0.5, 1.0, -1.0)[:, None]
        step = sign * half * np.column_stack([np.cos(angle), np.sin(angle)])
        a, b = cross + step, cross - step
        ends = point_segment_distance(np.stack([s, g]), a, b)  # (2, tries)
        ok = free_grid.segments_free(a, b) & (ends.min(axis=0) > keep_off)
        for c in crossings:
            ok &= np.linalg.norm(cross - c, axis=1) >= WALKER_SPACING
        if ok.any():
            i = int(np.argmax(ok))
            out.append([*np.round([*a[i], *b[i]], 3).tolist(), round(float(speed[i]), 2)])
            crossings.append(cross[i])
    return out
