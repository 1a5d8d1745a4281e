"""TD3, Twin Delayed DDPG (Fujimoto, van Hoof & Meger, ICML 2018), in the style of CleanRL.

The actor, the twin critics and the agent; :meth:`TD3._train_step` is the whole
algorithm (clipped double Q, target policy smoothing, delayed actor update, soft target
update) and :func:`autograd_update` its gradient step in plain autograd; learn() runs the
same step differentiated by hand (:mod:`.td3_kernel`), from a :mod:`.replay_buffer`.
The interface is stable-baselines3's: ``TD3(env, ...)``, ``learn``, ``predict``, ``save``,
``TD3.load``. Actions are in [-1, 1] inside the agent, scaled to the env's Box when sent.
"""

from __future__ import annotations

import collections
import inspect
import math
import os
import time
from typing import Callable, Optional, Sequence, Union

import gymnasium as gym
import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from mdp_planner.core.policy import ModelLoadError, write_atomically
from mdp_planner.core.replay_buffer import ReplayBuffer
from mdp_planner.core.td3_kernel import FusedUpdate, subnormals_flushed

FORMAT = 'mdp_planner.td3'
FORMAT_VERSION = 1
MAX_LAYER_WIDTH = 65536  # units in one hidden layer of a model file we agree to build
MAX_NETWORK_PARAMETERS = 50_000_000  # of a network built from a model file (200 MB float32)


class NormalActionNoise:
    """Gaussian exploration noise N(``mean``, ``sigma``) in the normalised action space [-1, 1].

    Same constructor as stable-baselines3's; samples come from the agent's seeded generator.
    """

    def __init__(self, mean, sigma):
        self.mean = np.asarray(mean, dtype=np.float32)
        self.sigma = np.asarray(sigma, dtype=np.float32)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One noise vector drawn from ``rng``."""
        return (self.mean + self.sigma * rng.standard_normal(self.sigma.shape)).astype(
            np.float32)

    def __repr__(self):
        return f'NormalActionNoise(mean={self.mean.tolist()}, sigma={self.sigma.tolist()})'


# ---------------------------------------------------------------------- networks
class Dense(nn.Module):
    """Affine layer y = x W + b, initialised exactly like ``nn.Linear``.

    W is stored (in, out), so forward and backward are plain GEMMs (saved models use this
    layout).
    """

    def __init__(self, n_in: int, n_out: int):
        super().__init__()
        ref = nn.Linear(n_in, n_out)
        self.weight = nn.Parameter(ref.weight.detach().t().contiguous())
        self.bias = nn.Parameter(ref.bias.detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self.bias, x, self.weight)


class MLP(nn.Module):
    """Dense layers of ``sizes`` with ReLU between them (no activation after the last)."""

    def __init__(self, sizes: Sequence[int]):
        super().__init__()
        self.layers = nn.ModuleList(Dense(n_in, n_out)
                                    for n_in, n_out in zip(sizes[:-1], sizes[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < last:
                x = torch.relu_(x)  # in place: the matmul's backward needs its inputs only
        return x


class Actor(nn.Module):
    """Deterministic policy mu(s) in [-1, 1]^act_dim (tanh output)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.net = MLP([obs_dim, *hidden, act_dim])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class TwinCritic(nn.Module):
    """The two Q(s, a) networks of TD3 in one module; both see the same (s, a) batch."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.q_nets = nn.ModuleList(MLP([obs_dim + act_dim, *hidden, 1]) for _ in range(2))

    def forward(self, obs: torch.Tensor, act: torch.Tensor):
        """``(Q1, Q2)``, each of shape (B, 1)."""
        x = torch.cat([obs, act], dim=1)
        return self.q_nets[0](x), self.q_nets[1](x)

    def q1(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """The first critic only, shape (B, 1): the one the actor climbs."""
        return self.q_nets[0](torch.cat([obs, act], dim=1))


# ---------------------------------------------------------------------- gradient step
def autograd_update(actor: Actor, critic: TwinCritic, actor_optimizer: torch.optim.Optimizer,
                    critic_optimizer: torch.optim.Optimizer, obs: torch.Tensor,
                    actions: torch.Tensor, target_q: torch.Tensor, update_actor: bool):
    """One TD3 gradient step with torch autograd, the readable specification.

    Critic: an optimiser step on MSE(Q1(s, a), y) + MSE(Q2(s, a), y), ``y = target_q``
    (B, 1). Actor, when ``update_actor``: a step on -Q1(s, mu(s)).mean(). learn() runs
    :class:`~mdp_planner.core.td3_kernel.FusedUpdate`, the same step differentiated by hand.
    """
    with torch.enable_grad():
        q1, q2 = critic(obs, actions)
        critic_loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
        critic_optimizer.zero_grad()
        critic_loss.backward()
        critic_optimizer.step()
        if update_actor:
            actor_loss = -critic.q1(obs, actor(obs)).mean()
            actor_optimizer.zero_grad()
            actor_loss.backward()
            actor_optimizer.step()


# ---------------------------------------------------------------------- agent
def _space_to_dict(space: gym.spaces.Box) -> dict:
    return {'low': torch.as_tensor(space.low).clone(), 'high': torch.as_tensor(space.high).clone(),
            'dtype': str(np.dtype(space.dtype))}


def _space_from_dict(d: dict) -> gym.spaces.Box:
    return gym.spaces.Box(low=d['low'].numpy(), high=d['high'].numpy(), dtype=np.dtype(d['dtype']))


def _check_box(space, what: str) -> gym.spaces.Box:
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise TypeError(f'TD3 needs a 1-D Box {what} space, got {space}')
    return space


class TD3:
    """Twin Delayed DDPG for one gymnasium environment with 1-D Box observations and actions.

    Arguments follow stable-baselines3's TD3 (one env step, one gradient step); the
    comments on the signature name each one in the paper (its value there in brackets).
    ``net_arch`` is a list of hidden sizes for actor and critics, or ``{'pi': [...],
    'qf': [...]}``. ``action_noise`` is a :class:`NormalActionNoise`, a float (sigma of
    zero-mean noise) or None. ``learning_rate`` may be a callable of the remaining progress
    (1 -> 0). Acting and training run on ``device``; ``torch.set_num_threads`` is left to
    the caller. ``flush_denormal`` computes the updates with subnormal floats flushed to
    zero (faster on x86, see :func:`~mdp_planner.core.td3_kernel.subnormals_flushed`);
    False gives IEEE subnormals. ``autograd=True`` runs :func:`autograd_update` instead of
    :class:`~mdp_planner.core.td3_kernel.FusedUpdate` (same step, slower).
    """

    def __init__(self, env: Optional[gym.Env],
                 learning_rate: Union[float, Callable] = 1e-3,  # Adam step size (1e-3)
                 buffer_size: int = 1_000_000,  # replay buffer capacity (1e6)
                 learning_starts: int = 100,  # uniform random steps first (1e3 or 1e4)
                 batch_size: int = 256,  # mini-batch N (100)
                 tau: float = 0.005,  # soft target update rate tau (0.005)
                 gamma: float = 0.99,  # discount gamma (0.99)
                 policy_delay: int = 2,  # d: critic updates per actor update (2)
                 target_policy_noise: float = 0.2,  # smoothing noise sigma~ (0.2)
                 target_noise_clip: float = 0.5,  # smoothing noise clip c (0.5)
                 action_noise: Union[None, float, NormalActionNoise] = None,  # N(0, 0.1)
                 net_arch: Union[Sequence[int], dict] = (400, 300),  # hidden sizes (400, 300)
                 seed: Optional[int] = None, device: str = 'cpu',
                 observation_space: Optional[gym.spaces.Box] = None,
                 action_space: Optional[gym.spaces.Box] = None, flush_denormal: bool = True,
                 autograd: bool = False):
        if env is not None:
            observation_space, action_space = env.observation_space, env.action_space
        if observation_space is None or action_space is None:
            raise ValueError('TD3 needs an env (or observation_space and action_space)')
        self.observation_space = _check_box(observation_space, 'observation')
        self.action_space = _check_box(action_space, 'action')
        self.env = env
        self.learning_rate = learning_rate
        self.buffer_size = int(buffer_size)
        self.learning_starts = int(learning_starts)
        self.batch_size = int(batch_size)
        self.tau = float(tau)
        self.gamma = float(gamma)
        self.policy_delay = int(policy_delay)
        self.target_policy_noise = float(target_policy_noise)
        self.target_noise_clip = float(target_noise_clip)
        if isinstance(action_noise, (int, float)):
            sigma = float(action_noise)
            action_noise = NormalActionNoise(np.zeros(self.act_dim), np.full(self.act_dim, sigma))
        self.action_noise = action_noise
        if isinstance(net_arch, dict):
            self.net_arch = {'pi': list(net_arch['pi']), 'qf': list(net_arch['qf'])}
        else:
            self.net_arch = list(net_arch)
        self.seed = int(seed) if seed is not None else int(np.random.SeedSequence().entropy
                                                           % 2**31)
        self.device = torch.device(device)
        self.flush_denormal = bool(flush_denormal)
        self.autograd = bool(autograd)
        # The hand-written step exists for speed: without autograd's graph and allocations
        # an update takes about 1.15x less CPU time (benchmarks/td3.py --parts update).
        self._update = autograd_update if self.autograd else FusedUpdate()

        self.rng = np.random.default_rng(self.seed)
        self.torch_rng = torch.Generator(device=self.device).manual_seed(self.seed)
        pi_arch = self.net_arch['pi'] if isinstance(self.net_arch, dict) else self.net_arch
        qf_arch = self.net_arch['qf'] if isinstance(self.net_arch, dict) else self.net_arch
        # Seed the weight initialisation without touching the caller's global torch RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.actor = Actor(self.obs_dim, self.act_dim, pi_arch).to(self.device)
            self.critic = TwinCritic(self.obs_dim, self.act_dim, qf_arch).to(self.device)
        self.actor_target = Actor(self.obs_dim, self.act_dim, pi_arch).to(self.device)
        self.critic_target = TwinCritic(self.obs_dim, self.act_dim, qf_arch).to(self.device)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        for p in (*self.actor_target.parameters(), *self.critic_target.parameters()):
            p.requires_grad_(False)
        # The optimisers are made when first needed (learn, save, a checkpoint's state):
        # the first torch.optim.Adam imports torch._dynamo, about 2 s of CPU, which a model
        # loaded only to act (controller_node) must not wait for.
        self._optimizers = None
        self._optimizer_lr = self._current_lr(1.0)
        self._online = [*self.actor.parameters(), *self.critic.parameters()]
        self._target = [*self.actor_target.parameters(), *self.critic_target.parameters()]
        self._replay_buffer: Optional[ReplayBuffer] = None  # allocated when first needed
        self._low = self.action_space.low.astype(np.float32)
        self._high = self.action_space.high.astype(np.float32)

        self.num_timesteps = 0
        self.n_updates = 0
        self.n_episodes = 0
        #: (return, length, is_success or None) of the last 100 episodes.
        self.ep_info_buffer = collections.deque(maxlen=100)
        self._last_obs = None
        self._ep_return = 0.0
        self._ep_length = 0
        self._total = 0
        self._pending_reset_seed = self.seed

    # ------------------------------------------------------------------ helpers
    def _make_optimizers(self):
        if self._optimizers is None:
            fused = self.device.type in ('cpu', 'cuda')
            lr = self._optimizer_lr
            self._optimizers = (
                torch.optim.Adam(self.actor.parameters(), lr=lr, fused=fused),
                torch.optim.Adam(self.critic.parameters(), lr=lr, fused=fused))
        return self._optimizers

    @property
    def actor_optimizer(self) -> torch.optim.Optimizer:
        """Adam on the actor, made on first use (acting needs none)."""
        return self._make_optimizers()[0]

    @property
    def critic_optimizer(self) -> torch.optim.Optimizer:
        """Adam on the twin critic, made on first use."""
        return self._make_optimizers()[1]

    @property
    def replay_buffer(self) -> ReplayBuffer:
        """The replay buffer, allocated on first use (a model loaded to act needs none)."""
        if self._replay_buffer is None:
            self._replay_buffer = ReplayBuffer(self.buffer_size, self.obs_dim, self.act_dim)
        return self._replay_buffer

    @property
    def obs_dim(self) -> int:
        return int(self.observation_space.shape[0])

    @property
    def act_dim(self) -> int:
        return int(self.action_space.shape[0])

    def _current_lr(self, progress_remaining: float) -> float:
        if callable(self.learning_rate):
            return float(self.learning_rate(progress_remaining))
        return float(self.learning_rate)

    def scale_action(self, action: np.ndarray) -> np.ndarray:
        """Map an action in [-1, 1] to the env's Box [low, high]."""
        return self._low + 0.5 * (action + 1.0) * (self._high - self._low)

    def unscale_action(self, action: np.ndarray) -> np.ndarray:
        """Map an env action in [low, high] back to [-1, 1]."""
        return 2.0 * (action - self._low) / (self._high - self._low) - 1.0

    def set_env(self, env: gym.Env):
        """Train on ``env`` from now on (same spaces); the next :meth:`learn` resets it."""
        if env.observation_space.shape != self.observation_space.shape or \
                env.action_space.shape != self.action_space.shape:
            raise ValueError('set_env: the new env has different observation/action shapes')
        self.env = env
        self._last_obs = None

    # ------------------------------------------------------------------ acting
    def predict(self, obs, deterministic: bool = True):
        """``(action, None)``: the policy's action for ``obs`` (one or a batch) in env units.

        ``deterministic=False`` adds the exploration noise. Runs without autograd.
        """
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1
        with torch.no_grad():
            a = self.actor(torch.as_tensor(obs.reshape(-1, self.obs_dim), device=self.device))
            a = a.cpu().numpy()
        if not deterministic and self.action_noise is not None:
            a = np.clip(a + np.stack([self.action_noise.sample(self.rng) for _ in a]), -1, 1)
        a = self.scale_action(a)
        return (a[0] if single else a), None

    def _explore(self, obs: np.ndarray) -> np.ndarray:
        """Action in [-1, 1]: uniform before ``learning_starts``, else actor plus noise."""
        if self.num_timesteps < self.learning_starts:
            return self.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)
        with torch.no_grad():
            a = self.actor(torch.as_tensor(obs, device=self.device).unsqueeze(0))[0]
            a = a.cpu().numpy()
        if self.action_noise is not None:
            a = np.clip(a + self.action_noise.sample(self.rng), -1.0, 1.0)
        return a

    # ------------------------------------------------------------------ learning
    def target_actions(self, next_obs: torch.Tensor) -> torch.Tensor:
        """Target policy smoothing: mu'(s') plus clipped Gaussian noise, clipped to [-1, 1]."""
        noise = torch.randn((next_obs.shape[0], self.act_dim), generator=self.torch_rng,
                            device=self.device)
        clip = self.target_noise_clip
        noise = noise.mul_(self.target_policy_noise).clamp_(-clip, clip)
        return (self.actor_target(next_obs) + noise).clamp_(-1.0, 1.0)

    def target_q(self, rew: torch.Tensor, next_obs: torch.Tensor,
                 term: torch.Tensor) -> torch.Tensor:
        """Clipped double-Q target r + gamma (1 - terminated) min(Q1', Q2')(s', a~'), (B, 1)."""
        with torch.no_grad():
            next_q1, next_q2 = self.critic_target(next_obs, self.target_actions(next_obs))
            return rew + self.gamma * (1.0 - term) * torch.minimum(next_q1, next_q2)

    def _train_step(self):
        """One TD3 update from a replay batch: Algorithm 1 of the paper, inner loop."""
        obs, act, rew, next_obs, term = self.replay_buffer.sample(self.batch_size, self.rng)
        if self.device.type != 'cpu':
            obs, act, rew, next_obs, term = (t.to(self.device, non_blocking=True)
                                             for t in (obs, act, rew, next_obs, term))
        with subnormals_flushed(self.flush_denormal):
            # Clipped double Q with target policy smoothing:
            # y = r + gamma (1 - terminated) min(Q1', Q2')(s', mu'(s') + clip(eps, -c, c)).
            target_q = self.target_q(rew, next_obs, term)
            # Delayed policy update: the actor and the targets move once per policy_delay
            # critic updates.
            self.n_updates += 1
            update_actor = self.n_updates % self.policy_delay == 0
            # Critic loss MSE(Q1, y) + MSE(Q2, y); actor loss -Q1(s, mu(s)).mean().
            self._update(self.actor, self.critic, self.actor_optimizer, self.critic_optimizer,
                         obs, act, target_q, update_actor)
            if update_actor:
                # Soft target update: target <- (1 - tau) target + tau online, one call.
                with torch.no_grad():
                    torch._foreach_lerp_(self._target, self._online, self.tau)

    def learn(self, total_timesteps: int, callback: Optional[Callable] = None,
              progress_bar: bool = True, reset_num_timesteps: bool = True,
              checkpoint_path: Optional[str] = None, checkpoint_freq: int = 0,
              checkpoint_replay_buffer: bool = True):
        """Train until ``num_timesteps`` reaches ``total_timesteps`` (env steps).

        With ``reset_num_timesteps=False`` (a resumed run or a curriculum stage) the count
        continues and ``total_timesteps`` is the absolute target. ``callback(model)`` is
        called after every env step; returning False stops training. Every
        ``checkpoint_freq`` steps the model, optimisers, RNG states and (unless
        ``checkpoint_replay_buffer`` is False) the replay buffer go to ``checkpoint_path``;
        ``TD3.load(checkpoint_path, env)`` and ``learn(..., reset_num_timesteps=False)``
        resume from it. Returns self.
        """
        if self.env is None:
            raise ValueError('learn() needs an env: pass one to TD3(...) or set_env()')
        if reset_num_timesteps and self.num_timesteps:
            self.num_timesteps = 0
            self._last_obs = None
        self._total = int(total_timesteps)
        bar = None
        if progress_bar:
            from tqdm import tqdm
            bar = tqdm(total=self._total, initial=self.num_timesteps, unit='step',
                       mininterval=1.0, dynamic_ncols=True)
        if self._last_obs is None:
            self._last_obs, _ = self.env.reset(seed=self._pending_reset_seed)
            self._pending_reset_seed = None
            self._ep_return, self._ep_length = 0.0, 0
        env, buf, obs = self.env, self.replay_buffer, np.asarray(self._last_obs, np.float32)
        since_bar, since_lr = 0, 0
        try:
            while self.num_timesteps < self._total:
                action = self._explore(obs)
                next_obs, reward, terminated, truncated, info = env.step(self.scale_action(action))
                next_obs = np.asarray(next_obs, dtype=np.float32)
                buf.add(obs, next_obs, action, reward, terminated)
                self.num_timesteps += 1
                self._ep_return += float(reward)
                self._ep_length += 1
                if terminated or truncated:
                    self.ep_info_buffer.append(
                        (self._ep_return, self._ep_length, info.get('is_success')))
                    self.n_episodes += 1
                    self._ep_return, self._ep_length = 0.0, 0
                    next_obs, _ = env.reset()
                    next_obs = np.asarray(next_obs, dtype=np.float32)
                    if bar is not None:
                        bar.set_postfix(mean_return=f'{self.mean_return():.1f}',
                                        episodes=self.n_episodes, refresh=False)
                obs = next_obs
                self._last_obs = obs
                if self.num_timesteps > self.learning_starts:
                    if callable(self.learning_rate):
                        since_lr += 1
                        if since_lr >= 100:
                            since_lr = 0
                            self._set_lr(self._current_lr(
                                1.0 - self.num_timesteps / max(self._total, 1)))
                    self._train_step()
                if bar is not None:
                    since_bar += 1
                    if since_bar >= 200:
                        bar.update(since_bar)
                        since_bar = 0
                if checkpoint_path and checkpoint_freq and \
                        self.num_timesteps % checkpoint_freq == 0:
                    self.save(checkpoint_path, replay_buffer=checkpoint_replay_buffer)
                if callback is not None and callback(self) is False:
                    break
        finally:
            if bar is not None:
                bar.update(since_bar)
                bar.close()
        return self

    def _set_lr(self, lr: float):
        self._optimizer_lr = lr
        if self._optimizers is None:
            return  # made with this rate when first needed
        for opt in self._optimizers:
            for group in opt.param_groups:
                group['lr'] = lr

    def mean_return(self) -> float:
        """Mean return of the last (up to) 100 training episodes; NaN before the first."""
        if not self.ep_info_buffer:
            return math.nan
        return float(np.mean([r for r, _, _ in self.ep_info_buffer]))

    # ------------------------------------------------------------------ persistence
    def hyperparameters(self) -> dict:
        """The constructor arguments (without env) as plain Python values."""
        noise = None
        if self.action_noise is not None:
            noise = {'mean': self.action_noise.mean.tolist(),
                     'sigma': self.action_noise.sigma.tolist()}
        lr = self.learning_rate if not callable(self.learning_rate) else self._current_lr(1.0)
        return {'learning_rate': float(lr), 'buffer_size': self.buffer_size,
                'learning_starts': self.learning_starts, 'batch_size': self.batch_size,
                'tau': self.tau, 'gamma': self.gamma, 'policy_delay': self.policy_delay,
                'target_policy_noise': self.target_policy_noise,
                'target_noise_clip': self.target_noise_clip, 'action_noise': noise,
                'net_arch': self.net_arch, 'seed': self.seed}

    def save(self, path: str, replay_buffer: bool = False, training_state: bool = True,
             metadata: Optional[dict] = None):
        """Write the model to ``path`` atomically (temporary file in the same folder, rename).

        Always: weights of the actor, hyperparameters, observation and action spaces,
        ``metadata`` (free-form dict of plain values). With ``training_state`` also the
        critics, targets, optimisers, counters and RNG states (needed to keep training);
        with ``replay_buffer`` also the stored transitions (a checkpoint to resume from).
        """
        state = {'format': FORMAT, 'version': FORMAT_VERSION,
                 'hyperparameters': self.hyperparameters(),
                 'observation_space': _space_to_dict(self.observation_space),
                 'action_space': _space_to_dict(self.action_space),
                 'actor': self.actor.state_dict(), 'metadata': dict(metadata or {}),
                 'num_timesteps': self.num_timesteps}
        if training_state:
            state.update({
                'critic': self.critic.state_dict(),
                'actor_target': self.actor_target.state_dict(),
                'critic_target': self.critic_target.state_dict(),
                'actor_optimizer': self.actor_optimizer.state_dict(),
                'critic_optimizer': self.critic_optimizer.state_dict(),
                'n_updates': self.n_updates, 'n_episodes': self.n_episodes,
                'ep_info_buffer': list(self.ep_info_buffer),
                'rng': self.rng.bit_generator.state,
                'torch_rng': self.torch_rng.get_state(),
            })
        if replay_buffer:
            state['replay_buffer'] = self.replay_buffer.state_dict()
        write_atomically(path, lambda f: torch.save(state, f))

    @classmethod
    def load(cls, path: str, env: Optional[gym.Env] = None, device: str = 'cpu',
             replay_buffer: bool = True) -> 'TD3':
        """Load a model written by :meth:`save`; raises :class:`ModelLoadError` if it can't.

        With ``env`` (matching spaces) the model can keep training; the replay buffer is
        restored when the file has one and ``replay_buffer`` is True.
        """
        state = read_model_file(path)
        # A well-formed torch file can still hold anything: every failure below is the
        # file's, and reported as such (a node falls back on ModelLoadError alone).
        try:
            hp = dict(state['hyperparameters'])
            noise = hp.pop('action_noise')
            if noise is not None:
                noise = NormalActionNoise(noise['mean'], noise['sigma'])
            obs_space = _space_from_dict(state['observation_space'])
            act_space = _space_from_dict(state['action_space'])
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            raise ModelLoadError(f'{path}: malformed hyperparameters or spaces '
                                 f'({type(exc).__name__}: {exc})') from exc
        if env is not None and (env.observation_space.shape != obs_space.shape
                                or env.action_space.shape != act_space.shape):
            raise ModelLoadError(f'{path}: the model was trained for observations '
                                 f'{obs_space.shape} and actions {act_space.shape}, the env '
                                 f'has {env.observation_space.shape} and '
                                 f'{env.action_space.shape}')
        default_arch = inspect.signature(cls).parameters['net_arch'].default
        _check_architecture(path, hp.get('net_arch', default_arch), state['actor'], obs_space,
                            act_space)
        try:
            model = cls(env, action_noise=noise, device=device, observation_space=obs_space,
                        action_space=act_space, **hp)
            model.actor.load_state_dict(state['actor'])
            model.actor_target.load_state_dict(state.get('actor_target', state['actor']))
            if 'critic' in state:
                model.critic.load_state_dict(state['critic'])
                model.critic_target.load_state_dict(state['critic_target'])
                model.actor_optimizer.load_state_dict(state['actor_optimizer'])
                model.critic_optimizer.load_state_dict(state['critic_optimizer'])
                model.n_updates = int(state['n_updates'])
                model.n_episodes = int(state['n_episodes'])
                model.ep_info_buffer.extend(tuple(e) for e in state['ep_info_buffer'])
                model.rng.bit_generator.state = state['rng']
                model.torch_rng.set_state(state['torch_rng'])
            if 'replay_buffer' in state and replay_buffer and env is not None:
                model.replay_buffer.load_state_dict(state['replay_buffer'])
            model.num_timesteps = int(state['num_timesteps'])
            model.metadata = dict(state.get('metadata', {}))
            if not all(torch.isfinite(p).all() for p in model.actor.parameters()):
                raise ValueError('the actor has non-finite weights')
        except ModelLoadError:
            raise
        except (RuntimeError, KeyError, ValueError, TypeError, AttributeError, IndexError,
                OverflowError) as exc:
            raise ModelLoadError(f'{path}: the model file is malformed or does not match its '
                                 f'own hyperparameters ({type(exc).__name__}: {exc})') from exc
        # A resumed run starts a fresh episode, seeded from where it stopped.
        model._pending_reset_seed = model.seed + model.num_timesteps
        return model


def _check_architecture(path: str, net_arch, actor_state, obs_space, act_space):
    """Raise ModelLoadError unless ``net_arch`` builds networks of a sane, stored size.

    Checked before anything is allocated: a crafted file may ask for layers of 10**7
    units. The actor must have exactly the parameters stored in the file; the critic
    (which an acting model also builds) at most MAX_NETWORK_PARAMETERS.
    """
    def sizes(arch, what):
        arch = list(arch)
        if not all(isinstance(n, int) and not isinstance(n, bool) and 0 < n <= MAX_LAYER_WIDTH
                   for n in arch):
            raise ModelLoadError(f'{path}: {what} layer sizes must be integers in '
                                 f'1..{MAX_LAYER_WIDTH}, got {arch!r:.100}')
        return arch

    def n_params(layers):
        return sum((a + 1) * b for a, b in zip(layers[:-1], layers[1:]))

    try:
        pi, qf = ((net_arch['pi'], net_arch['qf']) if isinstance(net_arch, dict)
                  else (net_arch, net_arch))
        pi, qf = sizes(pi, 'actor'), sizes(qf, 'critic')
        stored = sum(int(t.numel()) for t in actor_state.values())
        obs_dim, act_dim = int(obs_space.shape[0]), int(act_space.shape[0])
    except (KeyError, TypeError, AttributeError, IndexError) as exc:
        raise ModelLoadError(f'{path}: malformed net_arch, actor weights or spaces '
                             f'({type(exc).__name__}: {exc})') from exc
    actor = n_params([obs_dim, *pi, act_dim])
    critic = 2 * n_params([obs_dim + act_dim, *qf, 1])
    if actor != stored:
        raise ModelLoadError(f'{path}: net_arch {pi} makes an actor of {actor} parameters, '
                             f'the file stores {stored}')
    if critic > MAX_NETWORK_PARAMETERS:
        raise ModelLoadError(f'{path}: net_arch {qf} makes a critic of {critic} parameters, '
                             f'more than {MAX_NETWORK_PARAMETERS}')


def read_model_file(path: str) -> dict:
    """The raw dict of a file written by :meth:`TD3.save`; :class:`ModelLoadError` otherwise."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ModelLoadError(f'model file {path!r} does not exist')
    try:
        state = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as exc:  # truncated zip, not a torch file, pickled code, ...
        raise ModelLoadError(f'model file {path!r} is corrupt or not a torch file: '
                             f'{type(exc).__name__}: {exc}') from exc
    if not isinstance(state, dict) or state.get('format') != FORMAT:
        raise ModelLoadError(f'model file {path!r} is not an {FORMAT} model')
    if state.get('version') != FORMAT_VERSION:
        raise ModelLoadError(f"model file {path!r} has format version {state.get('version')},"
                             f' this code reads version {FORMAT_VERSION}')
    missing = {'hyperparameters', 'observation_space', 'action_space', 'actor',
               'num_timesteps'} - set(state)
    if missing:
        raise ModelLoadError(f'model file {path!r} lacks {sorted(missing)}')
    return state


def evaluate_policy(model, env: gym.Env, n_eval_episodes: int = 10, seed: int = 0,
                    deterministic: bool = True) -> dict:
    """Run ``n_eval_episodes`` episodes, episode i reset with seed ``seed + i``.

    Returns mean/std return, mean length, success rate (from ``info['is_success']``, NaN
    when the env does not report it) and the per-episode lists.
    """
    returns, lengths, successes = [], [], []
    t0 = time.perf_counter()
    for i in range(n_eval_episodes):
        obs, _ = env.reset(seed=seed + i)
        done, ret, n, info = False, 0.0, 0, {}
        while not done:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, info = env.step(action)
            ret += float(reward)
            n += 1
            done = terminated or truncated
        returns.append(ret)
        lengths.append(n)
        successes.append(info.get('is_success'))
    known = [bool(s) for s in successes if s is not None]
    return {'mean_return': float(np.mean(returns)), 'std_return': float(np.std(returns)),
            'mean_length': float(np.mean(lengths)),
            'success_rate': float(np.mean(known)) if known else math.nan,
            'returns': returns, 'lengths': lengths, 'successes': successes,
            'wall_s': time.perf_counter() - t0}
