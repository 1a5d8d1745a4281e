"""LocalNavEnv: env checkers, observation layout, reproducibility, episode ends, vector envs."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

from conftest import DEFAULT_MAP
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.sim.nav_env import (DIFFICULTIES, LocalNavEnv, RewardConfig, action_to_command,
                                     build_observation, command_to_action, lidar_sectors)
from mdp_planner.sim.obstacles import KINDS, make_layout


def test_gymnasium_and_sb3_check_env():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')  # "no spec, cannot test other render modes"
        check_env(LocalNavEnv())
        sb3_check_env(LocalNavEnv(), warn=True)


def test_observation_layout():
    angles = np.deg2rad(np.arange(360.0))
    ranges = np.full(360, np.inf)
    ranges[90] = 0.7  # on the left
    ranges[0] = np.nan  # erroneous: ignored
    ranges[180] = 0.0  # a driver's "no echo" below range_min: ignored
    ranges[270] = 0.12  # right at range_min: a real, close return
    obs = build_observation(ranges, angles, target_xy=(0.0, -2.0), v=0.11, omega=-2.84,
                            range_min=0.12)
    assert obs.shape == (29,) and obs.dtype == np.float32
    sectors = obs[:24]
    assert sectors[6] == pytest.approx(0.7 / 3.5)
    assert sectors[18] == pytest.approx(0.12 / 3.5)
    assert np.all(np.delete(sectors, [6, 18]) == 1.0)
    assert obs[24] == pytest.approx(2.0 / 5.0)
    assert obs[25] == pytest.approx(0.0, abs=1e-7) and obs[26] == pytest.approx(-1.0)
    assert obs[27] == pytest.approx(0.5) and obs[28] == pytest.approx(-1.0)
    # Sector 0 is centred on the heading: beams at -7 and +7 degrees both fall in it.
    near = np.full(360, np.inf)
    near[353] = 1.0
    assert lidar_sectors(near, angles)[0] == pytest.approx(1.0 / 3.5)
    near[353], near[8] = np.inf, 1.0
    assert lidar_sectors(near, angles)[1] == pytest.approx(1.0 / 3.5)


def test_action_mapping_round_trip():
    assert action_to_command([-1.0, 0.0]) == (0.0, 0.0)
    assert action_to_command([1.0, -1.0]) == pytest.approx((0.22, -2.84))
    assert action_to_command([5.0, 5.0]) == pytest.approx((0.22, 2.84))
    assert action_to_command([-1.0, 0.0], allow_reverse=True) == pytest.approx((-0.22, 0.0))
    for reverse in (False, True):
        a = np.array([0.3, -0.6], dtype=np.float32)
        v, w = action_to_command(a, allow_reverse=reverse)
        assert np.allclose(command_to_action(v, w, allow_reverse=reverse), a, atol=1e-6)


def rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(a)
        out.append(np.append(obs, reward))
        if terminated or truncated:
            break
    return out


def test_reset_seed_reproduces_the_episode():
    actions = np.random.default_rng(0).uniform(-1, 1, (60, 2))
    env = LocalNavEnv(difficulty='cluttered')
    first = rollout(env, 11, actions)
    rollout(env, 12, actions)
    again = rollout(env, 11, actions)
    assert len(first) == len(again)
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    other = rollout(env, 12, actions)
    assert not np.array_equal(first[0], other[0])


def steer_to_target(env, obs):
    """A proportional controller on the observation: turn to the target, then go."""
    bearing = math.atan2(obs[-3], obs[-4])
    omega = float(np.clip(2.0 * bearing, -2.84, 2.84))
    v = 0.22 if abs(bearing) < 0.3 else 0.0
    return command_to_action(v, omega)


def test_goal_ends_an_empty_episode_with_success():
    env = LocalNavEnv(difficulty='empty')
    obs, _ = env.reset(seed=3)
    total = 0.0
    for _ in range(env.max_steps):
        obs, reward, terminated, truncated, info = env.step(steer_to_target(env, obs))
        total += reward
        if terminated or truncated:
            break
    assert terminated and info['is_success'] and not info['collision']
    assert info['distance'] <= env.goal_radius
    assert total > RewardConfig().goal  # progress plus the goal bonus


def test_collision_terminates():
    env = LocalNavEnv(difficulty='empty')
    obs, _ = env.reset(seed=0)
    for _ in range(env.max_steps):  # straight ahead until the arena wall
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0]))
        if terminated or truncated:
            break
    assert terminated and info['collision'] and not info['is_success']
    assert reward < RewardConfig().collision / 2
    assert env.world.clearance() >= -1e-6


def test_truncation_at_step_limit():
    env = LocalNavEnv(difficulty='empty', max_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        _, _, terminated, truncated, info = env.step(np.array([-1.0, 0.0]))  # stand still
    assert truncated and not terminated and not info['is_success']


def test_layout_kinds_and_curriculum():
    rng = np.random.default_rng(0)
    for kind in KINDS:
        layout = make_layout(kind, rng)
        assert layout.grid.data.shape == (160, 160)
        assert (layout.split is not None) == (kind == 'doors')
    assert set(KINDS) < set(DIFFICULTIES)
    env = LocalNavEnv(difficulty='curriculum', curriculum_level=0.0)
    kinds = {env.reset(seed=s)[1]['kind'] for s in range(5)}
    assert kinds == {'empty'}
    env.curriculum_level = 1.0
    kinds = {env.reset(seed=s)[1]['kind'] for s in range(30)}
    assert len(kinds) >= 3


def test_given_grid():
    grid = OccupancyGrid.from_yaml(str(DEFAULT_MAP))
    env = LocalNavEnv(grid=grid, target_distance=(1.0, 2.5))
    obs, info = env.reset(seed=0)
    assert info['kind'] == 'grid'
    assert grid.is_free([env.world.pose[:2], env.target]).all()
    assert 1.0 <= math.hypot(*(env.target - env.world.pose[:2])) <= 2.5
    assert env.render() is None
    img = LocalNavEnv(grid=grid, render_mode='rgb_array')
    img.reset(seed=0)
    assert img.render().shape == (grid.height, grid.width, 3)


@pytest.mark.parametrize('vector', ['sync', 'async'])
def test_vector_envs(vector):
    make = [lambda: LocalNavEnv(difficulty='mixed') for _ in range(2)]
    cls = gym.vector.SyncVectorEnv if vector == 'sync' else gym.vector.AsyncVectorEnv
    envs = cls(make)
    try:
        obs, _ = envs.reset(seed=[1, 2])
        assert obs.shape == (2, 29)
        for _ in range(20):
            obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        assert obs.shape == (2, 29) and reward.shape == (2,)
        assert envs.observation_space.shape == (2, 29)
    finally:
        envs.close()
