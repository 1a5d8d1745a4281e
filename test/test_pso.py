"""PSO on the seed's example and a 30-D sphere; the path optimiser's guarantees."""

import numpy as np
import pytest

from mdp_planner.core import pso
from mdp_planner.core.global_planner import GlobalPlanner, PlanSettings
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.roadmap import build_prm
from mdp_planner.core.smoothing import (drop_collinear, optimize, path_cost, shortcut,
                                        smooth)


def seed_objective(x):
    return x[:, 0] ** 2 + x[:, 1] ** 2 + 1.0


def test_pso_reaches_the_seed_minimum():
    calls = []

    def f(x):
        calls.append(x.shape)
        return seed_objective(x)

    x, fx, history = pso.minimize(f, ([-10, -10], [10, 10]), n_particles=30, iters=100, seed=0)
    assert abs(fx - 1.0) < 1e-6
    assert np.allclose(x, 0.0, atol=1e-3)
    assert len(calls) == 100 and all(c == (30, 2) for c in calls)  # one batch per iteration
    assert len(history) == 100 and np.all(np.diff(history) <= 0)
    assert history[-1] == fx


def test_pso_is_seeded_and_bounded():
    a = pso.minimize(seed_objective, ([1, 2], [3, 4]), n_particles=10, iters=30, seed=7)
    b = pso.minimize(seed_objective, ([1, 2], [3, 4]), n_particles=10, iters=30, seed=7)
    c = pso.minimize(seed_objective, ([1, 2], [3, 4]), n_particles=10, iters=30, seed=8)
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    assert not np.array_equal(a[2], c[2]) or not np.array_equal(a[0], c[0])
    # The box excludes the unconstrained minimum: the corner (1, 2) is the answer.
    assert np.allclose(a[0], [1, 2], atol=1e-6) and a[1] == pytest.approx(6.0)


def test_pso_30d_sphere_and_x0():
    def sphere(x):
        return np.sum(x * x, axis=1)

    _, fx, _ = pso.minimize(sphere, (-5 * np.ones(30), 5 * np.ones(30)), n_particles=40,
                            iters=600, seed=1)
    assert fx < 1e-3
    x0 = np.full(30, 0.01)
    _, fx0, hist = pso.minimize(sphere, (-5 * np.ones(30), 5 * np.ones(30)), n_particles=5,
                                iters=1, seed=1, x0=x0)
    assert fx0 <= sphere(x0[None])[0] and hist[0] == fx0
    with pytest.raises(ValueError):
        pso.minimize(sphere, ([1.0], [0.0]))


def random_map(rng, size=60, res=0.05):
    data = np.zeros((size, size), np.int8)
    data[[0, -1], :] = 100
    data[:, [0, -1]] = 100
    for _ in range(int(rng.integers(3, 9))):
        r, c = rng.integers(2, size - 8, 2)
        h, w = rng.integers(2, 10, 2)
        data[r:r + h, c:c + w] = 100
    return OccupancyGrid(data, res, (0.0, 0.0, 0.0))


def test_path_optimiser_never_longer_never_colliding():
    """Property test over 40 random maps x 3 queries, roadmap and grid paths."""
    rng = np.random.default_rng(0)
    checked = 0
    for trial in range(40):
        grid = random_map(rng)
        planner = GlobalPlanner()
        planner.set_map(grid)
        planner.set_roadmap(build_prm(grid, 300, k=8, robot_radius=0.1, seed=trial))
        settings = PlanSettings(robot_radius=0.1, smoothing='none',
                                graph='roadmap' if trial % 2 else 'grid')
        inflated = planner.collision_grid(settings)
        free_cells = np.argwhere(inflated.free_mask())
        for _ in range(3):
            a, b = free_cells[rng.integers(len(free_cells), size=2)]
            pa, pb = inflated.cell_to_world(np.array([a[::-1], b[::-1]]))
            raw = planner.plan(pa, pb, settings)
            if not raw.ok:
                continue

            def free(p, q):
                return inflated.segments_free(p, q)

            assert free(raw.points[:-1], raw.points[1:]).all()
            base = path_cost(raw.points)
            for out in (shortcut(raw.points, free),
                        optimize(raw.points, free, n_particles=12, iters=25, seed=trial)):
                assert path_cost(out) <= base + 1e-9
                assert np.allclose(out[0], raw.points[0]) and np.allclose(out[-1], raw.points[-1])
                assert free(out[:-1], out[1:]).all()
            checked += 1
    assert checked >= 80


def test_shortcut_straightens_an_open_zigzag_and_pso_tightens_corners():
    grid = OccupancyGrid(np.zeros((40, 40), np.int8), 0.05)
    zigzag = np.array([[0.1, 0.1], [0.5, 1.5], [1.0, 0.2], [1.5, 1.6], [1.9, 1.9]])
    out = shortcut(zigzag, grid.segments_free)
    assert len(out) == 2 and path_cost(out) == pytest.approx(np.hypot(1.8, 1.8))
    # An L-shaped detour around a block: PSO pulls the corner towards the block.
    data = np.zeros((40, 40), np.int8)
    data[0:30, 15:25] = 100
    block = OccupancyGrid(data, 0.05)
    path = np.array([[0.3, 0.5], [0.3, 1.9], [1.6, 1.9], [1.6, 0.5]])
    assert block.segments_free(path[:-1], path[1:]).all()
    better = optimize(path, block.segments_free, n_particles=24, iters=80, seed=0)
    assert block.segments_free(better[:-1], better[1:]).all()
    assert path_cost(better) < path_cost(path) - 0.3


def test_drop_collinear_and_smooth_dispatch():
    pts = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [1, 2]], float)
    out = drop_collinear(pts)
    assert out.tolist() == [[0, 0], [2, 0], [2, 2], [1, 2]]
    assert path_cost(out) == pytest.approx(path_cost(pts))
    grid = OccupancyGrid(np.zeros((60, 60), np.int8), 0.05)
    assert np.array_equal(smooth(pts, grid.segments_free, 'none'), pts)
    with pytest.raises(ValueError):
        smooth(pts, grid.segments_free, 'spline')
