"""The pure logic of benchmarks/stack.py and benchmarks/cpu.py (no ROS, no drives)."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'benchmarks'))
import cpu  # noqa: E402
import stack  # noqa: E402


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
    trained = dict(config, model='/tmp/runs/a/model.npz')
    assert stack.config_label(trained) == 'td3 (model.npz) / bullet / q_learning / 1 walkers'
    assert stack.stack_options(trained, [])[-2:] == [
        '-p', 'controller_node:model_path:=/tmp/runs/a/model.npz']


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
