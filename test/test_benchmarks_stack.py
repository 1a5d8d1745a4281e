"""The pure logic of benchmarks/stack.py and benchmarks/cpu.py (no ROS, no drives)."""

import sys
from pathlib import Path

import numpy as np
import pytest

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.sim.walkers import WALKER_RADIUS, check_walkers

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'benchmarks'))
import cpu  # noqa: E402
import stack  # noqa: E402

START, GOAL = np.array([1.0, 1.0, 0.3]), np.array([6.0, 4.0, -1.0])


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
        three = stack.walkers_across(grid, START, GOAL, 3, rng)
        assert len(three) == 3
        at = [crossing(START[:2], GOAL[:2], np.array(w[:2]), np.array(w[2:4]))[0]
              for w in three]
        # The middle third (1.94 m of a 5.83 m line) holds walks 0.6 m apart.
        assert 1 / 3 <= at[0] <= 2 / 3
        assert np.diff(np.sort(at)).min() * np.linalg.norm(GOAL[:2] - START[:2]) >= 0.6
        walkers += three
    assert check_walkers(np.ravel(walkers).tolist()) is None
    for x0, y0, x1, y1, speed in walkers:
        a, b = np.array([x0, y0]), np.array([x1, y1])
        assert crossing(START[:2], GOAL[:2], a, b) is not None
        assert 0.5 <= speed <= 1.0
        assert 1.2 - 1e-6 <= np.linalg.norm(b - a) <= 3.0 + 1e-6
        assert grid.segments_free(a[None], b[None])[0]
        assert min(stack.segment_point_distance(a, b, p)[0] for p in (START, GOAL)) > 0.65


def test_walkers_are_seeded_and_nested():
    grid = open_grid().inflate(WALKER_RADIUS)
    three = stack.walkers_across(grid, START, GOAL, 3, np.random.default_rng([0, 1, 2]))
    one = stack.walkers_across(grid, START, GOAL, 1, np.random.default_rng([0, 1, 2]))
    other = stack.walkers_across(grid, START, GOAL, 1, np.random.default_rng([0, 1, 3]))
    assert one == three[:1] and other != one


def test_walkers_keep_out_of_walls():
    # A wall across the whole map over the line's middle third: the walks go round it.
    data = np.zeros((100, 100), np.int8)
    data[:, 35:42] = 100
    grid = open_grid(data).inflate(WALKER_RADIUS)
    walkers = stack.walkers_across(grid, START, GOAL, 3, np.random.default_rng(0), tries=100)
    assert len(walkers) == 3
    for x0, y0, x1, y1, _ in walkers:
        assert grid.segments_free(np.array([[x0, y0]]), np.array([[x1, y1]]))[0]
        assert crossing(START[:2], GOAL[:2], np.array([x0, y0]), np.array([x1, y1]))
    # A wall everywhere but the start and the goal: no walk at all.
    data[:] = 100
    assert stack.walkers_across(open_grid(data), START, GOAL, 2,
                                np.random.default_rng(0), tries=20) == []


def test_configuration_options():
    assert stack.choice_list(['td3,pure_pursuit', 'td3'], ('pure_pursuit', 'td3'),
                             'controller') == ['td3', 'pure_pursuit']
    with pytest.raises(SystemExit, match='--engine'):
        stack.choice_list(['planar,mujoco'], ('planar', 'bullet'), 'engine')
    config = {'controller': 'td3', 'engine': 'bullet', 'solver': 'q_learning', 'walkers': 1}
    assert stack.config_label(config) == 'td3 / bullet / q_learning / 1 walkers'
    # Rows saved before the axes existed ran the stack's defaults.
    assert stack.config_label(None) == 'pure_pursuit / planar / value_iteration / 0 walkers'
    options = stack.stack_options(config, [[1, 2, 3, 4, 0.5]])
    assert options == ['-p', 'controller_node:controller_type:=td3',
                       '-p', 'sim_node:engine:=bullet', '-p', 'decision_node:solver:=q_learning',
                       '--walker', '1', '2', '3', '4', '0.5']


def test_cpu_shares_over_a_window():
    sampler = cpu.Sampler(stack_pid=0)
    sampler.samples = [(t, {'a': 0.1 * t, 'b': 0.02 * t}) for t in np.arange(0.0, 10.0, 0.5)]
    shares = sampler.shares(2.2, 6.0)
    assert shares['window_s'] == pytest.approx(3.5)   # samples 2.5 .. 6.0
    assert shares['a'] == pytest.approx(10.0) and shares['b'] == pytest.approx(2.0)
    with pytest.raises(RuntimeError):
        sampler.shares(2.1, 2.4)
    assert cpu.cpu_seconds(2 ** 22 + 7) is None   # above pid_max: no such process


def test_soak_growth_is_the_slope_after_warm_up_per_sim_hour():
    import soak
    # 10 MB in the warm-up, then 2 MB per sim hour: only the slope after WARM_UP counts.
    t = np.arange(0.0, 3600.0, 10.0)
    memory = [{'sim_s': s, 'planner_node': 100.0 + (10.0 if s >= soak.WARM_UP else s / 30.0)
               + 2.0 * s / 3600.0} for s in t]
    assert soak.growth(memory)['planner_node'] == pytest.approx(2.0, abs=1e-6)
    assert soak.growth(memory[:20]) == {}   # nothing after the warm-up to fit


def test_soak_table_reports_every_part():
    import soak
    results = {'planner': {'rate_hz': 20.0, 'minutes': 5, 'goals': 6000, 'answered': 5990,
                           'superseded': 7, 'lost': 3, 'empty_plans': 0, 'p50_ms': 9.0,
                           'p99_ms': 14.0, 'max_ms': 40.0,
                           'memory_mb': [{'t': 0, 'map_node': 1.0, 'planner_node': 2.0}]},
               'stack': {'sim_minutes': 60, 'drives': [
                   {'success': True, 'drive_s': 12.0, 'collisions_total': 0,
                    'end_sim_s': 3601.0}], 'memory_mb': [{'sim_s': 0.0, 'sim_node': 5.0}],
                   'growth_mb_per_h': {}}}
    text = soak.table(results)
    assert '5990 / 7 / 3' in text and '9.0 / 14.0 / 40.0' in text
    assert '| goals / arrived | 1 / 1 |' in text and 'sim_node memory' in text
