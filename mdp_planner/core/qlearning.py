"""Tabular Q-learning (Watkins 1989) with optional Dyna-Q planning (Sutton 1990).

The interface is stable-baselines3's (``QLearning(env, ...)``, ``learn``, ``predict``,
``save``, ``QLearning.load``), so swapping in an SB3 agent for a comparison is one line.
Works on gymnasium envs with ``Discrete`` observation and action spaces.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import asdict, dataclass
from typing import Callable, Optional, Union

import numpy as np

Schedule = Union[float, Callable[[float], float]]
MAX_EPISODE_RETURNS = 10_000   # episode_returns keeps the latest this many


def _as_schedule(value: Schedule) -> Callable[[float], float]:
    """SB3 schedules take ``progress_remaining`` (1 at the start, 0 at the end)."""
    if callable(value):
        return value
    constant = float(value)
    return lambda _progress_remaining: constant


@dataclass(frozen=True)
class LinearSchedule:
    """Go linearly from ``start`` to ``end`` over the first ``fraction`` of training.

    A callable of ``progress_remaining`` like any SB3 schedule, but made of numbers, so
    :meth:`QLearning.save` can store it and :meth:`QLearning.load` rebuild it.
    """

    start: float
    end: float
    fraction: float = 1.0

    def __call__(self, progress_remaining: float) -> float:
        """The value after ``1 - progress_remaining`` of training."""
        done = 1.0 - progress_remaining
        if self.fraction <= 0.0 or done >= self.fraction:
            return self.end
        return self.start + (self.end - self.start) * done / self.fraction


def linear_schedule(start: float, end: float, fraction: float = 1.0) -> LinearSchedule:
    """Go linearly from ``start`` to ``end`` over the first ``fraction`` of training."""
    return LinearSchedule(float(start), float(end), float(fraction))


def _schedule_to_json(value: Schedule):
    """A number, ``{'linear': {...}}``, or ``{'callable': repr}`` for what cannot be saved."""
    if isinstance(value, LinearSchedule):
        return {'linear': asdict(value)}
    if callable(value):
        return {'callable': repr(value)}
    return float(value)


def _schedule_from_json(value):
    """Inverse of :func:`_schedule_to_json`; ``None`` for a callable that was not saved."""
    if isinstance(value, dict) and 'linear' in value:
        return LinearSchedule(**value['linear'])
    if value is None or isinstance(value, dict):
        return None
    return float(value)


class QLearning:
    """Tabular Q-learning agent.

    After a step ``(s, a, r, s')`` Watkins' one-step rule

        Q(s, a) <- Q(s, a) + alpha [r + gamma max_b Q(s', b) - Q(s, a)],

    with ``max_b Q(s', b)`` dropped on termination (not on truncation). Optional speed-ups:
    optimistic ``q_init`` (above the best return: exploration becomes systematic), linear
    alpha / epsilon schedules over the fraction of ``total_timesteps`` done (SB3 style),
    and Dyna-Q: after each real step, ``planning_steps`` updates replay the last outcome
    seen for visited (s, a) pairs drawn uniformly (exact for deterministic envs such as
    Taxi, a sample model otherwise). An env whose ``unwrapped.action_mask`` is a static
    (S, A) bool array (the route env pads nodes to the maximum degree) only ever gets
    available actions; a method of that name (Taxi's ``action_mask(state)``) is ignored.

    Parameters
    ----------
    env : gymnasium.Env
        Discrete observation and action spaces.
    learning_rate : float or callable
        Step size alpha, or a schedule of ``progress_remaining``. Use 1.0 on a
        deterministic env. A number or a :class:`LinearSchedule` survives :meth:`save`;
        any other callable does not (see :meth:`load`).
    gamma : float
        Discount.
    exploration_initial_eps, exploration_final_eps, exploration_fraction : float
        Epsilon-greedy exploration goes linearly from the initial to the final epsilon over
        the first ``exploration_fraction`` of ``total_timesteps`` (SB3 DQN's names).
    q_init : float or (S, A) array
        Initial action values; above the best achievable return is optimistic.
    planning_steps : int
        Dyna-Q model replays per real step (0: plain Q-learning).
    seed : int, optional
        Seeds the agent's generator and the env's first reset.

    """

    def __init__(self, env, learning_rate: Schedule = 0.1, gamma: float = 0.99,
                 exploration_initial_eps: float = 1.0, exploration_final_eps: float = 0.05,
                 exploration_fraction: float = 0.1, q_init=0.0, planning_steps: int = 0,
                 seed: Optional[int] = None, verbose: int = 0):
        self.env = env
        self.learning_rate = learning_rate
        self.gamma = float(gamma)
        self.exploration_initial_eps = float(exploration_initial_eps)
        self.exploration_final_eps = float(exploration_final_eps)
        self.exploration_fraction = float(exploration_fraction)
        self.planning_steps = int(planning_steps)
        self.seed = seed
        self.verbose = verbose
        self.rng = np.random.default_rng(seed)
        self.num_timesteps = 0
        self.num_episodes = 0
        self.episode_returns = []
        self.exploration_rate = self.exploration_initial_eps
        self._last_obs = None
        self._episode_return = 0.0
        n_states, n_actions, self._obs_start = _spaces(env)
        self.n_states, self.n_actions = n_states, n_actions
        mask = getattr(getattr(env, 'unwrapped', env), 'action_mask', None)
        # Only a static table counts (Taxi's own action_mask(state) is a method).
        self.action_mask = (np.ones((n_states, n_actions), dtype=bool)
                            if not isinstance(mask, np.ndarray)
                            else np.asarray(mask, dtype=bool).reshape(n_states, n_actions))
        q = np.broadcast_to(np.asarray(q_init, dtype=np.float64), (n_states, n_actions))
        self.q_table = np.where(self.action_mask, q, -np.inf)
        self._valid = [np.flatnonzero(row) for row in self.action_mask]
        # Dyna-Q model: last outcome of each (s, a); `_seen` lists visited pairs s * A + a.
        self._model_next = np.full(n_states * n_actions, -1, dtype=np.int64)
        self._model_reward = np.zeros(n_states * n_actions)
        self._model_done = np.zeros(n_states * n_actions, dtype=bool)
        self._seen = np.zeros(0, dtype=np.int64)
        self._seen_buffer = []

    # ------------------------------------------------------------------ acting
    def _greedy(self, s: int) -> int:
        row = self.q_table[s]
        best = np.flatnonzero(row == row.max())
        return int(best[0]) if len(best) == 1 else int(best[self.rng.integers(len(best))])

    def _explore(self, s: int, eps: float) -> int:
        if eps > 0.0 and self.rng.random() < eps:
            valid = self._valid[s]
            return int(valid[self.rng.integers(len(valid))])
        return self._greedy(s)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """Action(s) for observation(s); returns ``(action, state)`` as SB3 does.

        Deterministic: the greedy action (lowest index on ties). Otherwise epsilon-greedy
        with the current exploration rate.
        """
        obs = np.asarray(observation, dtype=np.int64) - self._obs_start
        actions = self.q_table[obs.reshape(-1)].argmax(axis=1)
        if not deterministic:
            for i, s in enumerate(obs.reshape(-1)):
                actions[i] = self._explore(int(s), self.exploration_rate)
        if obs.ndim == 0:
            return int(actions[0]), state
        return actions.reshape(obs.shape), state

    # ------------------------------------------------------------------ learning
    def set_env(self, env) -> None:
        """Keep the Q-table, learn on ``env`` from now on (same spaces); SB3's ``set_env``."""
        n_states, n_actions, start = _spaces(env)
        if (n_states, n_actions) != self.q_table.shape:
            raise ValueError(f'env has {n_states} x {n_actions} state-actions, the Q-table '
                             f'{self.q_table.shape}')
        mask = getattr(getattr(env, 'unwrapped', env), 'action_mask', None)
        if isinstance(mask, np.ndarray) and not np.array_equal(mask, self.action_mask):
            # (The per-state action lists take 0.1 s on warehouse's 6900 nodes: only anew.)
            mask = np.asarray(mask, dtype=bool).reshape(self.q_table.shape)
            # Actions that appear start at 0; actions that vanish are never taken again.
            self.q_table[mask & ~self.action_mask] = 0.0
            self.q_table[~mask] = -np.inf
            self.action_mask = mask
            self._valid = [np.flatnonzero(row) for row in mask]
        self.env = env
        self._obs_start = start
        self._last_obs = None
        self._episode_return = 0.0

    def get_env(self):
        """The env the agent learns on (None after ``load`` without one)."""
        return self.env

    def learn(self, total_timesteps: int, callback=None, progress_bar: bool = False,
              reset_num_timesteps: bool = True, log_interval: int = 100):
        """Train for ``total_timesteps`` env steps; returns ``self``.

        ``callback`` is called after every step as SB3's function callbacks are,
        ``callback(locals_, globals_)``, and stops training by returning False; an object
        with an ``on_step()`` method (given ``.model`` and ``.locals``) works too.
        """
        if self.env is None:
            raise ValueError('this agent has no env: pass one to QLearning.load(path, env)')
        if self.learning_rate is None:
            raise ValueError('no learning rate: the saved agent had a callable schedule, which '
                             'is not saved; pass learning_rate= to QLearning.load or set '
                             'agent.learning_rate')
        if reset_num_timesteps:
            self.num_timesteps = 0
        total = int(total_timesteps)
        lr = _as_schedule(self.learning_rate)
        eps_schedule = linear_schedule(self.exploration_initial_eps,
                                       self.exploration_final_eps, self.exploration_fraction)
        bar = _progress(total) if progress_bar else None
        if self._last_obs is None:
            self._last_obs = self._reset(seed=self.seed)
        Q, A, gamma = self.q_table, self.n_actions, self.gamma
        s = self._last_obs
        for step in range(total):
            progress_remaining = 1.0 - step / total
            eps = self.exploration_rate = eps_schedule(progress_remaining)
            alpha = lr(progress_remaining)
            a = self._explore(s, eps)
            obs, reward, terminated, truncated, _ = self.env.step(a)
            s2 = int(obs) - self._obs_start
            reward = float(reward)
            target = reward if terminated else reward + gamma * Q[s2].max()
            Q[s, a] += alpha * (target - Q[s, a])
            if self.planning_steps:
                self._remember(s * A + a, s2, reward, terminated)
                self._plan(alpha)
            self.num_timesteps += 1
            self._episode_return += reward
            s = s2
            done = terminated or truncated
            if done:
                self.num_episodes += 1
                self.episode_returns.append(self._episode_return)
                if len(self.episode_returns) > 2 * MAX_EPISODE_RETURNS:
                    del self.episode_returns[:-MAX_EPISODE_RETURNS]
                self._episode_return = 0.0
                if bar is not None:
                    bar.set_postfix(episodes=self.num_episodes, refresh=False)
                if self.verbose and self.num_episodes % log_interval == 0:
                    recent = np.mean(self.episode_returns[-log_interval:])
                    print(f'episodes {self.num_episodes}  steps {self.num_timesteps}  '
                          f'mean return (last {log_interval}) {recent:.2f}  eps {eps:.3f}')
                s = self._reset()
            self._last_obs = s
            if bar is not None:
                bar.update(1)
            if callback is not None and not _call(callback, self, locals(), globals()):
                break
        if bar is not None:
            bar.close()
        return self

    def _reset(self, seed=None) -> int:
        obs, _ = self.env.reset(seed=seed)
        return int(obs) - self._obs_start

    def _remember(self, sa: int, s2: int, reward: float, terminated: bool):
        if self._model_next[sa] < 0:
            self._seen_buffer.append(sa)
        self._model_next[sa] = s2
        self._model_reward[sa] = reward
        self._model_done[sa] = terminated

    def _flush_seen(self):
        if self._seen_buffer:
            self._seen = np.concatenate([self._seen, np.asarray(self._seen_buffer, np.int64)])
            self._seen_buffer = []

    def _plan(self, alpha: float):
        """``planning_steps`` replayed updates in one vectorised batch (a synchronous sweep)."""
        self._flush_seen()
        sa = self._seen[self.rng.integers(len(self._seen), size=self.planning_steps)]
        q = self.q_table.reshape(-1)
        nxt = self._model_next[sa]
        target = self._model_reward[sa] + np.where(
            self._model_done[sa], 0.0, self.gamma * self.q_table[nxt].max(axis=1))
        q[sa] += alpha * (target - q[sa])

    # ------------------------------------------------------------------ files
    def save(self, path) -> None:
        """Write the agent to ``path`` (``.npz``; no pickle).

        Saved: the Q-table and action mask, every hyperparameter, the learning rate when it
        is a number or a :class:`LinearSchedule`, the current exploration rate, the step
        and episode counters, the episode returns, the Dyna-Q model and the generator
        state. Not saved: the env (pass one to :meth:`load`) and a learning-rate callable
        of any other kind (a warning says so; :meth:`load` asks for it).
        """
        lr = _schedule_to_json(self.learning_rate)
        if isinstance(lr, dict) and 'callable' in lr:
            warnings.warn(f'QLearning.save: the learning-rate callable {lr["callable"]} is not '
                          'saved (use a number or linear_schedule); load will ask for one',
                          stacklevel=2)
        self._flush_seen()
        meta = dict(gamma=self.gamma, exploration_initial_eps=self.exploration_initial_eps,
                    exploration_final_eps=self.exploration_final_eps,
                    exploration_fraction=self.exploration_fraction,
                    exploration_rate=self.exploration_rate,
                    planning_steps=self.planning_steps, seed=self.seed, learning_rate=lr,
                    num_timesteps=self.num_timesteps, num_episodes=self.num_episodes,
                    obs_start=self._obs_start, rng=self.rng.bit_generator.state)
        with open(path, 'wb') as f:
            np.savez(f, q_table=self.q_table, action_mask=self.action_mask,
                     episode_returns=np.asarray(self.episode_returns, dtype=np.float64),
                     model_next=self._model_next, model_reward=self._model_reward,
                     model_done=self._model_done, seen=self._seen,
                     meta=np.array(json.dumps(meta)))

    @classmethod
    def load(cls, path, env=None, **kwargs) -> 'QLearning':
        """Agent from :meth:`save`'s file; ``env`` (optional) is needed to keep learning.

        ``kwargs`` override saved attributes (``learning_rate=...`` supplies a schedule
        that could not be saved; without it such an agent predicts but ``learn`` raises).
        """
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
        meta = json.loads(str(arrays['meta']))
        q_table = arrays['q_table']
        agent = cls.__new__(cls)
        agent.env = env
        for key in ('gamma', 'exploration_initial_eps', 'exploration_final_eps',
                    'exploration_fraction', 'planning_steps', 'seed', 'num_timesteps',
                    'num_episodes'):
            setattr(agent, key, meta[key])
        agent.learning_rate = _schedule_from_json(meta['learning_rate'])
        # Files from before exploration_rate was saved resume at the final epsilon.
        agent.exploration_rate = meta.get('exploration_rate', agent.exploration_final_eps)
        agent.verbose = 0
        agent.rng = np.random.default_rng(agent.seed)
        if 'rng' in meta:
            agent.rng.bit_generator.state = meta['rng']
        agent.episode_returns = arrays.get('episode_returns', np.zeros(0)).tolist()
        agent._last_obs = None
        agent._episode_return = 0.0
        agent._obs_start = int(meta['obs_start'])
        agent.n_states, agent.n_actions = q_table.shape
        agent.action_mask = arrays['action_mask'].astype(bool)
        agent.q_table = q_table.astype(np.float64)
        agent._valid = [np.flatnonzero(row) for row in agent.action_mask]
        n = q_table.size
        agent._model_next = arrays.get('model_next', np.full(n, -1)).astype(np.int64)
        agent._model_reward = arrays.get('model_reward', np.zeros(n)).astype(np.float64)
        agent._model_done = arrays.get('model_done', np.zeros(n)).astype(bool)
        agent._seen = arrays.get('seen', np.zeros(0)).astype(np.int64)
        agent._seen_buffer = []
        for key, value in kwargs.items():
            setattr(agent, key, value)
        if agent.learning_rate is None:
            warnings.warn(f'QLearning.load({path}): the learning rate was a callable that is '
                          'not saved; predict works, learn needs learning_rate= (pass it to '
                          'load or set agent.learning_rate)', stacklevel=2)
        return agent

    def greedy_policy(self) -> np.ndarray:
        """(S,) greedy action per state."""
        return self.q_table.argmax(axis=1)


class BatchQLearning(QLearning):
    """Tabular Q-learning from ``n_envs`` robots driving one env's dynamics side by side.

    Every step each robot takes an epsilon-greedy action in its own episode (episodes
    start where ``env.reset_batch`` puts them and start again on termination or after
    ``env.max_episode_steps``), and the batch of transitions updates the table by
    Watkins' rule, repeats of one (s, a) averaged first: parallel one-step Q-learning
    (Mnih et al. 2016), vectorised instead of threaded. Within a call to :meth:`learn` a
    pair's step size decays harmonically, ``alpha / (1 + alpha (n - 1))`` at its n-th
    update: the table the call starts from weighs as ``1 / alpha - 1`` samples, and the
    noise of a stochastic env averages out instead of staying at the scale of ``alpha``.

    The env provides ``reset_batch(n, rng)`` and ``step_batch(states, actions, rng)``
    (:class:`~mdp_planner.core.route_mdp.RouteEnv` does); ``total_timesteps`` counts the
    transitions of all robots, as SB3 counts a vectorised env's steps. Each call to
    :meth:`learn` starts new episodes. Other parameters are :class:`QLearning`'s (no
    Dyna planning).
    """

    n_envs = 256          # robots (a loaded agent keeps the default)

    def __init__(self, env, n_envs: int = 256, learning_rate: Schedule = 0.02,
                 gamma: float = 0.99, exploration_initial_eps: float = 0.3,
                 exploration_final_eps: float = 0.05, exploration_fraction: float = 0.5,
                 q_init=0.0, seed: Optional[int] = None):
        super().__init__(env, learning_rate=learning_rate, gamma=gamma,
                         exploration_initial_eps=exploration_initial_eps,
                         exploration_final_eps=exploration_final_eps,
                         exploration_fraction=exploration_fraction, q_init=q_init, seed=seed)
        if int(n_envs) < 1:
            raise ValueError(f'n_envs must be >= 1, got {n_envs}')
        self.n_envs = int(n_envs)

    def learn(self, total_timesteps: int, callback=None, progress_bar: bool = False,
              reset_num_timesteps: bool = True, log_interval: int = 100):
        """Train on about ``total_timesteps`` transitions (whole batches); returns ``self``.

        ``callback(locals_, globals_)`` is called after every batch; False stops training.
        """
        env = self.env
        if env is None or self.learning_rate is None:
            raise ValueError('learn needs an env and a learning rate (see QLearning.learn)')
        if reset_num_timesteps:
            self.num_timesteps = 0
        B, A, start = self.n_envs, self.n_actions, self._obs_start
        rounds = max(1, -(-int(total_timesteps) // B))
        lr = _as_schedule(self.learning_rate)
        eps_schedule = linear_schedule(self.exploration_initial_eps,
                                       self.exploration_final_eps, self.exploration_fraction)
        limit = getattr(env.unwrapped, 'max_episode_steps', None) or np.iinfo(np.int64).max
        Q, flat, mask, rng = self.q_table, self.q_table.reshape(-1), self.action_mask, self.rng
        updates = np.zeros(Q.size)              # per pair, this call
        bar = _progress(rounds * B) if progress_bar else None
        s = env.reset_batch(B, rng) - start
        age, ret = np.zeros(B, dtype=np.int64), np.zeros(B)
        for k in range(rounds):
            progress_remaining = 1.0 - k / rounds
            eps = self.exploration_rate = eps_schedule(progress_remaining)
            alpha = lr(progress_remaining)
            a = Q[s].argmax(axis=1)
            explore = np.flatnonzero(rng.random(B) < eps)
            if len(explore):
                a[explore] = np.where(mask[s[explore]], rng.random((len(explore), A)),
                                      -1.0).argmax(axis=1)
            s2, reward, terminated = env.step_batch(s + start, a, rng)
            s2 = np.asarray(s2, dtype=np.int64) - start
            target = reward + np.where(terminated, 0.0, self.gamma * Q[s2].max(axis=1))
            pairs, inverse, n = np.unique(s * A + a, return_inverse=True, return_counts=True)
            before = updates[pairs]
            updates[pairs] += n
            # n samples at once: the step of a running mean that has seen `before` of them.
            step = n * alpha / (1.0 + alpha * (before + n - 1.0))
            flat[pairs] += step * (np.bincount(inverse, weights=target) / n - flat[pairs])
            self.num_timesteps += B
            ret += reward
            age += 1
            done = np.flatnonzero(terminated | (age >= limit))
            if len(done):
                self.num_episodes += len(done)
                self.episode_returns.extend(ret[done].tolist())
                del self.episode_returns[:-MAX_EPISODE_RETURNS]
                s2[done] = env.reset_batch(len(done), rng) - start
                age[done], ret[done] = 0, 0.0
            s = s2
            if bar is not None:
                bar.update(B)
            if callback is not None and not _call(callback, self, locals(), globals()):
                break
        if bar is not None:
            bar.close()
        return self


def _spaces(env):
    from gymnasium import spaces
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, spaces.Discrete) or not isinstance(act_space, spaces.Discrete):
        raise TypeError('QLearning needs Discrete observation and action spaces, got '
                        f'{obs_space} and {act_space}')
    if int(act_space.start) != 0:
        raise TypeError('QLearning needs actions numbered from 0')
    return int(obs_space.n), int(act_space.n), int(obs_space.start)


def _call(callback, model, locals_, globals_) -> bool:
    if hasattr(callback, 'on_step'):
        callback.model = model
        if hasattr(callback, 'update_locals'):
            callback.update_locals(locals_)
        else:
            callback.locals = locals_
        result = callback.on_step()
    else:
        result = callback(locals_, globals_)
    return result is None or bool(result)


def _progress(total):
    from tqdm import tqdm
    return tqdm(total=total, unit='step', leave=False)


def tabular_model(env):
    """Deterministic-or-not tabular model of a gymnasium toy-text env (``unwrapped.P``).

    Returns ``(transitions, rewards, terminal)``: (S, A, K) arrays of next states,
    probabilities and rewards packed as ``transitions[..., 0]`` next state and
    ``transitions[..., 1]`` probability, ``rewards`` (S, A, K), ``terminal`` (S, A, K)
    bool, K the most outcomes of any (s, a) (padded with probability 0).
    """
    P = env.unwrapped.P
    n_s, n_a = len(P), len(P[0])
    k = max(len(P[s][a]) for s in P for a in P[s])
    nxt = np.zeros((n_s, n_a, k), dtype=np.int64)
    prob = np.zeros((n_s, n_a, k))
    rew = np.zeros((n_s, n_a, k))
    term = np.zeros((n_s, n_a, k), dtype=bool)
    for s in P:
        for a in P[s]:
            for i, (p, s2, r, done) in enumerate(P[s][a]):
                nxt[s, a, i], prob[s, a, i], rew[s, a, i], term[s, a, i] = s2, p, r, done
    return nxt, prob, rew, term


def toy_text_mdp(env, gamma: float = 0.99):
    """The :class:`~mdp_planner.core.mdp.MDP` of a toy-text env, with one extra absorbing state.

    Terminating transitions go to state ``S`` (value 0), so value iteration on the result
    gives the optimal Q of the episodic task. Returns ``(mdp, n_states)``.
    """
    from scipy import sparse

    from mdp_planner.core.mdp import MDP
    nxt, prob, rew, term = tabular_model(env)
    n_s, n_a, _ = nxt.shape
    target = np.where(term, n_s, nxt)
    P = []
    for a in range(n_a):
        rows = np.repeat(np.arange(n_s), nxt.shape[2])
        cols = target[:, a].ravel()
        p = sparse.csr_matrix((prob[:, a].ravel(), (rows, cols)), shape=(n_s + 1, n_s + 1))
        p = p + sparse.csr_matrix(([1.0], ([n_s], [n_s])), shape=(n_s + 1, n_s + 1))
        P.append(p)
    R = np.zeros((n_s + 1, n_a))
    R[:n_s] = (prob * rew).sum(axis=2)
    return MDP(P, R, gamma), n_s
