"""LocalNavEnv: env checkers, its observation, reproducibility, episode ends, vector envs."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

from conftest import DEFAULT_MAP
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.observation import ObservationConfig, build_observation, command_to_action
from mdp_planner.sim.nav_env import DIFFICULTIES, LocalNavEnv, RewardConfig
from mdp_planner.sim.obstacles import KINDS, make_layout
from mdp_planner.sim.world import RobotConfig


def test_gymnasium_and_sb3_check_env():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')  # "no spec, cannot test other render modes"
        check_env(LocalNavEnv())
        sb3_check_env(LocalNavEnv(), warn=True)


def test_observation_is_the_contract_scaled_by_the_robot():
    robot = RobotConfig(max_linear=0.5, max_angular=2.0)
    env = LocalNavEnv(difficulty='empty', robot=robot, n_sectors=12, max_target_distance=4.0)
    assert env.obs_config == ObservationConfig(n_sectors=12, max_target_distance=4.0,
                                               max_linear=0.5, max_angular=2.0)
    assert env.observation_space.shape == (17,)
    obs, _ = env.reset(seed=1)
    for _ in range(5):
        obs, *_ = env.step(np.array([1.0, 0.5]))
    w = env.world
    want = build_observation(w.scan(), env.lidar.angles, env.target_in_robot_frame(), w.v,
                             w.omega, env.obs_config, range_min=env.lidar.range_min)
    assert np.array_equal(obs, want)
    assert obs[-2] == pytest.approx(w.v / 0.5) and w.v > 0.1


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


def test_walker_scene_is_reproducible_per_seed():
    actions = np.random.default_rng(1).uniform(-1, 1, (40, 2))
    env = LocalNavEnv(difficulty='walkers')
    first = rollout(env, 7, actions)
    walkers = env.reset(seed=7)[1]['walkers']
    again = rollout(env, 7, actions)
    assert 1 <= len(walkers) <= 3
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    assert env.reset(seed=7)[1]['walkers'] == walkers
    assert env.reset(seed=8)[1]['walkers'] != walkers


def test_walkers_cross_the_route():
    from mdp_planner.core.polyline import distance_to_polyline, point_segment_distance
    from mdp_planner.sim.walkers import WALKER_RADIUS
    from mdp_planner.tools.train import make_env
    env = make_env('walkers')
    nav = env.nav
    counts, near_route, moving = [], [], 0
    for seed in range(20):
        _, info = env.reset(seed=seed)
        start, route = info['route'][0], info['route']
        counts.append(len(info['walkers']))
        clearance = nav.grid.clearance()
        for x0, y0, x1, y1, speed in info['walkers']:
            a, b = np.array([x0, y0]), np.array([x1, y1])
            # The beat crosses the straight way from start to target (or stands on it) ...
            way = np.array([start, nav.target])
            assert point_segment_distance(np.linspace(start, nav.target, 200), a, b).min() < 0.05
            assert distance_to_polyline(a, way) > 0.5 or distance_to_polyline(b, way) > 0.5 \
                or np.array_equal(a, b)
            moving += not np.array_equal(a, b)
            # ... keeps off the walls, and stands in the planned route's way.
            beat = np.linspace(a, b, 50)
            cells = nav.grid.world_to_cell(beat)
            assert clearance[cells[:, 1], cells[:, 0]].min() >= WALKER_RADIUS
            near_route.append(min(distance_to_polyline(p, route) for p in beat)
                              < WALKER_RADIUS + nav.robot.radius)
    assert set(counts) == {1, 2, 3}
    assert np.mean(near_route) >= 0.9 and moving >= 0.5 * sum(counts)


def test_walkers_move_and_only_walker_scenes_have_them():
    env = LocalNavEnv(difficulty='walkers')
    env.reset(seed=3)
    before = env.world.walker_poses.copy()
    walked = env.world.walker_travelled
    for _ in range(20):
        env.step(np.array([-1.0, 0.0]))  # stand still: nobody waits for the robot
    moved = np.hypot(*(env.world.walker_poses[:, :2] - before[:, :2]).T)
    specs = env.world.walkers
    standing = np.all(specs[:, :2] == specs[:, 2:4], axis=1)
    assert np.all(env.world.walker_travelled[~standing] != walked[~standing])
    assert np.all(moved[standing] == 0.0) and moved.max() > 0.1
    env = LocalNavEnv(difficulty='mixed', mix={'walkers': 1.0, 'empty': 1.0})
    kinds = {}
    for seed in range(30):
        info = env.reset(seed=seed)[1]
        kinds.setdefault(info['kind'], []).append(len(env.world.walkers))
    assert set(kinds) == {'walkers', 'empty'}
    assert min(kinds['walkers']) >= 1 and max(kinds['empty']) == 0
    with pytest.raises(ValueError):
        LocalNavEnv(difficulty='mixed', mix={'crowd': 1.0})


def test_walker_env_passes_check_env():
    from gymnasium.utils.env_checker import check_env
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        check_env(LocalNavEnv(difficulty='walkers'))
