"""Tabular Q-learning: Taxi-v4 to the optimal policy, the SB3-style API, route envs."""


import gymnasium as gym
import numpy as np
import pytest

from mdp_planner.core import qlearning
from mdp_planner.core.mdp import q_from_v, value_iteration
from mdp_planner.core.qlearning import BatchQLearning, QLearning, linear_schedule, toy_text_mdp
from mdp_planner.core.roadmap import Roadmap
from mdp_planner.core.route_mdp import RouteEnv, RouteMDP

EVAL_SEEDS = range(10_000, 11_000)


def greedy_returns(env, act, seeds):
    """Return of each seeded episode under ``act(obs)``, played in the real env."""
    out = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        total, done = 0.0, False
        while not done:
            obs, r, terminated, truncated, _ = env.step(act(obs))
            total += r
            done = terminated or truncated
        out.append(total)
    return np.array(out)


def taxi_agent(seed, **kw):
    args = dict(learning_rate=1.0, gamma=0.99, exploration_initial_eps=0.0,
                exploration_final_eps=0.0, q_init=20.0, planning_steps=50, seed=seed)
    args.update(kw)
    return QLearning(gym.make('Taxi-v4'), **args)


def stop_after_episodes(n):
    return lambda locals_, globals_: locals_['self'].num_episodes < n


def test_taxi_reaches_the_optimal_policy_within_600_episodes():
    # Optimistic values (20 = the best reward) with alpha = 1 and Dyna-Q replays; the issue's
    # target is <= 1000 episodes, measured here at 83-174 over ten seeds.
    env = gym.make('Taxi-v4')
    mdp, n = toy_text_mdp(env, gamma=0.99)
    optimal = value_iteration(mdp, tol=1e-9).policy[:n]
    agent = taxi_agent(seed=0)
    # Episodes, not seconds: the training time is benchmarks/decision.py's to measure.
    agent.learn(60_000, callback=stop_after_episodes(600))
    assert agent.num_episodes <= 600
    best = greedy_returns(env, lambda s: int(optimal[s]), EVAL_SEEDS)
    learned = greedy_returns(env, lambda s: agent.predict(s)[0], EVAL_SEEDS)
    assert learned.mean() == pytest.approx(best.mean(), abs=1e-12)
    np.testing.assert_array_equal(learned, best)


def test_plain_q_learning_is_much_slower_on_taxi():
    # Same budget without the planning replays: not yet optimal (this is what Dyna buys).
    env = gym.make('Taxi-v4')
    mdp, n = toy_text_mdp(env, gamma=0.99)
    optimal = value_iteration(mdp, tol=1e-9).policy[:n]
    best = greedy_returns(env, lambda s: int(optimal[s]), range(200))
    agent = taxi_agent(seed=0, planning_steps=0)
    agent.learn(60_000, callback=stop_after_episodes(200))
    learned = greedy_returns(env, lambda s: agent.predict(s)[0], range(200))
    assert learned.mean() < best.mean()


def test_predict_save_load_round_trip(tmp_path):
    agent = taxi_agent(seed=1)
    agent.learn(3000)
    path = tmp_path / 'taxi.npz'
    agent.save(path)
    again = QLearning.load(path)
    obs = np.arange(500)
    a1, state = agent.predict(obs, deterministic=True)
    a2, _ = again.predict(obs, deterministic=True)
    assert state is None and a1.shape == (500,)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(agent.q_table, again.q_table)
    assert isinstance(agent.predict(3)[0], int)
    with pytest.raises(ValueError, match='no env'):
        again.learn(10)
    again.set_env(gym.make('Taxi-v4'))
    again.learn(10)
    assert again.num_timesteps == 10


def test_save_load_round_trips_schedules_exploration_and_the_model(tmp_path):
    agent = taxi_agent(seed=4, learning_rate=linear_schedule(0.9, 0.2, 0.5),
                       exploration_initial_eps=0.6, exploration_final_eps=0.1,
                       exploration_fraction=1.0)
    agent.learn(1500)
    eps = agent.exploration_rate
    assert 0.1 < eps < 0.6                 # mid-schedule: not the final epsilon
    path = tmp_path / 'taxi.npz'
    agent.save(path)
    again = QLearning.load(path, env=gym.make('Taxi-v4'))
    assert again.learning_rate == linear_schedule(0.9, 0.2, 0.5)
    assert again.learning_rate(0.75) == pytest.approx(0.55)
    assert again.exploration_rate == eps
    assert (again.num_timesteps, again.num_episodes) == (1500, agent.num_episodes)
    assert again.episode_returns == agent.episode_returns
    np.testing.assert_array_equal(again._model_next, agent._model_next)
    np.testing.assert_array_equal(again._seen, agent._seen)
    # Same generator state and epsilon: the same exploring actions.
    obs = np.arange(500)
    np.testing.assert_array_equal(agent.predict(obs, deterministic=False)[0],
                                  again.predict(obs, deterministic=False)[0])
    again.learn(10)
    assert np.isfinite(again.q_table[again.action_mask]).all()


def test_a_callable_learning_rate_is_not_saved_and_load_says_so(tmp_path):
    agent = taxi_agent(seed=5, learning_rate=lambda progress: 0.5 * progress)
    agent.learn(200)
    path = tmp_path / 'taxi.npz'
    with pytest.warns(UserWarning, match='not saved'):
        agent.save(path)
    with pytest.warns(UserWarning, match='learning_rate='):
        again = QLearning.load(path, env=gym.make('Taxi-v4'))
    assert again.learning_rate is None     # never a silent stand-in
    np.testing.assert_array_equal(again.predict(np.arange(500))[0],
                                  agent.predict(np.arange(500))[0])
    with pytest.raises(ValueError, match='learning_rate='):
        again.learn(10)
    fixed = QLearning.load(path, env=gym.make('Taxi-v4'), learning_rate=0.3)
    assert fixed.learning_rate == 0.3
    fixed.learn(10)
    assert fixed.num_timesteps == 10


def test_learn_with_a_progress_bar(capsys):
    agent = taxi_agent(seed=6)
    agent.learn(300, progress_bar=True)
    assert agent.num_timesteps == 300
    assert '300' in capsys.readouterr().err   # tqdm drew the bar (total 300 steps)


def test_callbacks_stop_training_sb3_style():
    from stable_baselines3.common.callbacks import BaseCallback

    class StopAt(BaseCallback):
        def _on_step(self):
            return self.n_calls < 123

    agent = taxi_agent(seed=2)
    agent.learn(1000, callback=StopAt())
    assert agent.num_timesteps == 123
    agent = taxi_agent(seed=2)
    agent.learn(1000, callback=lambda locals_, globals_: locals_['step'] < 41)
    assert agent.num_timesteps == 42


def test_schedules_and_exploration():
    s = linear_schedule(1.0, 0.1, 0.5)
    assert s(1.0) == 1.0 and s(0.75) == pytest.approx(0.55) and s(0.2) == 0.1
    agent = QLearning(gym.make('Taxi-v4'), learning_rate=linear_schedule(0.5, 0.1),
                      exploration_initial_eps=1.0, exploration_final_eps=0.05,
                      exploration_fraction=0.5, seed=3)
    agent.learn(2000)
    assert agent.exploration_rate == pytest.approx(0.05)
    assert np.isfinite(agent.q_table).all()


def test_frozen_lake_deterministic_is_solved():
    env = gym.make('FrozenLake-v1', is_slippery=False)
    agent = QLearning(env, learning_rate=1.0, gamma=0.95, exploration_initial_eps=0.0,
                      exploration_final_eps=0.0, q_init=1.0, seed=0)
    agent.learn(3000)
    returns = greedy_returns(env, lambda s: agent.predict(s)[0], range(5))
    assert returns.min() == 1.0


def test_same_seed_same_q_table():
    a, b = taxi_agent(seed=7), taxi_agent(seed=7)
    a.learn(2000)
    b.learn(2000)
    np.testing.assert_array_equal(a.q_table, b.q_table)


def test_non_discrete_spaces_are_refused():
    with pytest.raises(TypeError, match='Discrete'):
        QLearning(gym.make('CartPole-v1'))


def two_route_roadmap():
    """Start 0, goal 3: a short road 0-1-3 and a longer one 0-2-3."""
    nodes = np.array([[0.0, 0.0], [2.0, 0.5], [2.0, -2.0], [4.0, 0.0]])
    return Roadmap.from_graph(nodes, [(0, 1), (1, 3), (0, 2), (2, 3)])


def test_q_learning_on_a_route_env_finds_the_mdp_policy():
    rm = two_route_roadmap()
    success = np.ones(rm.n_edges)
    e = int(np.flatnonzero((rm.edges == [1, 3]).all(axis=1))[0])
    success[e] = 0.3                       # the short road is often blocked
    route = RouteMDP(rm, 3, success=success, nominal_speed=1.0, failure_cost=5.0)
    route.solve()
    env = RouteEnv(route, start=0)
    agent = QLearning(env, learning_rate=linear_schedule(0.5, 0.05), gamma=1.0,
                      exploration_initial_eps=0.5, exploration_final_eps=0.05,
                      q_init=route.optimistic_q(), seed=0)
    agent.learn(20_000)
    # Only valid slots are ever greedy, and the learned route is the MDP's.
    assert route.action_mask[np.arange(4), agent.greedy_policy()].all()
    learned = route.most_likely_route(0, policy=agent.greedy_policy())
    np.testing.assert_array_equal(learned, route.most_likely_route(0))
    np.testing.assert_array_equal(learned, [0, 2, 3])
    assert -agent.q_table[0].max() == pytest.approx(route.expected_time(0), rel=0.05)


def test_batch_q_learning_learns_the_mdp_values_on_a_route_env():
    rm = two_route_roadmap()
    success = np.full(rm.n_edges, 0.9)
    e = int(np.flatnonzero((rm.edges == [1, 3]).all(axis=1))[0])
    success[e] = 0.3                       # the short road is often blocked
    route = RouteMDP(rm, 3, success=success, nominal_speed=1.0, failure_cost=5.0)
    route.solve(tol=1e-9)
    env = RouteEnv(route, start=0)
    # Warm start from the model without the evidence: every edge at 0.9.
    agent = BatchQLearning(env, n_envs=64, learning_rate=0.05, gamma=1.0,
                           q_init=route.retry_q(np.full(rm.n_edges, 0.9)), seed=0)
    assert route.most_likely_route(0, policy=agent.greedy_policy()).tolist() == [0, 1, 3]
    agent.learn(20_000)
    assert agent.num_timesteps == 20_032 and agent.num_episodes > 1000   # whole batches
    assert route.most_likely_route(0, policy=agent.greedy_policy()).tolist() == [0, 2, 3]
    # The values acted on are near value iteration's (the env's noise averages out); the
    # blocked road, rarely tried once found worse, is learned to be worse than the detour.
    assert route.action_mask[np.arange(4), agent.greedy_policy()].all()
    np.testing.assert_allclose(agent.q_table[:3].max(axis=1), route.V[:3], rtol=0.02)
    q_star = q_from_v(route.mdp, route.state_V)
    short = route.neighbor_edge[1] == e
    assert agent.q_table[1, short][0] < agent.q_table[1, ~short & route.action_mask[1]].max()
    assert q_star[1, short][0] <= agent.q_table[1, short][0]


def test_episode_returns_are_bounded(monkeypatch):
    monkeypatch.setattr(qlearning, 'MAX_EPISODE_RETURNS', 50)
    env = gym.make('FrozenLake-v1', is_slippery=False)
    agent = QLearning(env, learning_rate=1.0, gamma=0.9, exploration_initial_eps=1.0,
                      exploration_final_eps=1.0, seed=0)
    agent.learn(5000)
    assert agent.num_episodes > 200
    assert 50 <= len(agent.episode_returns) <= 100
    # The batch learner keeps the latest ones too.
    route = RouteMDP(two_route_roadmap(), 3, nominal_speed=1.0)
    agent = BatchQLearning(RouteEnv(route, start=0), n_envs=16, seed=0)
    agent.learn(2000)
    assert agent.num_episodes > 200 and len(agent.episode_returns) == 50
