"""TD3: Pendulum learning, the three tricks, fused step vs autograd, persistence, shipped model."""

import copy
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from mdp_planner.core.replay_buffer import ReplayBuffer
from mdp_planner.core.td3 import (TD3, ModelLoadError, NormalActionNoise, autograd_update,
                                  evaluate_policy)
from mdp_planner.core.td3_kernel import FusedUpdate

MODEL = Path(__file__).resolve().parents[1] / 'mdp_planner' / 'models' / \
    'local_controller_td3.pt'


@pytest.fixture(autouse=True)
def one_thread():
    """CI has 2 cores shared by the whole suite; keep torch to one."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def tiny(env=None, **kw):
    """A small TD3 on Pendulum (3-D observation, 1-D action in [-2, 2])."""
    env = env or gym.make('Pendulum-v1')
    args = dict(learning_rate=1e-3, buffer_size=2000, learning_starts=50, batch_size=32,
                net_arch=[16, 16], seed=3)
    args.update(kw)
    return TD3(env, **args)


def fill(model, n=64):
    """Put ``n`` random transitions into the buffer."""
    rng = np.random.default_rng(0)
    for _ in range(n):
        obs, next_obs = rng.normal(size=(2, model.obs_dim))
        model.replay_buffer.add(obs, next_obs, rng.uniform(-1, 1, model.act_dim), rng.normal(),
                                rng.random() < 0.1)


def flat(module):
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()]).clone()


# ---------------------------------------------------------------------- learning
class RandomPolicy:
    """Uniform random actions, with the predict() of a model."""

    def __init__(self, space):
        self.space = space

    def predict(self, obs, deterministic=True):
        return self.space.sample(), None


def test_learns_pendulum():
    """A short seeded run gets far above the random policy's return (about -1200).

    Seeds 0-3 give -340 to -420 after 6000 steps; 8000 steps reach about -180.
    """
    env = gym.make('Pendulum-v1')
    model = TD3(env, learning_rate=1e-3, buffer_size=20_000, learning_starts=1000,
                batch_size=128, gamma=0.98, action_noise=0.1, net_arch=[64, 64], seed=0)
    random_env = gym.make('Pendulum-v1')
    random_env.action_space.seed(0)
    random_return = evaluate_policy(RandomPolicy(random_env.action_space), random_env, 5,
                                    seed=100)['mean_return']
    model.learn(6000, progress_bar=False)
    trained = evaluate_policy(model, gym.make('Pendulum-v1'), 10, seed=100)['mean_return']
    assert random_return < -900
    assert trained > -700, f'trained {trained:.0f} vs random {random_return:.0f}'


def test_same_seed_same_learning_curve():
    runs = []
    for _ in range(2):
        model = tiny(action_noise=0.1)
        model.learn(400, progress_bar=False)
        runs.append((flat(model.actor), flat(model.critic), list(model.ep_info_buffer)))
    assert torch.equal(runs[0][0], runs[1][0])
    assert torch.equal(runs[0][1], runs[1][1])
    assert runs[0][2] == runs[1][2]
    other = tiny(action_noise=0.1, seed=4)
    other.learn(400, progress_bar=False)
    assert not torch.equal(flat(other.actor), runs[0][0])


# ---------------------------------------------------------------------- the three tricks
class ConstCritic(torch.nn.Module):
    """A stand-in target critic: Q1 = a, Q2 = b for every input."""

    def __init__(self, a, b):
        super().__init__()
        self.a, self.b = a, b

    def forward(self, obs, act):
        n = obs.shape[0]
        return torch.full((n, 1), self.a), torch.full((n, 1), self.b)


def test_twin_critic_target_takes_the_minimum():
    model = tiny(gamma=0.9)
    rew = torch.tensor([[1.0], [2.0], [0.5]])
    term = torch.tensor([[0.0], [0.0], [1.0]])
    nobs = torch.zeros(3, model.obs_dim)
    for a, b in ((3.0, 5.0), (5.0, 3.0), (-1.0, 2.0)):
        model.critic_target = ConstCritic(a, b)
        target = model.target_q(rew, nobs, term)
        expected = rew + 0.9 * (1.0 - term) * min(a, b)
        assert torch.allclose(target, expected)
    # Terminated transitions do not bootstrap; truncated ones are stored as not terminated.
    assert target[2, 0].item() == pytest.approx(0.5)


def test_twin_critic_has_two_independent_networks():
    model = tiny()
    obs, act = torch.randn(8, model.obs_dim), torch.rand(8, model.act_dim) * 2 - 1
    q1, q2 = model.critic(obs, act)
    assert q1.shape == q2.shape == (8, 1)
    assert not torch.allclose(q1, q2)
    assert torch.allclose(model.critic.q1(obs, act), q1)


def test_target_policy_smoothing_is_clipped_noise():
    model = tiny(target_policy_noise=10.0, target_noise_clip=0.3)
    nobs = torch.randn(4000, model.obs_dim)
    with torch.no_grad():
        mu = model.actor_target(nobs)
        noisy = model.target_actions(nobs)
    diff = noisy - mu
    inside = (noisy > -1.0 + 1e-6) & (noisy < 1.0 - 1e-6)
    # sigma 10 >> clip: the noise sits at +-clip (P(|N(0, 10)| < 0.3) is 2.4 %) except
    # where [-1, 1] cuts it.
    assert diff.abs().max().item() <= 0.3 + 1e-6
    at_clip = (diff[inside].abs() - 0.3).abs() < 1e-5
    assert 0.93 < at_clip.float().mean().item() < 0.995
    assert (noisy >= -1.0).all() and (noisy <= 1.0).all()
    assert (diff[inside] > 0).any() and (diff[inside] < 0).any()
    smooth = tiny(target_policy_noise=0.0)
    with torch.no_grad():
        assert torch.allclose(smooth.target_actions(nobs), smooth.actor_target(nobs))


def test_policy_delay_and_polyak_update():
    model = tiny(policy_delay=3, tau=0.25)
    fill(model)
    actor, critic = flat(model.actor), flat(model.critic)
    actor_t, critic_t = flat(model.actor_target), flat(model.critic_target)
    for step in range(1, 7):
        model._train_step()
        new_actor, new_critic = flat(model.actor), flat(model.critic)
        assert not torch.equal(new_critic, critic), 'the critics learn every step'
        if step % 3:
            assert torch.equal(new_actor, actor), f'actor moved at update {step}'
            assert torch.equal(flat(model.actor_target), actor_t)
            assert torch.equal(flat(model.critic_target), critic_t)
        else:
            assert not torch.equal(new_actor, actor)
            # Polyak: target <- (1 - tau) target + tau online, after the updates.
            assert torch.allclose(flat(model.actor_target), 0.75 * actor_t + 0.25 * new_actor,
                                  atol=1e-6)
            assert torch.allclose(flat(model.critic_target),
                                  0.75 * critic_t + 0.25 * new_critic, atol=1e-6)
            actor_t, critic_t = flat(model.actor_target), flat(model.critic_target)
        actor, critic = new_actor, new_critic


def batch_and_target(model, seed=1):
    """A replay batch and its TD3 target: the arguments of one gradient step."""
    obs, act, rew, nobs, term = model.replay_buffer.sample(32, np.random.default_rng(seed))
    return obs, act, model.target_q(rew, nobs, term)


def nets_and_optimizers(model):
    return model.actor, model.critic, model.actor_optimizer, model.critic_optimizer


def test_fused_update_matches_autograd():
    """The hand-written step leaves the parameters and gradients autograd's step leaves.

    Same start, same batches, 7 steps of each, the actor step every second one. The
    gradients are compared as well, because Adam's step does not see a gradient's scale.
    """
    fast, spec = tiny(), tiny()
    fill(fast)
    start = {'actor': flat(fast.actor), 'critic': flat(fast.critic)}
    assert torch.equal(start['actor'], flat(spec.actor))
    assert torch.equal(start['critic'], flat(spec.critic))
    kernel = FusedUpdate()
    for step in range(7):
        obs, act, target = batch_and_target(fast, seed=step)
        kernel(*nets_and_optimizers(fast), obs, act, target, step % 2 == 1)
        autograd_update(*nets_and_optimizers(spec), obs, act, target, step % 2 == 1)
    # The last step was the critic's alone: its gradients are the critic loss's only.
    for net in ('actor', 'critic'):
        got, want = flat(getattr(fast, net)), flat(getattr(spec, net))
        assert not torch.equal(got, start[net]), f'{net} did not learn'
        assert torch.allclose(got, want, rtol=1e-5, atol=1e-6), \
            f'{net}: max difference {(got - want).abs().max().item():.3g}'
        for p, q in zip(getattr(fast, net).parameters(), getattr(spec, net).parameters()):
            assert torch.allclose(p.grad, q.grad, rtol=1e-5, atol=1e-7), net


def test_agent_learns_alike_with_either_step():
    """``TD3(autograd=True)`` runs the same algorithm: same networks and targets after 6."""
    fast, spec = tiny(policy_delay=2), tiny(policy_delay=2, autograd=True)
    start = flat(fast.actor_target)
    for model in (fast, spec):
        fill(model)
        for _ in range(6):
            model._train_step()
    for net in ('actor', 'critic', 'actor_target', 'critic_target'):
        assert torch.allclose(flat(getattr(fast, net)), flat(getattr(spec, net)),
                              rtol=1e-5, atol=1e-6), net
    assert not torch.equal(flat(fast.actor_target), start), 'the targets did not move'


def test_actor_step_leaves_critic_gradients_alone():
    """The fused actor step flows through Q1 to the action only, not into the critic.

    After a step with the actor update, the critics' gradients are those of the critic
    loss alone; autograd's actor backward would have added its own.
    """
    model = tiny(policy_delay=1)
    fill(model)
    obs, act, target = batch_and_target(model)
    reference = copy.deepcopy(model.critic)
    q1, q2 = reference(obs, act)
    ((q1 - target).square().mean() + (q2 - target).square().mean()).backward()
    FusedUpdate()(*nets_and_optimizers(model), obs, act, target, update_actor=True)
    for got, want in zip(model.critic.parameters(), reference.parameters()):
        assert torch.allclose(got.grad, want.grad, rtol=1e-5, atol=1e-7)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.actor.parameters())


def test_update_restores_the_subnormal_mode():
    """flush_denormal applies inside the update only; the thread's mode is as it was."""
    model = tiny()
    fill(model)
    model._train_step()
    assert torch.tensor(1e-39).item() != 0.0
    plain = tiny(flush_denormal=False)
    fill(plain)
    plain._train_step()
    assert torch.allclose(flat(plain.critic), flat(model.critic))


def test_replay_buffer_ring_and_sample():
    buf = ReplayBuffer(5, 2, 1)
    for i in range(7):
        buf.add([i, i], [i + 1, i + 1], [0.5], float(i), i == 6)
    assert len(buf) == 5 and buf.pos == 2
    assert sorted(buf.rewards[:, 0].tolist()) == [2, 3, 4, 5, 6]
    obs, act, rew, nobs, term = buf.sample(64, np.random.default_rng(0))
    assert obs.shape == (64, 2) and rew.shape == (64, 1) and term.shape == (64, 1)
    assert torch.equal(nobs, obs + 1)
    assert set(rew[:, 0].tolist()) <= {2.0, 3.0, 4.0, 5.0, 6.0}
    assert torch.equal(term[:, 0] == 1.0, rew[:, 0] == 6.0)


def test_actions_scaled_to_the_env_bounds():
    model = tiny()
    obs = np.zeros((50, 3), np.float32)
    obs[:, 0] = np.linspace(-5, 5, 50)
    action, _ = model.predict(obs)
    assert action.shape == (50, 1)
    assert np.all(np.abs(action) <= 2.0)
    assert np.allclose(model.unscale_action(model.scale_action(np.array([0.3]))), 0.3)
    noise = NormalActionNoise([0.0], [0.5])
    assert noise.sample(np.random.default_rng(1)).shape == (1,)


# ---------------------------------------------------------------------- persistence
def test_save_load_gives_identical_actions(tmp_path):
    model = tiny(action_noise=0.2)
    model.learn(300, progress_bar=False)
    obs = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    path = tmp_path / 'm.pt'
    model.save(str(path), metadata={'note': 'x'})
    assert sorted(p.name for p in tmp_path.iterdir()) == ['m.pt'], 'no temporary left behind'
    loaded = TD3.load(str(path))
    assert np.array_equal(loaded.predict(obs)[0], model.predict(obs)[0])
    assert loaded.hyperparameters() == model.hyperparameters()
    assert loaded.observation_space == model.observation_space
    assert loaded.action_space == model.action_space
    assert loaded.metadata == {'note': 'x'}
    actor_only = tmp_path / 'actor.pt'
    model.save(str(actor_only), training_state=False)
    assert actor_only.stat().st_size < path.stat().st_size
    assert np.array_equal(TD3.load(str(actor_only)).predict(obs)[0], model.predict(obs)[0])


def test_loading_a_model_to_act_builds_no_optimiser():
    """controller_node's load: no Adam, so no torch._dynamo import (~2 s of CPU at start-up).

    In the stack benchmark the goal goes out as soon as the planner answers; the robot
    stood still while controller_node was still loading the TD3 model, and that wait
    counted as drive time (benchmarks/td3_replay.py drives the same plans without ROS).
    A fresh interpreter, since another test may have imported torch._dynamo already.
    """
    import subprocess
    import sys
    code = ('import sys, numpy as np\n'
            'from mdp_planner.core.td3 import TD3\n'
            f'm = TD3.load({str(MODEL)!r})\n'
            'm.predict(np.zeros(m.obs_dim, np.float32))\n'
            'print(m._optimizers is None, "torch._dynamo" in sys.modules)\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ['True', 'False']


def test_optimisers_made_on_first_use_take_the_current_rate(tmp_path):
    model = tiny(learning_rate=lambda progress: 1e-3 * progress)
    model._set_lr(2e-4)  # as learn() does before the first update
    assert model._optimizers is None
    assert all(g['lr'] == 2e-4 for opt in (model.actor_optimizer, model.critic_optimizer)
               for g in opt.param_groups)
    model._set_lr(1e-4)
    assert all(g['lr'] == 1e-4 for g in model.critic_optimizer.param_groups)


def test_interrupted_run_resumes_from_checkpoint(tmp_path):
    ckpt = tmp_path / 'ckpt.pt'
    model = tiny(action_noise=0.1)
    # Stop at step 250 as a crash would; the last checkpoint is from step 200.
    model.learn(500, progress_bar=False, checkpoint_path=str(ckpt), checkpoint_freq=100,
                callback=lambda m: m.num_timesteps < 250)
    assert model.num_timesteps == 250
    resumed = TD3.load(str(ckpt), env=gym.make('Pendulum-v1'))
    assert resumed.num_timesteps == 200
    assert len(resumed.replay_buffer) == 200
    assert resumed.n_updates == 200 - 50
    buf = resumed.replay_buffer
    assert np.array_equal(buf.obs[:200], model.replay_buffer.obs[:200])
    resumed.learn(500, progress_bar=False, reset_num_timesteps=False)
    assert resumed.num_timesteps == 500
    assert len(resumed.replay_buffer) == 500
    without = TD3.load(str(ckpt), env=gym.make('Pendulum-v1'), replay_buffer=False)
    assert len(without.replay_buffer) == 0 and without.num_timesteps == 200


def test_bad_model_files_give_clear_errors(tmp_path):
    with pytest.raises(ModelLoadError, match='does not exist'):
        TD3.load(str(tmp_path / 'missing.pt'))
    garbage = tmp_path / 'garbage.pt'
    garbage.write_bytes(b'not a model at all')
    with pytest.raises(ModelLoadError, match='corrupt'):
        TD3.load(str(garbage))
    good = tmp_path / 'good.pt'
    tiny().save(str(good))
    truncated = tmp_path / 'truncated.pt'
    truncated.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(ModelLoadError, match='corrupt'):
        TD3.load(str(truncated))
    other = tmp_path / 'other.pt'
    torch.save({'weights': torch.zeros(3)}, str(other))
    with pytest.raises(ModelLoadError, match='not an'):
        TD3.load(str(other))
    with pytest.raises(ModelLoadError, match='observations'):
        TD3.load(str(good), env=gym.make('MountainCarContinuous-v0'))


# ---------------------------------------------------------------------- shipped model
def nav_obs(sectors, distance, bearing, v, omega):
    """A LocalNavEnv observation: lidar sectors, target distance and bearing, velocities."""
    return np.array([*sectors, distance, math.cos(bearing), math.sin(bearing), v, omega],
                    np.float32)


def test_shipped_model_gives_the_recorded_actions():
    """The shipped file loads into today's code and acts as it did when it was recorded.

    Recorded before the agent, kernel and replay buffer were split into three modules.
    """
    free = np.ones(24)
    blocked = free.copy()
    blocked[[22, 23, 0, 1, 2]] = 0.1
    mixed = 0.4 + 0.6 * np.abs(np.sin(np.arange(24) / 3.0))
    obs = np.stack([nav_obs(free, 0.8, 0.0, 0.5, 0.0),
                    nav_obs(free, 0.5, math.pi / 2, 0.0, 0.0),
                    nav_obs(blocked, 1.0, 0.0, 0.8, 0.0),
                    nav_obs(mixed, 0.3, -3 * math.pi / 4, 0.2, -0.3),
                    nav_obs(mixed, 0.05, 0.2, 0.6, 0.1)])
    recorded = [[1.0, 0.5654387474060059], [-0.9999966621398926, 0.9999814033508301],
                [0.9618180990219116, -0.030257582664489746], [-1.0, -1.0],
                [1.0, 0.446911096572876]]
    action, _ = TD3.load(str(MODEL)).predict(obs)
    assert np.allclose(action, recorded, rtol=0.0, atol=1e-5), action.tolist()


def test_shipped_model_reaches_targets():
    from mdp_planner.tools.train import OBS_CONFIG, evaluate_navigation, make_env
    assert MODEL.stat().st_size < 2 * 1024 * 1024
    model = TD3.load(str(MODEL))
    assert model.metadata['obs'] == OBS_CONFIG
    for difficulty in ('cluttered', 'doors'):
        env = make_env(difficulty, goal_radius=0.15)
        res = evaluate_navigation(model, env, range(30_000_000, 30_000_004))
        assert res['success_rate'] == 1.0, (difficulty, res)
        assert math.isfinite(res['mean_time_to_target_s'])
