"""Recording cost: the same warehouse drive with and without ``--bag``, side by side.

Each round runs the drive once plain and once recording (order alternating, so a busy
machine weighs on both alike). Reports the wall time of each (the stack's own figure,
from start to arrival plus the settle), the overhead of recording, and the bag's size
per minute of sim time. Targets (issue 15): at most +10 % wall time, under 5 MB/min.

Prints a table and writes benchmarks/results/record.json.
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MAPS = ROOT / 'config' / 'maps'
sys.path.insert(0, str(ROOT))

from mdp_planner.core.occupancy import OccupancyGrid  # noqa: E402
from mdp_planner.tools.record import RunRecord, format_table  # noqa: E402
from mdp_planner.tools.scenarios import sample_start_goal  # noqa: E402

STACK = [sys.executable, '-m', 'mdp_planner.bringup', '--quiet']


def drive(start, goal, workdir, bag, timeout=150.0):
    """One warehouse drive; returns (record, bag size in bytes or None)."""
    rec = Path(workdir) / 'run.json'
    rec.unlink(missing_ok=True)
    cmd = STACK + ['--map', str(MAPS / 'warehouse.yaml'), '--start', *map(str, start),
                   '--goal', *map(str, goal), '--timeout', str(timeout), '--record', str(rec)]
    bag_dir = Path(workdir) / f'bag_{len(list(Path(workdir).glob("bag_*")))}'
    if bag:
        cmd += ['--bag', str(bag_dir)]
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   timeout=timeout + 60)
    size = sum(p.stat().st_size for p in bag_dir.iterdir()) if bag else None
    return RunRecord.load(str(rec)), size


def main(argv=None):
    """Run the rounds, print the table, write the JSON."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--rounds', type=int, default=3, help='drives of each kind')
    p.add_argument('--seed', type=int, default=5)
    args = p.parse_args(argv)
    grid = OccupancyGrid.from_yaml(str(MAPS / 'warehouse.yaml'))
    start, goal = sample_start_goal(grid, 1, seed=args.seed, min_distance=6.0,
                                    max_distance=10.0)[0]
    rows = {'plain': [], 'bag': []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.rounds):
            for kind in (('plain', 'bag') if i % 2 == 0 else ('bag', 'plain')):
                record, size = drive(start, goal, tmp, kind == 'bag')
                rows[kind].append({'wall_s': record.wall_time, 'sim_s': record.sim_time,
                                   'success': record.success, 'bytes': size})
                print(kind, rows[kind][-1], flush=True)
    plain = np.median([r['wall_s'] for r in rows['plain']])
    bag = np.median([r['wall_s'] for r in rows['bag']])
    mb_per_min = np.median([r['bytes'] / 1e6 / (r['sim_s'] / 60.0) for r in rows['bag']])
    summary = {
        'drives of each kind': args.rounds,
        'all arrived': all(r['success'] for rs in rows.values() for r in rs),
        'wall time plain, median [s]': round(float(plain), 2),
        'wall time with --bag, median [s]': round(float(bag), 2),
        'recording overhead [%]': round(100.0 * (bag / plain - 1.0), 1),
        'bag size [MB / sim minute]': round(float(mb_per_min), 2),
        'sim time per drive, median [s]': round(float(np.median(
            [r['sim_s'] for r in rows['bag']])), 1),
    }
    print(format_table(summary))
    out = ROOT / 'benchmarks' / 'results' / 'record.json'
    out.write_text(json.dumps({'summary': summary, 'drives': rows, 'start': start.tolist(),
                               'goal': goal.tolist()}, indent=1))
    print(f'wrote {out}')


if __name__ == '__main__':
    main()
