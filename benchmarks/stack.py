"""Whole-stack benchmark: drive success, time efficiency, footprint and startup latency.

- Drives: seeded start/goal pairs on the real maps and generated office maps, each one run
  of the ``stack`` bringup (all nodes in one process, sim time). Success rate, collisions,
  and the drive time (sim seconds from sending the goal to resting at it, planning
  included) over (first plan length / max speed 0.22 m/s).
- Footprint: resident memory of all five nodes on the warehouse map, in one process and
  one process per node (sum of VmRSS).
- Startup: wall time from starting the stack to the first ``plan`` on warehouse.

Prints a table and writes benchmarks/results/stack.json (stack_quick.json with --quick).
"""

import argparse
import json
import os
import signal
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

from mdp_planner.core.maps import rooms_and_doors  # noqa: E402
from mdp_planner.core.occupancy import OccupancyGrid  # noqa: E402
from mdp_planner.core.polyline import path_length  # noqa: E402
from mdp_planner.tools.record import RunRecord  # noqa: E402
from mdp_planner.tools.scenarios import sample_start_goal  # noqa: E402

MAX_SPEED = 0.22  # [m/s] TurtleBot3 Burger
STACK = [sys.executable, '-m', 'mdp_planner.bringup', '--quiet']


def drive(map_path, start, goal, workdir, timeout):
    """One stack run; return the record (or None if it wrote none)."""
    rec = Path(workdir) / 'run.json'
    if rec.exists():
        rec.unlink()
    cmd = STACK + ['--map', str(map_path), '--start', *map(str, start), '--goal',
                   *map(str, goal), '--timeout', str(timeout), '--record', str(rec)]
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   timeout=timeout + 60)
    return RunRecord.load(str(rec)) if rec.exists() else None


def rss_of_tree(pid):
    """Sum of VmRSS [MB] of ``pid`` and all its descendants."""
    children = {}
    for entry in Path('/proc').iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / 'stat').read_text().rsplit(')', 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        todo += children.get(p, [])
        try:
            for line in Path(f'/proc/{p}/status').read_text().splitlines():
                if line.startswith('VmRSS:'):
                    total += int(line.split()[1]) / 1024.0
        except OSError:
            pass
    return total


def footprint(map_path, processes, settle=25.0):
    """Peak resident memory [MB] of the stack serving ``map_path``."""
    cmd = STACK + ['--serve', '--timeout', str(settle + 5), '--map', str(map_path)]
    if processes:
        cmd.append('--processes')
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    peak, t0 = 0.0, time.monotonic()
    while time.monotonic() - t0 < settle and proc.poll() is None:
        peak = max(peak, rss_of_tree(proc.pid))
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGINT)
    proc.wait(timeout=30)
    return peak


def startup_to_first_plan(map_path, start, goal):
    """Wall seconds from launching the stack to the first non-empty ``plan``."""
    import rclpy
    from nav_msgs.msg import Path as PathMsg

    from mdp_planner.nodes.qos import LATCHED
    rclpy.init()
    node = rclpy.create_node('bench_listener')
    got = []
    node.create_subscription(PathMsg, 'plan', lambda m: got.append(len(m.poses)), LATCHED)
    t0 = time.monotonic()
    proc = subprocess.Popen(STACK + ['--map', str(map_path), '--start', *map(str, start),
                                     '--goal', *map(str, goal), '--timeout', '60'],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    latency = float('nan')
    while time.monotonic() - t0 < 60:
        rclpy.spin_once(node, timeout_sec=0.02)
        if any(n > 0 for n in got):
            latency = time.monotonic() - t0
            break
    os.killpg(proc.pid, signal.SIGINT)
    proc.wait(timeout=30)
    node.destroy_node()
    rclpy.shutdown()
    return latency


def table(results) -> str:
    """Markdown tables of a results dict: drives per map, then footprint and startup."""
    lines = ['| map | drives | success | collisions | drive time / (plan length / v_max): '
             'median, mean, p90, share <= 1.4 | wall s per drive (median) |',
             '|---|---|---|---|---|---|']
    all_rows = []
    for name, rows in results['drives'].items():
        all_rows += rows
        lines.append(f"| {name} | {len(rows)} | {np.mean([r['success'] for r in rows]):.0%} | "
                     f"{sum(max(r['collisions'], 0) for r in rows)} | {ratios(rows)} | "
                     f"{np.median([r['wall_s'] for r in rows]):.1f} |")
    lines.append(f"| all | {len(all_rows)} | "
                 f"{np.mean([r['success'] for r in all_rows]):.1%} | "
                 f"{sum(max(r['collisions'], 0) for r in all_rows)} | {ratios(all_rows)} | |")
    fp = results['footprint_mb']
    lines += ['', '| whole stack on warehouse | value |', '|---|---|',
              f"| resident memory, one process | {fp['one process']:.0f} MB |",
              f"| resident memory, one process per node (sum) | "
              f"{fp['one process per node']:.0f} MB |",
              f"| startup to first plan (wall) | {results['startup_to_first_plan_s']:.2f} s |"]
    return '\n'.join(lines)


def ratios(rows) -> str:
    """Median, mean, 90th percentile of the time ratio of successful drives, share <= 1.4."""
    r = np.array([row['time_ratio'] for row in rows if row['success']])
    if len(r) == 0:
        return 'n/a'
    return (f'{np.median(r):.2f}, {r.mean():.2f}, {np.percentile(r, 90):.2f}, '
            f'{np.mean(r <= 1.4):.0%}')


def main():
    """Run the benchmark and print its table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true', help='3 drives per map')
    p.add_argument('--pairs', type=int, default=None, help='drives per map (default 25)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--report', action='store_true',
                   help='print the table of the saved results (no drives)')
    args = p.parse_args()
    out = ROOT / 'benchmarks' / 'results' / ('stack_quick.json' if args.quick else 'stack.json')
    if args.report:
        print(table(json.loads(out.read_text())))
        return
    pairs = args.pairs or (3 if args.quick else 25)
    os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 80))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    work = tempfile.mkdtemp(prefix='stack_bench_')
    office = rooms_and_doors(rows=3, cols=3, seed=args.seed).to_yaml(f'{work}/office.yaml')
    maps = {'tb3_sandbox': MAPS / 'tb3_sandbox.yaml', 'depot': MAPS / 'depot.yaml',
            'warehouse': MAPS / 'warehouse.yaml', 'office (3x3 rooms)': Path(office)}
    results = {'drives': {}, 'config': {'pairs_per_map': pairs, 'seed': args.seed}}
    bar = tqdm(total=pairs * len(maps), desc='drives', file=sys.stderr)
    for name, path in maps.items():
        grid = OccupancyGrid.from_yaml(str(path))
        scen = sample_start_goal(grid, pairs, seed=args.seed, min_distance=2.0,
                                 max_distance=6.0)
        rows = []
        for start, goal in scen:
            rec = drive(path, start, goal, work, timeout=90)
            ok = bool(rec and rec.success)
            plan_len = path_length(rec.plans[0]['points']) if rec and rec.plans else 0.0
            ratio = rec.drive_time() / (plan_len / MAX_SPEED) \
                if ok and plan_len > 0 and rec.drive_time() is not None else float('nan')
            rows.append({'start': start.tolist(), 'goal': goal.tolist(), 'success': ok,
                         'collisions': rec.collisions if rec else -1, 'time_ratio': ratio,
                         'drive_s': rec.drive_time() if rec else None, 'plan_m': plan_len,
                         'wall_s': rec.wall_time if rec else float('nan')})
            if rec and (not ok or rec.collisions):
                # Keep what went wrong, to look at: `render <record> -o drive.png`.
                keep = out.parent / 'stack_failures'
                keep.mkdir(parents=True, exist_ok=True)
                rec.save(str(keep / f"{name.split()[0]}_{len(rows) - 1}.json"))
            bar.update(1)
            bar.set_postfix(success=sum(r['success'] for r in rows))
        results['drives'][name] = rows
    bar.close()
    wh = MAPS / 'warehouse.yaml'
    results['footprint_mb'] = {'one process': footprint(wh, False),
                               'one process per node': footprint(wh, True)}
    wgrid = OccupancyGrid.from_yaml(str(wh))
    s, g = sample_start_goal(wgrid, 1, seed=args.seed, min_distance=5, max_distance=15)[0]
    results['startup_to_first_plan_s'] = startup_to_first_plan(wh, s, g)

    print(table(results))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))


if __name__ == '__main__':
    main()
