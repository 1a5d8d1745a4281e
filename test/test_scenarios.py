"""Seeded scenarios: start/goal pairs, goal tours and crossing walkers keep their promises."""

import numpy as np
import pytest
from scipy import ndimage

from conftest import MAPS
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.polyline import point_segment_distance
from mdp_planner.sim.walkers import WALKER_RADIUS, check_walkers
from mdp_planner.tools.scenarios import (sample_poses, sample_start_goal, sample_tour,
                                         walkers_across)

RADIUS = 0.2
CLEARANCE = 0.35


def labels_at(grid, points):
    """Component label of each point in the free space inflated by RADIUS (0: blocked)."""
    labels, _ = ndimage.label(grid.inflate(RADIUS).free_mask())
    cells = grid.world_to_cell(np.asarray(points)[:, :2])
    return labels[cells[:, 1], cells[:, 0]]


def clearance_at(grid, points):
    cells = grid.world_to_cell(np.asarray(points)[:, :2])
    return grid.clearance()[cells[:, 1], cells[:, 0]]


@pytest.mark.parametrize('name', ['tb3_sandbox', 'warehouse'])
def test_a_tour_stays_in_one_component_with_legs_in_range(name):
    grid = OccupancyGrid.from_yaml(str(MAPS / f'{name}.yaml'))
    tour = sample_tour(grid, 30, seed=4, min_distance=2.0, max_distance=5.0)
    assert tour.shape == (31, 3)
    labels = labels_at(grid, tour)
    assert labels.min() > 0 and len(set(labels.tolist())) == 1
    biggest = np.bincount(ndimage.label(grid.inflate(RADIUS).free_mask())[0].ravel())[1:]
    assert labels[0] == biggest.argmax() + 1     # the largest component
    assert (clearance_at(grid, tour) > CLEARANCE).all()
    legs = np.linalg.norm(np.diff(tour[:, :2], axis=0), axis=1)
    assert legs.min() >= 2.0 - 1e-3 and legs.max() <= 5.0 + 1e-3
    assert np.array_equal(tour, sample_tour(grid, 30, seed=4))    # seeded
    assert not np.array_equal(tour, sample_tour(grid, 30, seed=5))


def test_poses_share_the_largest_component():
    grid = OccupancyGrid.from_yaml(str(MAPS / 'warehouse.yaml'))
    poses = sample_poses(grid, 200, seed=2)
    labels = labels_at(grid, poses)
    biggest = np.bincount(ndimage.label(grid.inflate(RADIUS).free_mask())[0].ravel())[1:]
    assert (labels == biggest.argmax() + 1).all()
    assert (clearance_at(grid, poses) > CLEARANCE).all()
    assert len(np.unique(poses[:, :2], axis=0)) > 190     # spread, not one spot


def test_start_goal_pairs_share_a_component():
    grid = OccupancyGrid.from_yaml(str(MAPS / 'depot.yaml'))
    pairs = sample_start_goal(grid, 20, seed=1)
    for start, goal in pairs:
        assert labels_at(grid, [start])[0] == labels_at(grid, [goal])[0] > 0
        assert 2.0 - 1e-3 <= np.linalg.norm(goal[:2] - start[:2]) <= 5.0 + 1e-3
    assert (clearance_at(grid, pairs.reshape(-1, 3)) > CLEARANCE).all()


def test_a_tour_with_no_room_for_its_legs_says_so():
    grid = OccupancyGrid.from_yaml(str(MAPS / 'tb3_sandbox.yaml'))
    with pytest.raises(ValueError, match='no pose'):
        sample_tour(grid, 3, min_distance=50.0, max_distance=60.0)


WALK_START, WALK_GOAL = np.array([1.0, 1.0, 0.3]), np.array([6.0, 4.0, -1.0])


def crossing(a, b, p, q):
    """Parameters (t on a-b, u on p-q) where the two segments cross, or None."""
    d, e = b - a, q - p
    den = d[0] * e[1] - d[1] * e[0]
    if abs(den) < 1e-12:
        return None
    w = p - a
    t = (w[0] * e[1] - w[1] * e[0]) / den
    u = (w[0] * d[1] - w[1] * d[0]) / den
    return (t, u) if 0 <= t <= 1 and 0 <= u <= 1 else None


def open_grid(data=None):
    return OccupancyGrid(np.zeros((100, 100), np.int8) if data is None else data, 0.1)


def test_walkers_cross_the_middle_third_in_free_space():
    grid = open_grid().inflate(WALKER_RADIUS)
    rng = np.random.default_rng(3)
    walkers = []
    for _ in range(20):
        three = walkers_across(grid, WALK_START, WALK_GOAL, 3, rng)
        assert len(three) == 3
        at = [crossing(WALK_START[:2], WALK_GOAL[:2], np.array(w[:2]), np.array(w[2:4]))[0]
              for w in three]
        # The middle third (1.94 m of a 5.83 m line) holds walks 0.6 m apart.
        assert 1 / 3 <= at[0] <= 2 / 3
        assert np.diff(np.sort(at)).min() * np.linalg.norm(WALK_GOAL[:2] - WALK_START[:2]) >= 0.6
        walkers += three
    assert check_walkers(np.ravel(walkers).tolist()) is None
    for x0, y0, x1, y1, speed in walkers:
        a, b = np.array([x0, y0]), np.array([x1, y1])
        assert crossing(WALK_START[:2], WALK_GOAL[:2], a, b) is not None
        assert 0.5 <= speed <= 1.0
        assert 1.2 - 1e-6 <= np.linalg.norm(b - a) <= 3.0 + 1e-6
        assert grid.segments_free(a[None], b[None])[0]
        assert point_segment_distance(np.stack([WALK_START[:2], WALK_GOAL[:2]]), a, b).min() > 0.65


def test_walkers_are_seeded_and_nested():
    grid = open_grid().inflate(WALKER_RADIUS)
    three = walkers_across(grid, WALK_START, WALK_GOAL, 3, np.random.default_rng([0, 1, 2]))
    one = walkers_across(grid, WALK_START, WALK_GOAL, 1, np.random.default_rng([0, 1, 2]))
    other = walkers_across(grid, WALK_START, WALK_GOAL, 1, np.random.default_rng([0, 1, 3]))
    assert one == three[:1] and other != one


def test_walkers_keep_out_of_walls():
    # A wall across the whole map over the line's middle third: the walks go round it.
    data = np.zeros((100, 100), np.int8)
    data[:, 35:42] = 100
    grid = open_grid(data).inflate(WALKER_RADIUS)
    walkers = walkers_across(grid, WALK_START, WALK_GOAL, 3, np.random.default_rng(0), tries=100)
    assert len(walkers) == 3
    for x0, y0, x1, y1, _ in walkers:
        assert grid.segments_free(np.array([[x0, y0]]), np.array([[x1, y1]]))[0]
        assert crossing(WALK_START[:2], WALK_GOAL[:2], np.array([x0, y0]), np.array([x1, y1]))
    # A wall everywhere but the start and the goal: no walk at all.
    data[:] = 100
    assert walkers_across(open_grid(data), WALK_START, WALK_GOAL, 2,
                          np.random.default_rng(0), tries=20) == []
