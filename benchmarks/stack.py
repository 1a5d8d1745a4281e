"""Whole-stack benchmark: drive success, time efficiency, footprint and startup latency.

- Drives: seeded start/goal pairs on the real maps and generated office maps, each one run
  of the ``stack`` bringup (a process per node, sim time). Success rate, collisions,
  and the drive time (sim seconds from sending the goal to resting at it, planning
  included) over (first plan length / max speed 0.22 m/s).
- Configurations: every combination of ``--controller``, ``--engine``, ``--solver`` and
  ``--walkers`` asked for (default: the stack's own, td3 on pybullet with value iteration
  and no walkers) drives the same seeded pairs (and the same walkers), so their
  figures compare like for like. Walkers pace back and forth across the straight
  start-goal line near its middle third, at a person's speed; where the map leaves no
  room, fewer are placed (the table gives the mean placed).
- Footprint: resident memory of all five nodes on the warehouse map, in one process and
  one process per node (sum of VmRSS).
- Startup: wall time from starting the stack to the first ``plan`` on warehouse.

Prints a table and writes benchmarks/results/stack.json (stack_quick.json with --quick).
"""

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
MAPS = ROOT / 'config' / 'maps'
sys.path.insert(0, str(ROOT))

from mdp_planner.bringup import interrupt  # noqa: E402
from mdp_planner.core.maps import rooms_and_doors  # noqa: E402
from mdp_planner.core.occupancy import OccupancyGrid  # noqa: E402
from mdp_planner.core.polyline import path_length  # noqa: E402
from mdp_planner.sim.walkers import WALKER_RADIUS  # noqa: E402
from mdp_planner.tools.record import RunRecord  # noqa: E402
from mdp_planner.tools.scenarios import sample_start_goal, walkers_across  # noqa: E402

MAX_SPEED = 0.22  # [m/s] TurtleBot3 Burger
STACK = [sys.executable, '-m', 'mdp_planner.bringup', '--quiet']
#: configuration axis -> (node, parameter it sets, choices; the first is the stack default)
# The first choice of each axis is config/params.yaml's (the stack default).
AXES = {'controller': ('controller_node', 'controller_type', ('td3', 'pure_pursuit')),
        'engine': ('sim_node', 'engine', ('bullet', 'planar')),
        'solver': ('decision_node', 'solver',
                   ('value_iteration', 'policy_iteration', 'q_learning'))}
MAX_WALKERS = 3
# What the stack ran before td3 and pybullet became its defaults (2026-12-22), when results
# rows did not name their configuration yet.
LEGACY_CONFIG = {'controller': 'pure_pursuit', 'engine': 'planar'}
MAP_NAMES = ('tb3_sandbox', 'depot', 'warehouse', 'office')


def drive(map_path, start, goal, workdir, timeout, extra=()):
    """One stack run (``extra``: more stack options); return the record (or None)."""
    rec = Path(workdir) / 'run.json'
    if rec.exists():
        rec.unlink()
    cmd = STACK + ['--map', str(map_path), '--start', *map(str, start), '--goal',
                   *map(str, goal), '--timeout', str(timeout), '--record', str(rec),
                   *extra]
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   timeout=timeout + 60)
    return RunRecord.load(str(rec)) if rec.exists() else None


def descendants(pid) -> list:
    """Pids of the process ``pid`` and of every process below it now, from /proc."""
    children = {}
    for entry in Path('/proc').iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / 'stat').read_text().rsplit(')', 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p, [])
    return out


def rss_of_tree(pid):
    """Sum of VmRSS [MB] of ``pid`` and all its descendants."""
    total = 0.0
    for p in descendants(pid):
        try:
            for line in Path(f'/proc/{p}/status').read_text().splitlines():
                if line.startswith('VmRSS:'):
                    total += int(line.split()[1]) / 1024.0
        except OSError:
            pass
    return total


def stop(proc) -> None:
    """Ctrl-C the stack started as ``proc`` (it stops its node processes); wait for it."""
    interrupt(proc, 30)


def footprint(map_path, processes, settle=25.0):
    """Peak resident memory [MB] of the stack serving ``map_path``."""
    cmd = STACK + ['--serve', '--timeout', str(settle + 5), '--map', str(map_path)]
    if not processes:
        cmd.append('--one-process')
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    peak, t0 = 0.0, time.monotonic()
    while time.monotonic() - t0 < settle and proc.poll() is None:
        peak = max(peak, rss_of_tree(proc.pid))
        time.sleep(0.5)
    stop(proc)
    return peak


def startup_to_first_plan(map_path, start, goal, processes=True, user_goal=True):
    """Wall seconds from launching the stack to the first non-empty ``plan``.

    ``user_goal``: the stack serves (``--serve``) and this process sends ``goal`` on
    ``goal_pose`` as soon as planner_node subscribes to it, as a user's RViz or mission
    node would (planner_node holds a goal until it has the map, the robot's pose and the
    roadmap). Else the stack drives to ``goal`` and the plan answers its monitor's goal,
    which goes out once every node is up (the controller's model loaded, see
    ``StackMonitor``). ``processes``: a process per node (the default), else
    ``--one-process``.
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path as PathMsg

    from mdp_planner.nodes.conversions import yaw_to_quaternion
    from mdp_planner.nodes.qos import LATCHED, RELIABLE
    rclpy.init()
    node = rclpy.create_node('bench_listener')
    got = []
    node.create_subscription(PathMsg, 'plan', lambda m: got.append(len(m.poses)), LATCHED)
    goal_pub = node.create_publisher(PoseStamped, 'goal_pose', RELIABLE)
    cmd = STACK + ['--map', str(map_path), '--start', *map(str, start), '--timeout', '60']
    cmd += ['--serve'] if user_goal else ['--goal', *map(str, goal)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd + ([] if processes else ['--one-process']),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    latency, sent = float('nan'), -math.inf if user_goal else math.inf
    msg = PoseStamped()
    msg.header.frame_id = 'map'
    msg.pose.position.x, msg.pose.position.y = float(goal[0]), float(goal[1])
    msg.pose.orientation = yaw_to_quaternion(float(goal[2]))
    while time.monotonic() - t0 < 60:
        rclpy.spin_once(node, timeout_sec=0.01)
        # Again each second until a plan comes: matched here, planner_node may not have
        # matched this publisher yet, and a volatile reader drops what came before that.
        if time.monotonic() - sent > 1.0 and goal_pub.get_subscription_count() > 0:
            goal_pub.publish(msg)
            sent = time.monotonic()
        if any(n > 0 for n in got):
            latency = time.monotonic() - t0
            break
    stop(proc)
    node.destroy_node()
    rclpy.shutdown()
    return latency


def config_label(config) -> str:
    """``pure_pursuit / planar / value_iteration / 0 walkers`` for a row's configuration.

    Rows from before the configuration axes existed ran the stack defaults of then.
    """
    config = config or LEGACY_CONFIG
    names = [config.get(axis, choices[0]) for axis, (_, _, choices) in AXES.items()]
    if config.get('model'):
        names[0] += f" ({Path(config['model']).name})"
    return ' / '.join(names + [f"{config.get('walkers', 0)} walkers"])


def stack_options(config, walkers) -> list:
    """The ``stack`` options that run ``config`` with the walkers ``walkers`` (rows of 5)."""
    out = []
    for axis, (node, param, _) in AXES.items():
        out += ['-p', f'{node}:{param}:={config[axis]}']
    if config.get('model'):
        out += ['-p', f"controller_node:model_path:={config['model']}"]
    for walker in walkers:
        out += ['--walker', *map(str, walker)]
    return out


def summary_row(label, rows) -> str:
    """One table row: drives, success, collisions, time ratios, wall time, walkers placed."""
    return (f"| {label} | {len(rows)} | {np.mean([r['success'] for r in rows]):.0%} | "
            f"{sum(max(r['collisions'], 0) for r in rows)} | {ratios(rows)} | "
            f"{np.nanmedian([r['wall_s'] for r in rows]):.1f} | "
            f"{np.mean([len(r.get('walkers', [])) for r in rows]):.1f} |")


def table(results) -> str:
    """Markdown tables of a results dict: per configuration, per configuration and map, etc.

    The footprint and startup table follows when they were measured.
    """
    head = ('drives | success | collisions | drive time / (plan length / v_max): '
            'median, mean, p90, share <= 1.4 | wall s per drive (median) | '
            'walkers placed (mean) |')
    by_config = {}
    for name, rows in results['drives'].items():
        for row in rows:
            by_config.setdefault(config_label(row.get('config')), {}) \
                .setdefault(name, []).append(row)
    lines = ['| configuration (controller / engine / solver / walkers) | ' + head,
             '|---|---|---|---|---|---|---|']
    for label, maps in by_config.items():
        lines.append(summary_row(label, sum(maps.values(), [])))
    lines += ['', '| configuration | map | ' + head, '|---|---|---|---|---|---|---|---|']
    for label, maps in by_config.items():
        lines += [summary_row(f'{label} | {name}', rows) for name, rows in maps.items()]
    fp = results.get('footprint_mb')
    if fp:
        lines += ['', '| whole stack on warehouse (stack defaults) | value |', '|---|---|',
                  f"| resident memory, one process | {fp['one process']:.0f} MB |",
                  f"| resident memory, one process per node (sum) | "
                  f"{fp['one process per node']:.0f} MB |"]
        user = results.get('startup_user_goal_s')
        for kind, value in (user or {}).items():
            lines.append(f"| first plan for a goal sent at launch, {kind} (wall) | "
                         f"{value:.2f} s |")
        what = ("first plan of the stack's drive (its goal waits for every node)" if user
                else 'startup to first plan')
        lines.append(f"| {what}, a process per node (wall) | "
                     f"{results['startup_to_first_plan_s']:.2f} s |")
        if 'startup_one_process_s' in results:
            lines.append(f"| {what}, one process (wall) | "
                         f"{results['startup_one_process_s']:.2f} s |")
    return '\n'.join(lines)


def ratios(rows) -> str:
    """Median, mean, 90th percentile of the time ratio of successful drives, share <= 1.4."""
    r = np.array([row['time_ratio'] for row in rows if row['success']])
    if len(r) == 0:
        return 'n/a'
    return (f'{np.median(r):.2f}, {r.mean():.2f}, {np.percentile(r, 90):.2f}, '
            f'{np.mean(r <= 1.4):.0%}')


def choice_list(values, choices, name) -> list:
    """``['a,b', 'c']`` -> ``['a', 'b', 'c']`` (order kept, repeats dropped); exit if unknown."""
    out = []
    for item in ','.join(values).split(','):
        item = item.strip()
        if item not in choices:
            raise SystemExit(f'--{name} {item!r}: choose from {", ".join(map(str, choices))}')
        if item not in out:
            out.append(item)
    return out


def bench_maps(names, workdir, seed) -> dict:
    """{table name: map YAML} of the benchmark maps named (``MAP_NAMES``), in that order."""
    paths = {'tb3_sandbox': MAPS / 'tb3_sandbox.yaml', 'depot': MAPS / 'depot.yaml',
             'warehouse': MAPS / 'warehouse.yaml'}
    out = {}
    for name in MAP_NAMES:
        if name not in names:
            continue
        if name == 'office':
            office = rooms_and_doors(rows=3, cols=3, seed=seed)
            out['office (3x3 rooms)'] = Path(office.to_yaml(f'{workdir}/office.yaml'))
        else:
            out[name] = paths[name]
    return out


def bench_environment() -> None:
    """A ROS domain of the benchmark's own (unless one is set) on this host only."""
    os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 80))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


def main():
    """Run the benchmark and print its table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true', help='3 drives per map')
    p.add_argument('--pairs', type=int, default=None, help='drives per map (default 25)')
    p.add_argument('--seed', type=int, default=0)
    for axis, (node, param, choices) in AXES.items():
        p.add_argument(f'--{axis}', action='append', default=[], metavar='NAME[,NAME]',
                       help=f'{node} {param}: {", ".join(choices)} (repeatable; default '
                       f'{choices[0]})')
    p.add_argument('--walkers', action='append', default=[], metavar='N[,N]',
                   help=f'walkers per drive, 0..{MAX_WALKERS}, crossing the start-goal line '
                   '(repeatable; default 0)')
    p.add_argument('--model', action='append', default=[], metavar='PATH[,PATH]',
                   help='controller_node model_path of the td3 configurations, each a '
                   "configuration (repeatable; default controller_node's own)")
    p.add_argument('--maps', action='append', default=[], metavar='NAME[,NAME]',
                   help=f'only these maps: {", ".join(MAP_NAMES)} (default all)')
    p.add_argument('--footprint-only', action='store_true',
                   help='no drives: only the memory footprint and the startup latency')
    p.add_argument('--no-footprint', action='store_true',
                   help='drives only: no memory footprint, no startup latency')
    p.add_argument('--report', action='store_true',
                   help='print the table of the saved results (no drives)')
    p.add_argument('--out', default=None,
                   help='results JSON (default benchmarks/results/stack.json, '
                   'stack_footprint.json with --footprint-only, '
                   'stack_quick.json with --quick)')
    args = p.parse_args()
    out = Path(args.out) if args.out else ROOT / 'benchmarks' / 'results' / (
        'stack_quick.json' if args.quick else 'stack_footprint.json' if args.footprint_only
        else 'stack.json')
    if args.report:
        print(table(json.loads(out.read_text())))
        return
    pairs = 0 if args.footprint_only else args.pairs or (3 if args.quick else 25)
    axes = {axis: choice_list(getattr(args, axis) or [choices[0]], choices, axis)
            for axis, (_, _, choices) in AXES.items()}
    walker_counts = [int(n) for n in choice_list(
        args.walkers or ['0'], [str(n) for n in range(MAX_WALKERS + 1)], 'walkers')]
    models = [m for arg in args.model for m in arg.split(',')] or ['']
    configs = [dict(zip(axes, combo), model=model, walkers=n)
               for combo in itertools.product(*axes.values())
               for model in (models if combo[0] == 'td3' else [''])
               for n in walker_counts]
    map_names = choice_list(args.maps or list(MAP_NAMES), MAP_NAMES, 'maps')
    bench_environment()
    work = tempfile.mkdtemp(prefix='stack_bench_')
    maps = bench_maps(map_names, work, args.seed)
    results = {'drives': {}, 'config': {'pairs_per_map': pairs, 'seed': args.seed,
                                        **axes, 'model': models, 'walkers': walker_counts,
                                        'maps': map_names}}
    bar = tqdm(total=pairs * len(maps) * len(configs), desc='drives', file=sys.stderr)
    for name, path in maps.items() if pairs else ():
        grid = OccupancyGrid.from_yaml(str(path))
        walk_grid = grid.inflate(WALKER_RADIUS)
        scen = sample_start_goal(grid, pairs, seed=args.seed, min_distance=2.0,
                                 max_distance=6.0)
        rows = []
        for pair, (start, goal) in enumerate(scen):
            # Seeded by map and pair alone: every configuration meets the same walkers.
            rng = np.random.default_rng([args.seed, MAP_NAMES.index(name.split()[0]), pair])
            walkers = walkers_across(walk_grid, start, goal, max(walker_counts), rng)
            # The configurations of one pair run back to back: the same machine load.
            for config in configs:
                placed = walkers[:config['walkers']]
                rec = drive(path, start, goal, work, timeout=90,
                            extra=stack_options(config, placed))
                rows.append(drive_row(rec, start, goal, config, placed))
                if rec and (not rows[-1]['success'] or rec.collisions):
                    # Keep what went wrong, to look at: `render <record> -o drive.png`.
                    keep = out.parent / 'stack_failures'
                    keep.mkdir(parents=True, exist_ok=True)
                    slug = config_label(config).replace(' / ', '_').replace(' ', '')
                    rec.save(str(keep / f"{name.split()[0]}_{pair}_{slug}.json"))
                bar.update(1)
                bar.set_postfix(success=sum(r['success'] for r in rows))
        results['drives'][name] = rows
    bar.close()
    if not args.no_footprint:
        wh = MAPS / 'warehouse.yaml'
        results['footprint_mb'] = {'one process': footprint(wh, False),
                                   'one process per node': footprint(wh, True)}
        wgrid = OccupancyGrid.from_yaml(str(wh))
        s, g = sample_start_goal(wgrid, 1, seed=args.seed, min_distance=5, max_distance=15)[0]
        # Median of three: one start-up is at the mercy of DDS discovery on a busy machine.
        # Interleaved, so that each kind sees the same machine.
        runs = {}
        for _ in range(3):
            for user_goal in (True, False):
                for processes in (True, False):
                    runs.setdefault((user_goal, processes), []).append(
                        startup_to_first_plan(wh, s, g, processes, user_goal))
        results['startup_runs_s'] = {f"{'user goal' if u else 'stack drive'}, "
                                     f"{'a process per node' if p else 'one process'}": v
                                     for (u, p), v in runs.items()}
        results['startup_user_goal_s'] = {
            'a process per node': float(np.median(runs[True, True])),
            'one process': float(np.median(runs[True, False]))}
        # The figures of before 2026-12-25 15:00: the stack's own drive.
        results['startup_to_first_plan_s'] = float(np.median(runs[False, True]))
        results['startup_one_process_s'] = float(np.median(runs[False, False]))

    print(table(results))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))


def drive_row(rec, start, goal, config, walkers) -> dict:
    """The results row of one drive (``rec``: its record, or None if it wrote none)."""
    ok = bool(rec and rec.success)
    plan_len = path_length(rec.plans[0]['points']) if rec and rec.plans else 0.0
    ratio = rec.drive_time() / (plan_len / MAX_SPEED) \
        if ok and plan_len > 0 and rec.drive_time() is not None else float('nan')
    return {'start': start.tolist(), 'goal': goal.tolist(), 'config': dict(config),
            'walkers': walkers, 'success': ok, 'collisions': rec.collisions if rec else -1,
            'time_ratio': ratio, 'drive_s': rec.drive_time() if rec else None,
            'plan_m': plan_len, 'wall_s': rec.wall_time if rec else float('nan')}


if __name__ == '__main__':
    main()
