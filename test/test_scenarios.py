"""Seeded scenarios: start/goal pairs and goal tours keep their promises on real maps."""

import numpy as np
import pytest
from scipy import ndimage

from conftest import MAPS
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.tools.scenarios import sample_poses, sample_start_goal, sample_tour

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
