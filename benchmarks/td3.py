"""TD3 benchmark: LunarLander return, throughput vs stable-baselines3, update step, control.

Four parts (``--parts``, default all):

``lunar``       our TD3 on gymnasium ``LunarLanderContinuous-v3`` with the rl-baselines3-zoo
                TD3 settings (300k steps, gamma 0.98, buffer 200k, learning_starts 10k,
                lr 1e-3, Normal action noise sigma 0.1, net [400, 300], batch 256); mean
                return over 100 evaluation episodes on seeds never used in training
                (target >= 230; the zoo reports 207 +- 68). Checkpoints every 10k steps
                under ``runs/td3_lunarlander/`` and resumes from there when interrupted;
                logs every episode to ``benchmarks/results/td3_lunarlander.csv``.
``throughput``  env steps per second (updates included) of our TD3 and of SB3's TD3 with
                identical settings, measured side by side in one process: after both have
                passed learning_starts, windows of steps alternate between the two so that
                a busy machine slows both alike; CPU time and wall time, as a ratio
                (target >= 1.3x).
``update``      milliseconds per TD3 update on the zoo networks, the fused hand-written
                step that learn() runs against ``autograd_update`` (torch autograd), in
                alternating windows on one agent (the two steps leave the same weights).
``nav``         the shipped controller (``mdp_planner/models/local_controller_td3.pt``)
                against pure pursuit (without and with ``controller_node``'s safety stop,
                which waits for walkers) on 200 seeded ``LocalNavEnv`` episodes per
                difficulty (``walkers``: 1-3 people crossing the route), seeds never used
                in training: success, collision, mean time to target. ``--engine bullet``
                runs them on pybullet (``td3_nav_bullet.json``).

``--quick`` shrinks every part (a few minutes in all). Results go to
``benchmarks/results/td3.json`` (``td3_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib.util
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'benchmarks' / 'results'
RUNS = ROOT / 'runs'
sys.path.insert(0, str(ROOT))

from mdp_planner.core.td3 import (TD3, NormalActionNoise, autograd_update,  # noqa: E402
                                  evaluate_policy)
from mdp_planner.core.td3_kernel import FusedUpdate  # noqa: E402

#: rl-baselines3-zoo hyperparams/td3.yml, LunarLanderContinuous (SB3 defaults for the rest).
ZOO = dict(learning_rate=1e-3, buffer_size=200_000, learning_starts=10_000, batch_size=256,
           tau=0.005, gamma=0.98, policy_delay=2, target_policy_noise=0.2,
           target_noise_clip=0.5, net_arch=[400, 300])
ZOO_STEPS = 300_000
ZOO_SIGMA = 0.1
EVAL_SEED = 1_000_000  # evaluation episodes reset with seeds from here: never seen in training


def make_lunar():
    """``LunarLanderContinuous-v3`` as gym.make builds it (TimeLimit 1000 and checkers).

    gymnasium's box2d package imports CarRacing, which needs pygame, even for LunarLander;
    without pygame the LunarLander module is loaded on its own (it needs pygame only to
    render), with the registered spec.
    """
    import gymnasium as gym
    try:
        return gym.make('LunarLanderContinuous-v3')
    except gym.error.DependencyNotInstalled:
        path = Path(gym.envs.__file__).parent / 'box2d' / 'lunar_lander.py'
        spec = importlib.util.spec_from_file_location('_td3_bench_lunar_lander', path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        env_spec = dataclasses.replace(gym.spec('LunarLanderContinuous-v3'),
                                       entry_point=module.LunarLander)
        return gym.make(env_spec)


def zoo_noise():
    """The zoo's exploration noise for the 2-D LunarLander action."""
    return NormalActionNoise(np.zeros(2), ZOO_SIGMA * np.ones(2))


# ---------------------------------------------------------------------- part 1
class EpisodeLog:
    """Callback: one CSV row per finished episode, a short evaluation every ``eval_every``."""

    FIELDS = ['step', 'episode', 'return', 'length', 'mean_return_100', 'wall_s']

    def __init__(self, path: Path, eval_path: Path, eval_every: int, resume_step: int):
        self.path, self.eval_path, self.eval_every = path, eval_path, eval_every
        self.t0 = time.monotonic()
        self.offset = 0.0
        for p, fields in ((path, self.FIELDS), (eval_path, ['step', 'mean_return',
                                                            'std_return', 'wall_s'])):
            rows = []
            if resume_step and p.exists():
                with open(p) as f:
                    rows = [r for r in csv.DictReader(f) if int(r['step']) <= resume_step]
            if rows and 'wall_s' in rows[-1]:
                self.offset = max(self.offset, float(rows[-1]['wall_s']))
            with open(p, 'w', newline='') as f:
                w = csv.DictWriter(f, fieldnames=fields)
                w.writeheader()
                w.writerows(rows)
        self.seen = None
        self.eval_env = make_lunar()

    def wall(self):
        return self.offset + time.monotonic() - self.t0

    def __call__(self, model):
        if self.seen is None:
            self.seen = model.n_episodes
        if model.n_episodes != self.seen:
            self.seen = model.n_episodes
            ret, length, _ = model.ep_info_buffer[-1]
            with open(self.path, 'a', newline='') as f:
                csv.writer(f).writerow([model.num_timesteps, model.n_episodes, f'{ret:.3f}',
                                        length, f'{model.mean_return():.3f}',
                                        f'{self.wall():.1f}'])
        if self.eval_every and model.num_timesteps % self.eval_every == 0:
            ev = evaluate_policy(model, self.eval_env, 10, seed=EVAL_SEED + 10_000)
            with open(self.eval_path, 'a', newline='') as f:
                csv.writer(f).writerow([model.num_timesteps, f"{ev['mean_return']:.3f}",
                                        f"{ev['std_return']:.3f}", f'{self.wall():.1f}'])
        return True


def plot_curve(log: Path, eval_log: Path, png: Path, title: str):
    """Learning curve: episode returns, their running mean, periodic evaluations."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    with open(log) as f:
        rows = list(csv.DictReader(f))
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if rows:
        step = [int(r['step']) for r in rows]
        ax.plot(step, [float(r['return']) for r in rows], '.', ms=2, alpha=0.3,
                label='training episode')
        ax.plot(step, [float(r['mean_return_100']) for r in rows], lw=2,
                label='mean of last 100 episodes')
    if eval_log.exists():
        with open(eval_log) as f:
            ev = list(csv.DictReader(f))
        if ev:
            ax.errorbar([int(r['step']) for r in ev], [float(r['mean_return']) for r in ev],
                        yerr=[float(r['std_return']) for r in ev], fmt='o-', capsize=3,
                        label='evaluation (10 episodes, deterministic)')
    ax.axhline(200, color='gray', ls='--', lw=1, label='solved (200)')
    ax.set_xlabel('environment steps')
    ax.set_ylabel('return')
    ax.set_title(title)
    ax.set_ylim(-600, 350)
    ax.legend(loc='lower right', fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def run_lunar(args) -> dict:
    """Train (or resume) the zoo configuration, evaluate 100 episodes, plot the curve."""
    steps = args.lunar_steps or (20_000 if args.quick else ZOO_STEPS)
    tag = 'td3_lunarlander' + ('_quick' if args.quick else '')
    run_dir = RUNS / tag
    ckpt = run_dir / 'checkpoint.pt'
    final = run_dir / 'final.pt'
    log, eval_log = RESULTS / f'{tag}.csv', RESULTS / f'{tag}_eval.csv'
    env = make_lunar()
    settings = dict(ZOO, learning_starts=min(ZOO['learning_starts'], steps // 4))
    if ckpt.exists() and not args.fresh:
        model = TD3.load(str(ckpt), env=env)
        print(f'resuming {ckpt} at step {model.num_timesteps} '
              f'(buffer {len(model.replay_buffer)})', file=sys.stderr)
    else:
        model = TD3(env, action_noise=zoo_noise(), seed=args.seed, **settings)
    logger = EpisodeLog(log, eval_log, eval_every=max(steps // 12, 1000),
                        resume_step=model.num_timesteps)
    t0 = time.monotonic()
    start_step = model.num_timesteps
    model.learn(steps, callback=logger, progress_bar=True, reset_num_timesteps=False,
                checkpoint_path=str(ckpt), checkpoint_freq=10_000)
    train_wall = time.monotonic() - t0
    model.save(str(final), metadata={'benchmark': tag})
    n_eval = 20 if args.quick else 100
    ev = evaluate_policy(model, make_lunar(), n_eval, seed=EVAL_SEED)
    plot_curve(log, eval_log, RESULTS / f'{tag}.png',
               f'TD3 (ours), LunarLanderContinuous-v3, zoo settings, seed {args.seed}')
    out = {'env': 'LunarLanderContinuous-v3', 'steps': steps, 'seed': args.seed,
           'settings': dict(settings, action_noise_sigma=ZOO_SIGMA),
           'torch_threads': torch.get_num_threads(),
           'eval_episodes': n_eval, 'eval_seeds': [EVAL_SEED, EVAL_SEED + n_eval - 1],
           'mean_return': ev['mean_return'], 'std_return': ev['std_return'],
           'train_wall_s_this_session': train_wall, 'resumed_from_step': start_step,
           'training_wall_s_total': logger.wall(), 'target': 230, 'zoo_reference': '207 +- 68'}
    (RESULTS / f'{tag}.json').write_text(json.dumps(out, indent=2) + '\n')
    return out


# ---------------------------------------------------------------------- part 2
def run_throughput(args) -> dict:
    """Ours and SB3's TD3, zoo settings, alternating windows of steps after learning_starts."""
    from stable_baselines3 import TD3 as SB3TD3
    from stable_baselines3.common.noise import NormalActionNoise as SB3Noise
    measured = 1_000 if args.quick else 20_000
    window = 250 if args.quick else 1_000
    starts = 1_000 if args.quick else ZOO['learning_starts']
    settings = dict(ZOO, learning_starts=starts)
    ours = TD3(make_lunar(), action_noise=zoo_noise(), seed=args.seed, **settings)
    sb3_kw = {k: v for k, v in settings.items() if k != 'net_arch'}
    noise = SB3Noise(np.zeros(2), ZOO_SIGMA * np.ones(2))
    sb3 = SB3TD3('MlpPolicy', make_lunar(), action_noise=noise,
                 policy_kwargs=dict(net_arch=settings['net_arch']), train_freq=1,
                 gradient_steps=1, seed=args.seed, device='cpu', verbose=0, **sb3_kw)
    # Fill both buffers with learning_starts random steps (untimed), one update each.
    ours.learn(starts + 1, progress_bar=False)
    sb3.learn(starts + 1)
    cpu = {'ours': 0.0, 'sb3': 0.0}
    wall = {'ours': 0.0, 'sb3': 0.0}
    from tqdm import tqdm
    bar = tqdm(total=2 * measured, unit='step', desc='throughput', mininterval=1.0)
    done = 0
    while done < measured:
        n = min(window, measured - done)
        for name in ('ours', 'sb3'):
            c0, w0 = time.process_time(), time.perf_counter()
            if name == 'ours':
                ours.learn(ours.num_timesteps + n, progress_bar=False,
                           reset_num_timesteps=False)
            else:
                sb3.learn(n, reset_num_timesteps=False)
            cpu[name] += time.process_time() - c0
            wall[name] += time.perf_counter() - w0
            bar.update(n)
        done += n
    bar.close()
    out = {'steps_each': measured, 'window': window, 'learning_starts': starts,
           'torch_threads': torch.get_num_threads(), 'ours_flush_denormal': ours.flush_denormal,
           'ours_steps_per_s_wall': measured / wall['ours'],
           'sb3_steps_per_s_wall': measured / wall['sb3'],
           'ours_steps_per_s_cpu': measured / cpu['ours'],
           'sb3_steps_per_s_cpu': measured / cpu['sb3'],
           'ratio_wall': wall['sb3'] / wall['ours'], 'ratio_cpu': cpu['sb3'] / cpu['ours'],
           'target_ratio': 1.3}
    (RESULTS / ('td3_throughput' + ('_quick' if args.quick else '') + '.json')).write_text(
        json.dumps(out, indent=2) + '\n')
    return out


# ---------------------------------------------------------------------- part 3
def run_update(args) -> dict:
    """Time one agent's updates, windows alternating between the fused and autograd step."""
    updates = 200 if args.quick else 2_000
    window = 50 if args.quick else 200
    filled = 2_000
    model = TD3(make_lunar(), action_noise=zoo_noise(), seed=args.seed,
                **dict(ZOO, learning_starts=filled))
    model.learn(filled, progress_bar=False)  # random steps only: fills the buffer
    steps = {'fused': FusedUpdate(), 'autograd': autograd_update}
    cpu = dict.fromkeys(steps, 0.0)
    wall = dict.fromkeys(steps, 0.0)
    for _ in range(2):  # warm-up: first-call allocations
        for step in steps.values():
            model._update = step
            model._train_step()
    for _ in range(0, updates, window):
        for name, step in steps.items():
            model._update = step
            c0, w0 = time.process_time(), time.perf_counter()
            for _ in range(window):
                model._train_step()
            cpu[name] += time.process_time() - c0
            wall[name] += time.perf_counter() - w0
    model._update = steps['fused']
    out = {'updates_each': updates, 'window': window, 'batch_size': ZOO['batch_size'],
           'net_arch': ZOO['net_arch'], 'torch_threads': torch.get_num_threads(),
           'flush_denormal': model.flush_denormal,
           **{f'{name}_ms_wall': 1e3 * wall[name] / updates for name in steps},
           **{f'{name}_ms_cpu': 1e3 * cpu[name] / updates for name in steps},
           'ratio_wall': wall['autograd'] / wall['fused'],
           'ratio_cpu': cpu['autograd'] / cpu['fused']}
    (RESULTS / ('td3_update' + ('_quick' if args.quick else '') + '.json')).write_text(
        json.dumps(out, indent=2) + '\n')
    return out


# ---------------------------------------------------------------------- part 4
NAV_SEED = 20_000_000  # benchmark episodes: seeds never used in training (train.py)
NAV_DIFFICULTIES = ('empty', 'cluttered', 'corridors', 'doors', 'walkers')
SAFETY_DISTANCE = 0.2  # [m] controller_node's default safety_distance


def run_nav(args) -> dict:
    """Shipped TD3 controller vs pure pursuit on the same seeded route-following episodes."""
    from mdp_planner.tools.train import (DEFAULT_MODEL, EVAL_GOAL_RADIUS, PurePursuitPolicy,
                                         evaluate_navigation, make_env)
    n = args.episodes or (20 if args.quick else 200)
    from mdp_planner.core.policy import load_policy
    model = load_policy(str(args.model or DEFAULT_MODEL))  # a .pt or an actor .npz
    lookahead = model.metadata.get('obs', {}).get('lookahead', 0.6)
    seeds = range(NAV_SEED, NAV_SEED + n)
    out = {'episodes': n, 'seeds': [NAV_SEED, NAV_SEED + n - 1], 'engine': args.engine,
           'goal_radius': EVAL_GOAL_RADIUS, 'model': str(args.model or DEFAULT_MODEL),
           'model_steps': model.metadata.get('steps'), 'results': {}}
    difficulties = [d.strip() for d in args.difficulties.split(',') if d.strip()]
    for difficulty in difficulties:
        env = make_env(difficulty, goal_radius=EVAL_GOAL_RADIUS, engine=args.engine)
        row = {}
        row['td3'] = evaluate_navigation(model, env, seeds, progress=True)
        for name, pp in ((f'pure_pursuit_{lookahead:g}', PurePursuitPolicy(env, lookahead)),
                         (f'pure_pursuit_{lookahead:g}_stop',
                          PurePursuitPolicy(env, lookahead, safety_distance=SAFETY_DISTANCE))):
            if not args.td3_only:
                row[name] = evaluate_navigation(pp, env, seeds, progress=True)
        out['results'][difficulty] = row
        env.close()
    (RESULTS / (nav_name(args) + '.json')).write_text(
        json.dumps(out, indent=2) + '\n')
    return out


def nav_name(args) -> str:
    """``td3_nav[_bullet][_TAG][_quick]``: the nav part's result name for these arguments."""
    return '_'.join(['td3_nav'] + [s for s in ('' if args.engine == 'planar' else args.engine,
                                               args.tag, 'quick' if args.quick else '') if s])


# ---------------------------------------------------------------------- report
def table(results: dict) -> str:
    """The printed summary of every part that ran."""
    lines = []
    if 'lunar' in results:
        r = results['lunar']
        lines += ['LunarLanderContinuous-v3, rl-baselines3-zoo TD3 settings',
                  f"  steps {r['steps']}, seed {r['seed']}, {r['torch_threads']} torch thread(s)",
                  f"  mean return over {r['eval_episodes']} evaluation episodes: "
                  f"{r['mean_return']:.1f} +- {r['std_return']:.1f}  (target >= 230; "
                  f"zoo 207 +- 68)", '']
    if 'throughput' in results:
        r = results['throughput']
        lines += [f"Training throughput, env steps/s incl. updates ({r['steps_each']} steps "
                  f"each after learning_starts, {r['torch_threads']} torch thread(s))",
                  f"  {'':14s}{'ours':>10s}{'SB3':>10s}{'ratio':>8s}",
                  f"  {'wall time':14s}{r['ours_steps_per_s_wall']:10.1f}"
                  f"{r['sb3_steps_per_s_wall']:10.1f}{r['ratio_wall']:7.2f}x",
                  f"  {'CPU time':14s}{r['ours_steps_per_s_cpu']:10.1f}"
                  f"{r['sb3_steps_per_s_cpu']:10.1f}{r['ratio_cpu']:7.2f}x  (target >= 1.3x)",
                  '']
    if 'update' in results:
        r = results['update']
        lines += [f"TD3 update, ms each ({r['updates_each']} updates each, batch "
                  f"{r['batch_size']}, net {r['net_arch']}, {r['torch_threads']} torch "
                  f"thread(s))",
                  f"  {'':14s}{'fused':>10s}{'autograd':>10s}{'ratio':>8s}",
                  f"  {'wall time':14s}{r['fused_ms_wall']:10.2f}{r['autograd_ms_wall']:10.2f}"
                  f"{r['ratio_wall']:7.2f}x",
                  f"  {'CPU time':14s}{r['fused_ms_cpu']:10.2f}{r['autograd_ms_cpu']:10.2f}"
                  f"{r['ratio_cpu']:7.2f}x", '']
    if 'nav' in results:
        r = results['nav']
        lines += [f"Route following on LocalNavEnv ({r['engine']}), {r['episodes']} seeded "
                  f"episodes per difficulty (seeds {r['seeds'][0]}..{r['seeds'][1]}), goal "
                  f"radius {r['goal_radius']} m",
                  f"  {'difficulty':11s}{'controller':25s}{'success':>9s}{'collision':>10s}"
                  f"{'time [s]':>10s}"]
        for difficulty, row in r['results'].items():
            for name, m in row.items():
                lines.append(f"  {difficulty:11s}{name:25s}{100 * m['success_rate']:8.1f}%"
                             f"{100 * m['collision_rate']:9.1f}%"
                             f"{m['mean_time_to_target_s']:10.1f}")
        lines.append('  targets: td3 success >= 95 % and collisions <= 2 % on cluttered and '
                     'doors; td3 success >= pure pursuit on every difficulty')
    return '\n'.join(lines)


# ---------------------------------------------------------------------- main
def main(argv=None):
    """Run the selected parts, print the table, write the JSON."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true', help='small configuration (minutes)')
    p.add_argument('--parts', default='lunar,throughput,update,nav',
                   help='comma-separated subset of lunar,throughput,update,nav')
    p.add_argument('--threads', type=int, default=1, help='torch threads for every part')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--lunar-steps', type=int, default=0, help='override the 300k steps')
    p.add_argument('--fresh', action='store_true', help='ignore an existing checkpoint')
    p.add_argument('--model', default='', help='controller model for the nav part '
                   '(default: the shipped one)')
    p.add_argument('--engine', default='planar', choices=('planar', 'bullet'),
                   help='geometry engine of the nav part')
    p.add_argument('--episodes', type=int, default=0,
                   help='nav episodes per difficulty (default 200, 20 with --quick)')
    p.add_argument('--difficulties', default=','.join(NAV_DIFFICULTIES),
                   help='comma-separated nav difficulties')
    p.add_argument('--td3-only', action='store_true',
                   help='nav: the model alone (pure pursuit ran on these seeds already)')
    p.add_argument('--tag', default='', help='nav results go to td3_nav[_ENGINE]_TAG.json '
                   '(td3.json keeps them under that name too)')
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    warnings.filterwarnings('ignore', category=UserWarning)
    RESULTS.mkdir(parents=True, exist_ok=True)
    parts = [s.strip() for s in args.parts.split(',') if s.strip()]
    results = {}
    if 'lunar' in parts:
        results['lunar'] = run_lunar(args)
    if 'throughput' in parts:
        results['throughput'] = run_throughput(args)
    if 'update' in parts:
        results['update'] = run_update(args)
    if 'nav' in parts:
        results['nav'] = run_nav(args)
    # Merge into the results of earlier runs, so that one part can be re-run alone.
    path = RESULTS / ('td3_quick.json' if args.quick else 'td3.json')
    merged = json.loads(path.read_text()) if path.exists() else {}
    merged.update({k: v for k, v in results.items() if k != 'nav'})
    if 'nav' in results:  # under its own name: a bullet or tagged run keeps the others
        merged[nav_name(args)[len('td3_'):].replace('_quick', '')] = results['nav']
    path.write_text(json.dumps(merged, indent=2) + '\n')
    print(table(results))


if __name__ == '__main__':
    main()
