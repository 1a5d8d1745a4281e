"""``train``: teach the TD3 local controller to follow a route on ``LocalNavEnv``.

The controller the stack runs (``controller_node``) gets a route from the planner and
feeds the actor the point one ``lookahead`` ahead of the robot on that route, together
with the lidar sectors and its velocities (:mod:`mdp_planner.core.observation`).
Training reproduces exactly that: :class:`RouteFollowEnv` plans a clearance-aware grid
route from start to target on each episode's scene (:func:`plan_route`), replaces the
observation's target by the lookahead point (tracked by the same
:class:`~mdp_planner.core.pure_pursuit.PathTracker` as the node) and rewards progress
along the route instead of the straight-line progress to the target.

Curriculum: open arena, then clutter, then all layouts including corridors and doors.
A progress bar shows the running mean return; every ``--eval-every`` steps the policy is
evaluated on held-back seeds, logged to CSV, and the best model so far is kept. The final
output is an actor-only model file plus a full checkpoint (to continue training).

    train            # the defaults are the shipped model's settings (about 20 min)
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import gymnasium as gym
import numpy as np
import torch

from mdp_planner import package_paths
from mdp_planner.core.graph import Graph
from mdp_planner.core.local_control import ControlSettings, ScanLayout, policy_target
from mdp_planner.core.observation import ObservationConfig, command_to_action, set_target
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.policy import SUFFIX, ActorPolicy
from mdp_planner.core.pure_pursuit import PathTracker, PurePursuit
from mdp_planner.core.search import dijkstra
from mdp_planner.core.td3 import TD3

DEFAULT_MODEL = package_paths.shipped_model()

#: Observation settings the shipped model is trained with (the contract's defaults);
#: stored in its metadata, so the node builds the same observation.
OBS_CONFIG = ObservationConfig().to_dict()
TRAIN_GOAL_RADIUS = 0.1  # [m] training episodes end this close (the node stops at 0.15)
EVAL_GOAL_RADIUS = 0.15  # [m] = controller_node's default goal_tolerance
MAX_STEPS = 600  # [steps] episode limit, raised per episode for long routes (see below)
ROUTE_MARGIN = 0.2  # [m] routes keep this far from obstacles where they can (the stack's
#                     robot_radius: its planner inflates the map by this much)
ROUTE_CLEARANCE = 0.4  # [m] routes prefer cells at least this far from obstacles
EVAL_SEED = 10_000_000  # train-time evaluation seeds start here (benchmarks use 20_000_000)

#: Curriculum: (fraction of the steps, difficulty of LocalNavEnv).
CURRICULUM = ((0.1, 'empty'), (0.3, 'cluttered'), (0.6, 'mixed'))
#: Difficulties of the train-time evaluation (and of the best-model choice).
EVAL_DIFFICULTIES = ('empty', 'cluttered', 'corridors', 'doors', 'walkers')


def parse_curriculum(text: str):
    """``'empty:0.1,cluttered:0.3,mixed:0.6'`` -> ((0.1, 'empty'), ...); fractions sum to 1."""
    stages = []
    for item in text.split(','):
        name, _, fraction = item.strip().partition(':')
        stages.append((float(fraction or 1.0), name))
    if abs(sum(f for f, _ in stages) - 1.0) > 1e-6 or min(f for f, _ in stages) <= 0.0:
        raise ValueError(f'curriculum fractions must be > 0 and sum to 1, got {text!r}')
    return tuple(stages)


def parse_mix(text: str) -> Optional[dict]:
    """``'walkers:2,doors:1'`` -> {'walkers': 2.0, 'doors': 1.0}; '' -> None (uniform)."""
    if not text:
        return None
    return {k.strip(): float(v) for k, _, v in (i.partition(':') for i in text.split(','))}


# ---------------------------------------------------------------------- routes
def plan_route(grid: OccupancyGrid, start, goal, robot_radius: float = ROUTE_MARGIN,
               prefer_clearance: float = ROUTE_CLEARANCE, weight: float = 3.0,
               allow_unknown: bool = False) -> np.ndarray:
    """Shortest 8-connected grid route (N, 2) [m] from ``start`` to ``goal`` (map frame).

    Only cells whose centre is more than ``robot_radius`` from an obstacle are used; a
    step's cost is its length times ``1 + weight * max(0, 1 - clearance /
    prefer_clearance)``, so the route keeps to the middle of doors and corridors
    (:func:`~mdp_planner.core.search.dijkstra` on the cell graph). The first and last
    points are ``start`` and ``goal``. Raises ValueError when no route exists.
    """
    clearance = grid.clearance(allow_unknown)
    h, w = clearance.shape
    ok = clearance > robot_radius
    cost = 1.0 + weight * np.clip(1.0 - clearance / prefer_clearance, 0.0, 1.0)
    cells = grid.world_to_cell(np.array([start, goal], dtype=np.float64).reshape(2, 2))
    if not grid.in_bounds(cells).all():
        raise ValueError('start or goal is outside the map')
    ok[cells[:, 1], cells[:, 0]] = True
    index = np.arange(h * w).reshape(h, w)
    rows, cols, weights = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, h - dr), slice(max(0, -dc), w - max(0, dc)))
        b = (slice(dr, h), slice(max(0, dc), w - max(0, -dc)))
        both = ok[a] & ok[b]
        rows.append(index[a][both])
        cols.append(index[b][both])
        weights.append(math.hypot(dr, dc) * 0.5 * (cost[a][both] + cost[b][both]))
    edges = np.stack([np.concatenate(rows), np.concatenate(cols)], axis=1)
    graph = Graph.from_edges(h * w, edges, np.concatenate(weights))
    s = int(cells[0, 1] * w + cells[0, 0])
    g = int(cells[1, 1] * w + cells[1, 0])
    route = dijkstra(graph, s, g)
    if not route.found:
        raise ValueError('no route between start and goal')
    chain = route.nodes
    pts = grid.cell_to_world(np.stack([chain % w, chain // w], axis=1))
    pts[0], pts[-1] = start, goal
    return pts


class RouteFollowEnv(gym.Wrapper):
    """``LocalNavEnv`` in which the target the policy sees is a lookahead point on a route.

    Each reset plans a route (:func:`plan_route`) from the start to the episode's target.
    The observation's target entries are those of the point ``lookahead`` [m] ahead of the
    robot's progress on the route, closer near obstacles ahead, as controller_node places it
    (:func:`~mdp_planner.core.local_control.policy_target`; ``max_target_distance`` of the
    env normalises them),
    and the env's straight-line progress reward is replaced by progress along the route.
    The episode limit grows with the route: at least the env's ``max_steps``, and the time
    to drive the route at half the top speed plus 10 s. ``info['route']`` holds the route,
    ``info['time']`` the elapsed time [s].
    """

    def __init__(self, env, lookahead: float = OBS_CONFIG['lookahead']):
        super().__init__(env)
        self.lookahead = float(lookahead)
        lidar = env.unwrapped.lidar
        self._layout = ScanLayout(lidar.angles, lidar.range_min)
        self._target_rule = ControlSettings(lookahead=self.lookahead)
        self._base_max_steps = env.unwrapped.max_steps
        self.tracker: Optional[PathTracker] = None
        self._progress = 0.0
        self._distance = 0.0
        self._steps = 0

    @property
    def nav(self):
        return self.env.unwrapped

    def _pose(self):
        w = self.nav.world
        return (w.x, w.y, w.yaw)

    def _rewrite(self, obs):
        target = policy_target(self.tracker, self._pose(), self.nav._ranges, self._layout,
                               self._target_rule)
        return set_target(obs.copy(), target, self.nav.obs_config)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        nav = self.nav
        try:
            route = plan_route(nav.grid, self._pose()[:2], nav.target, ROUTE_MARGIN,
                               allow_unknown=nav.allow_unknown)
        except ValueError:
            # Too tight for the stack's margin: any way the body fits through.
            route = plan_route(nav.grid, self._pose()[:2], nav.target,
                               nav.robot.radius + 0.5 * nav.grid.resolution,
                               allow_unknown=nav.allow_unknown)
        self.tracker = PathTracker(route)
        # Time for the route at half the top speed, and 10 s more: a long route through
        # two doors must not be cut off by a fixed limit.
        need = 2.0 * self.tracker.length / nav.robot.max_linear + 10.0
        nav.max_steps = max(self._base_max_steps, int(math.ceil(need / nav.control_dt)))
        obs = self._rewrite(obs)
        self._progress = self.tracker.progress
        self._distance = info['distance']
        self._steps = 0
        info = dict(info, route=route, time=0.0)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        obs = self._rewrite(obs)
        cfg = self.nav.reward_config
        progress = self.tracker.progress
        reward += cfg.progress * ((progress - self._progress)
                                  - (self._distance - info['distance']))
        self._progress, self._distance = progress, info['distance']
        info = dict(info, time=self._steps * self.nav.control_dt)
        return obs, float(reward), terminated, truncated, info


def make_env(difficulty: str, goal_radius: float = TRAIN_GOAL_RADIUS,
             max_steps: int = MAX_STEPS, lookahead: float = OBS_CONFIG['lookahead'],
             **kwargs) -> RouteFollowEnv:
    """A :class:`RouteFollowEnv` on a new ``LocalNavEnv`` with the shipped model's settings."""
    from mdp_planner.sim.nav_env import LocalNavEnv
    env = LocalNavEnv(difficulty=difficulty, goal_radius=goal_radius, max_steps=max_steps,
                      n_sectors=OBS_CONFIG['n_sectors'],
                      max_target_distance=OBS_CONFIG['max_target_distance'], **kwargs)
    return RouteFollowEnv(env, lookahead)


# ---------------------------------------------------------------------- controllers
SAFETY_CONE = math.radians(35.0)  # [rad] controller_node's travel cone for its safety stop


class PurePursuitPolicy:
    """Pure pursuit on the episode's route, with the same ``predict`` as a TD3 model.

    With ``safety_distance`` > 0 [m] it stops forward motion (and keeps turning) while a
    lidar reading within 35 deg of the heading is closer, as ``controller_node``'s safety
    stop does: it waits for a walker to pass instead of driving into it.
    """

    def __init__(self, env: RouteFollowEnv, lookahead: float = 0.5, goal_tolerance=0.0,
                 safety_distance: float = 0.0):
        nav = env.nav
        self.env = env
        self.safety_distance = float(safety_distance)
        self._cone = np.abs(np.arctan2(np.sin(nav.lidar.angles),
                                       np.cos(nav.lidar.angles))) <= SAFETY_CONE
        self.pp = PurePursuit(lookahead, nav.robot.max_linear, nav.robot.max_angular,
                              goal_tolerance)
        self._tracker = None

    def predict(self, obs, deterministic: bool = True):
        """The action (in [-1, 1]^2) that commands pure pursuit's (v, omega)."""
        nav = self.env.nav
        if self._tracker is not self.env.tracker:
            self._tracker = self.env.tracker
            self.pp.set_path(self._tracker.points)
        v, omega = self.pp.command(self.env._pose())
        ranges = nav._ranges
        if self.safety_distance > 0.0 and ranges is not None and \
                np.any(ranges[self._cone] < self.safety_distance):
            v = 0.0
        return command_to_action(v, omega, nav.robot.max_linear, nav.robot.max_angular,
                                 nav.allow_reverse), None


def evaluate_navigation(policy, env: RouteFollowEnv, seeds: Sequence[int],
                        progress: bool = False) -> dict:
    """Success rate, collision rate and mean time to target [s] over seeded episodes.

    ``policy.predict(obs)`` is a TD3 model or :class:`PurePursuitPolicy`; a
    :class:`PurePursuitPolicy` must wrap this same ``env``.
    """
    succ, coll, times, returns = [], [], [], []
    it = seeds
    if progress:
        from tqdm import tqdm
        it = tqdm(seeds, leave=False, mininterval=1.0)
    for seed in it:
        obs, info = env.reset(seed=int(seed))
        done, ret = False, 0.0
        while not done:
            action, _ = policy.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            ret += reward
            done = terminated or truncated
        succ.append(bool(info['is_success']))
        coll.append(bool(info['collision']))
        returns.append(ret)
        if info['is_success']:
            times.append(info['time'])
    return {'episodes': len(succ), 'success_rate': float(np.mean(succ)),
            'collision_rate': float(np.mean(coll)),
            'mean_time_to_target_s': float(np.mean(times)) if times else math.nan,
            'mean_return': float(np.mean(returns))}


# ---------------------------------------------------------------------- training
class TrainLog:
    """Callback: CSV rows per evaluation, best-model keeping, learning-curve PNG."""

    FIELDS = ['step', 'stage', 'mean_return_100', 'episodes', 'eval_success',
              'eval_collision', 'eval_time_s', 'eval_return', 'wall_s']

    def __init__(self, args, eval_envs):
        self.args, self.eval_envs = args, eval_envs
        self.csv = Path(args.log_dir) / 'train_log.csv'
        self.best = -math.inf
        self.t0 = time.monotonic()
        self.stage = ''
        self.rows = []
        self.freeze_actor_until = -1  # step at which a fine-tuned actor starts learning
        with open(self.csv, 'w', newline='') as f:
            csv.writer(f).writerow(self.FIELDS)

    def evaluate(self, model) -> dict:
        seeds = range(EVAL_SEED, EVAL_SEED + self.args.eval_episodes)
        res = [evaluate_navigation(model, env, seeds) for env in self.eval_envs.values()]
        out = {k: float(np.nanmean([r[k] for r in res])) for k in res[0]}
        out['per_difficulty'] = dict(zip(self.eval_envs, res))
        return out

    def __call__(self, model):
        if model.num_timesteps == self.freeze_actor_until:
            for group in model.actor_optimizer.param_groups:
                group['lr'] = self.args.actor_lr or self.args.lr
        if model.num_timesteps % self.args.eval_every:
            return True
        ev = self.evaluate(model)
        row = [model.num_timesteps, self.stage, f'{model.mean_return():.2f}', model.n_episodes,
               f"{ev['success_rate']:.3f}", f"{ev['collision_rate']:.3f}",
               f"{ev['mean_time_to_target_s']:.2f}", f"{ev['mean_return']:.2f}",
               f'{time.monotonic() - self.t0:.0f}']
        self.rows.append(row)
        with open(self.csv, 'a', newline='') as f:
            csv.writer(f).writerow(row)
        # Rank by success minus collisions, then speed: a safe, reliable controller first.
        score = ev['success_rate'] - 2.0 * ev['collision_rate']
        score -= 1e-3 * (0.0 if math.isnan(ev['mean_time_to_target_s'])
                         else ev['mean_time_to_target_s'])
        per = {k: round(v['success_rate'], 2) for k, v in ev['per_difficulty'].items()}
        tqdm_write(f"step {model.num_timesteps}: eval success {ev['success_rate']:.3f} "
                   f"collision {ev['collision_rate']:.3f} {per}")
        if score > self.best:
            self.best = score
            self.best_eval = ev
            self.best_step = model.num_timesteps
            model.save(str(Path(self.args.log_dir) / 'best.pt'), training_state=False,
                       metadata=self.metadata(model, ev))
        return True

    def metadata(self, model, ev) -> dict:
        per = {k: {kk: round(vv, 4) for kk, vv in v.items()}
               for k, v in ev['per_difficulty'].items()}
        return {'kind': 'local_controller', 'obs': dict(OBS_CONFIG),
                'train_goal_radius': TRAIN_GOAL_RADIUS, 'steps': model.num_timesteps,
                'seed': model.seed, 'wall_s': round(time.monotonic() - self.t0, 1),
                'eval_seeds': [EVAL_SEED, EVAL_SEED + self.args.eval_episodes - 1],
                'eval': per, 'command': ' '.join(['train'] + sys.argv[1:])}

    def plot(self, png: Path):
        import matplotlib
        matplotlib.use('Agg')
        import matplotlib.pyplot as plt
        if not self.rows:
            return
        step = [r[0] for r in self.rows]
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        ax[0].plot(step, [float(r[2]) for r in self.rows], 'o-')
        ax[0].set_title('mean training return (last 100 episodes)')
        ax[1].plot(step, [float(r[4]) for r in self.rows], 'o-', label='success')
        ax[1].plot(step, [float(r[5]) for r in self.rows], 's-', label='collision')
        ax[1].set_ylim(-0.02, 1.02)
        ax[1].set_title('evaluation on held-back seeds')
        ax[1].legend()
        for a in ax:
            a.set_xlabel('environment steps')
            a.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(png, dpi=100)
        plt.close(fig)


def tqdm_write(text: str):
    """Print above a running progress bar."""
    from tqdm import tqdm
    tqdm.write(text, file=sys.stderr)


def train(args) -> dict:
    """Run the curriculum; return the best model's evaluation."""
    torch.set_num_threads(args.threads)
    log_dir = Path(args.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    eval_envs = {d: make_env(d, goal_radius=EVAL_GOAL_RADIUS) for d in EVAL_DIFFICULTIES}
    logger = TrainLog(args, eval_envs)
    ckpt = log_dir / 'checkpoint.pt'
    curriculum = parse_curriculum(args.curriculum)
    mix = parse_mix(args.mix)
    env = make_env(curriculum[0][1], mix=mix)
    model = TD3(env, learning_rate=args.lr, buffer_size=args.buffer, learning_starts=args.starts,
                batch_size=args.batch, tau=0.005, gamma=args.gamma, policy_delay=2,
                target_policy_noise=0.2, target_noise_clip=0.5, action_noise=args.noise,
                net_arch=[args.width] * args.depth, seed=args.seed)
    if args.init:
        # Fine-tuning: start from a trained actor. Its critics are new, so the actor stays
        # frozen (learning rate 0) for --actor-warmup updates while they learn its values;
        # a random critic's gradient would otherwise undo the policy first.
        init = TD3.load(args.init)
        model.actor.load_state_dict(init.actor.state_dict())
        model.actor_target.load_state_dict(init.actor.state_dict())
        logger.freeze_actor_until = args.starts + args.actor_warmup
        for group in model.actor_optimizer.param_groups:
            group['lr'] = 0.0
    done = 0
    for k, (fraction, difficulty) in enumerate(curriculum):
        done += fraction
        logger.stage = difficulty
        if k:
            model.set_env(make_env(difficulty, mix=mix))
            model._pending_reset_seed = args.seed + k
        tqdm_write(f'stage {k + 1}/{len(curriculum)}: {difficulty} '
                   f'until step {int(round(done * args.steps))}')
        model.learn(int(round(done * args.steps)), callback=logger, progress_bar=True,
                    reset_num_timesteps=False, checkpoint_path=str(ckpt),
                    checkpoint_freq=args.eval_every, checkpoint_replay_buffer=False)
    model.save(str(ckpt))
    logger.plot(log_dir / 'train_curve.png')
    best = TD3.load(str(log_dir / 'best.pt'))
    out = Path(args.out)
    best.save(str(out), training_state=False, metadata=best.metadata)
    # controller_node acts with the actor alone, read without torch.
    ActorPolicy.from_td3(best).save(str(out.with_suffix(SUFFIX)))
    summary = {'best_step': logger.best_step, 'best_eval': logger.best_eval,
               'model': str(out), 'size_bytes': os.path.getsize(out),
               'wall_s': time.monotonic() - logger.t0}
    (log_dir / 'summary.json').write_text(json.dumps(summary, indent=2, default=float) + '\n')
    return summary


def main(argv=None):
    """Console entry point ``train``."""
    p = argparse.ArgumentParser(description='Train the TD3 local controller on LocalNavEnv.')
    p.add_argument('--steps', type=int, default=150_000, help='environment steps in all')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--out', default=str(DEFAULT_MODEL), help='where the best model goes')
    p.add_argument('--log-dir', default='runs/local_controller',
                   help='CSV log, curve PNG, best model and checkpoint')
    p.add_argument('--eval-every', type=int, default=10_000)
    p.add_argument('--eval-episodes', type=int, default=25,
                   help='held-back episodes per difficulty at each evaluation')
    p.add_argument('--threads', type=int, default=1, help='torch threads')
    p.add_argument('--width', type=int, default=128)
    p.add_argument('--depth', type=int, default=2)
    p.add_argument('--lr', type=float, default=1e-3)
    p.add_argument('--gamma', type=float, default=0.99)
    p.add_argument('--batch', type=int, default=128)
    p.add_argument('--buffer', type=int, default=300_000)
    p.add_argument('--starts', type=int, default=5_000)
    p.add_argument('--noise', type=float, default=0.1, help='exploration noise sigma')
    p.add_argument('--curriculum', default=','.join(f'{d}:{f:g}' for f, d in CURRICULUM),
                   help='stages DIFFICULTY:FRACTION of the steps, in order')
    p.add_argument('--mix', default='', help="weights of the kinds in 'mixed', e.g. "
                   "walkers:2,doors:1 (default uniform)")
    p.add_argument('--init', default='', help='fine-tune: start from this model\'s actor')
    p.add_argument('--actor-warmup', type=int, default=5_000,
                   help='with --init: critic-only updates after --starts')
    p.add_argument('--actor-lr', type=float, default=0.0,
                   help='with --init: the actor\'s learning rate after the warm-up '
                   '(default --lr); small, so that the trained policy is refined, not undone')
    args = p.parse_args(argv)
    summary = train(args)
    print(json.dumps(summary, indent=2, default=float))


if __name__ == '__main__':
    main()
