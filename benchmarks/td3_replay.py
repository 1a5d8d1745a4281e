"""ROS-free replay of the stack benchmark's drives: TD3 against pure pursuit.

Takes ``benchmarks/stack.py``'s start/goal pairs (same maps, seeds and distances), plans
them as planner_node does (map_node's PRM, ``GlobalPlanner`` with config/params.yaml's
settings; decision_node passes the plan on as the route), and drives each plan in the
planar simulation with controller_node's control step
(:class:`~mdp_planner.core.local_control.LocalController` at the node's config/params.yaml
settings and control rate), for TD3 and for
pure pursuit. Prints the time ratio (drive time / (plan length / 0.22 m/s)) as the stack
benchmark does, and the time per phase (start: until the robot is within 0.5 rad of the
path direction and has moved 0.3 m along it; goal: the last 0.6 m of the path; middle: the
rest).

    python benchmarks/td3_replay.py --pairs 25                 # 100 drives, both controllers
    python benchmarks/td3_replay.py --pairs 3 --maps depot --controllers td3 --verbose

``--scan-delay`` / ``--cmd-delay`` [control periods] add the ROS loop's latencies (the
scan the controller sees is that many periods old; the command takes effect that many
periods late), to measure what latency alone costs. ``--walkers N`` puts the stack
benchmark's walkers on each drive (the same people, seeded by map and pair); the route
stays the plan, as decision_node would keep it unless it takes a person for a blocker.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mdp_planner import package_paths  # noqa: E402
from mdp_planner.core.global_planner import GlobalPlanner, PlanSettings  # noqa: E402
from mdp_planner.core.maps import rooms_and_doors  # noqa: E402
from mdp_planner.core.local_control import (ControlSettings, LocalController,  # noqa: E402
                                            ScanLayout)
from mdp_planner.core.observation import ObservationConfig  # noqa: E402
from mdp_planner.core.occupancy import OccupancyGrid  # noqa: E402
from mdp_planner.core.policy import load_policy  # noqa: E402
from mdp_planner.core.polyline import path_length  # noqa: E402
from mdp_planner.core.roadmap import RoadmapSettings, build_roadmap  # noqa: E402
from mdp_planner.sim.walkers import WALKER_RADIUS  # noqa: E402
from mdp_planner.sim.world import LidarConfig, RobotConfig, World  # noqa: E402
from mdp_planner.tools.scenarios import sample_start_goal, walkers_across  # noqa: E402

MAPS = ROOT / 'config' / 'maps'
MAP_NAMES = ('tb3_sandbox', 'depot', 'warehouse', 'office')
MAX_SPEED = 0.22
STOPPED_SPEED = 0.02  # monitor: at rest below this
ARRIVE_TOLERANCE = 0.3  # monitor's goal_tolerance
STACK_TIMEOUT = 90.0  # [s wall] benchmarks/stack.py gives each drive


def load_maps(names, seed=0):
    """{name: OccupancyGrid} as benchmarks/stack.py loads them (office via its YAML)."""
    out = {}
    for name in names:
        if name == 'office':
            tmp = tempfile.mkdtemp(prefix='td3_replay_')
            path = rooms_and_doors(rows=3, cols=3, seed=seed).to_yaml(f'{tmp}/office.yaml')
        else:
            path = MAPS / f'{name}.yaml'
        out[name] = OccupancyGrid.from_yaml(str(path))
    return out


def make_planner(grid, seed=0):
    """A GlobalPlanner with map_node's roadmap (its config/params.yaml settings)."""
    values = dict(package_paths.shipped_parameters('map_node'), seed=seed)
    planner = GlobalPlanner()
    planner.set_map(grid)
    planner.set_roadmap(build_roadmap(grid, RoadmapSettings.from_dict(values)))
    return planner


def node_controller(kind, model=None, params=None):
    """controller_node's control step at its config/params.yaml settings (and ``params``).

    Returns ``(LocalController, control period [s])``; ``kind`` is 'td3' or 'pure_pursuit'.
    """
    values = dict(package_paths.shipped_parameters('controller_node'), **(params or {}))
    local = LocalController(ControlSettings.from_dict(values))
    if kind == 'td3':
        local.set_policy(model, ObservationConfig.from_dict(model.metadata.get('obs')))
    return local, 1.0 / float(values['control_rate'])


def path_heading(tracker):
    """Direction [rad] of the path at the tracker's progress."""
    a = tracker.point_at(tracker.progress)
    b = tracker.point_at(tracker.progress + 0.05)
    if np.allclose(a, b):
        b = tracker.goal
        a = tracker.point_at(tracker.progress - 0.05)
    return math.atan2(b[1] - a[1], b[0] - a[0])


def drive(grid, start, plan, controller, timeout=90.0, engine='planar', scan_delay=0,
          cmd_delay=0, drift=0.0, walkers=None):
    """Drive ``plan`` from ``start``: a dict with the time and per-phase figures.

    ``controller`` is ``(LocalController, control period [s])``, as :func:`node_controller`;
    ``walkers`` rows of ``[x0, y0, x1, y1, speed]`` [m, m/s] (World's walkers).
    """
    controller, period = controller
    robot, lidar = RobotConfig(), LidarConfig()
    world = World(grid, robot, lidar, physics_dt=0.01, engine=engine,
                  walkers=walkers if walkers else None)
    world.reset(start)
    layout = ScanLayout(lidar.angles, lidar.range_min)
    controller.set_path(plan)
    tracker = controller.tracker
    n_sub = int(round(period / world.physics_dt))
    scans = deque(maxlen=scan_delay + 1)
    cmds = deque([(0.0, 0.0)] * cmd_delay, maxlen=cmd_delay + 1)
    t = 0.0
    phase_time = {'start': 0.0, 'middle': 0.0, 'goal': 0.0}
    phase_len = {'start': 0.0, 'middle': 0.0, 'goal': 0.0}
    modes = {}
    in_start = True
    start_progress = None
    arrival = None
    rows = []
    collisions = 0
    while t < timeout:
        pose = world.pose
        scans.append(world.scan())
        ranges = scans[0]
        vel = (world.v * (1 + drift), world.omega * (1 + drift))
        v, omega, mode = controller.step(pose, vel, ranges, layout)
        modes[mode] = modes.get(mode, 0) + 1
        cmds.append((v, omega))
        world.set_command(*cmds[0])
        # phase bookkeeping (tracker progress is the node's)
        remaining = tracker.length - tracker.progress
        err = abs(math.remainder(pose[2] - path_heading(tracker), 2 * math.pi))
        if in_start:
            if start_progress is None:
                start_progress = tracker.progress
            if err < 0.5 and tracker.progress - start_progress > 0.3:
                in_start = False
        phase = 'goal' if remaining < 0.6 else ('start' if in_start else 'middle')
        if not controller.arrived:
            phase_time[phase] += period
        rows.append((round(t, 2), round(pose[0], 3), round(pose[1], 3), round(pose[2], 3),
                     round(world.v, 3), round(world.omega, 3), round(tracker.progress, 3),
                     mode, phase))
        x0, y0 = pose[:2]
        for k in range(n_sub):
            collisions += world.step()
            t += world.physics_dt
            # the monitor checks at odom rate (20 Hz): every 5th physics step
            if (k + 1) % 5 == 0 and arrival is None:
                gx, gy = plan[-1]
                if (abs(world.v) < STOPPED_SPEED and abs(world.omega) < STOPPED_SPEED
                        and math.hypot(world.x - gx, world.y - gy) <= ARRIVE_TOLERANCE
                        and t > 0.05 and controller.arrived):
                    arrival = t
        if not controller.arrived:
            phase_len[phase] += math.hypot(world.x - x0, world.y - y0)
        if arrival is not None:
            break
    world.close()
    plan_len = path_length(plan)
    return {'success': arrival is not None, 'time': arrival, 'plan_m': plan_len,
            'ratio': arrival / (plan_len / MAX_SPEED) if arrival else float('nan'),
            'phase_time': phase_time, 'phase_len': phase_len, 'modes': modes,
            'collisions': int(collisions), 'trace': rows}


def scenarios(names, pairs, seed=0, walkers=0):
    """[(map name, grid, pair, start, goal, plan points, walkers)] as the stack drives them.

    The walkers (up to ``walkers`` per drive) are the stack benchmark's: drawn by
    ``walkers_across`` from a generator seeded by seed, map and pair.
    """
    out = []
    grids = load_maps(names, seed)
    for name, grid in grids.items():
        planner = make_planner(grid, seed)
        settings = PlanSettings()
        walk_grid = grid.inflate(WALKER_RADIUS)
        scen = sample_start_goal(grid, pairs, seed=seed, min_distance=2.0, max_distance=6.0)
        for i, (start, goal) in enumerate(scen):
            plan = planner.plan(start[:2], goal[:2], settings)
            if not plan.ok:
                print(f'{name} {i}: no plan ({plan.error})', file=sys.stderr)
                continue
            people = []
            if walkers:
                rng = np.random.default_rng([seed, MAP_NAMES.index(name), i])
                people = walkers_across(walk_grid, start, goal, walkers, rng)
            out.append((name, grid, i, start, goal, plan.points, people))
    return out


def summary(rows):
    """Median, mean and p90 of the arrived drives' time ratios; drives with contacts."""
    r = np.array([x['ratio'] for x in rows if x['success']])
    if not len(r):
        return 'n/a'
    touched = sum(1 for x in rows if x['collisions'])
    return (f'n {len(rows)} ok {len(r)} median {np.median(r):.3f} mean {r.mean():.3f} '
            f'p90 {np.percentile(r, 90):.3f} contacts {touched}')


def main():
    """Plan and drive the pairs, print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--pairs', type=int, default=25)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--maps', default=','.join(MAP_NAMES))
    ap.add_argument('--controllers', default='pure_pursuit,td3')
    ap.add_argument('--model', default=str(package_paths.controller_model()),
                    help="controller_node's model_path (default: the node's own default)")
    ap.add_argument('--engine', default='planar')
    ap.add_argument('--scan-delay', type=int, default=0)
    ap.add_argument('--cmd-delay', type=int, default=0)
    ap.add_argument('--drift', type=float, default=0.0, help='odometry twist scale error')
    ap.add_argument('--walkers', type=int, default=0,
                    help="walkers per drive (0-3), the stack benchmark's")
    ap.add_argument('--lookahead', type=float, default=None)
    ap.add_argument('--goal-tolerance', type=float, default=None)
    ap.add_argument('--out', default=None, help='JSON of the rows (traces left out)')
    ap.add_argument('--traces', default=None, help='JSON with the traces too')
    ap.add_argument('--verbose', action='store_true')
    args = ap.parse_args()
    model = load_policy(args.model)
    params = {}
    if args.lookahead is not None:
        params['lookahead'] = args.lookahead
    if args.goal_tolerance is not None:
        params['goal_tolerance'] = args.goal_tolerance
    scen = scenarios(args.maps.split(','), args.pairs, args.seed, args.walkers)
    results = {c: [] for c in args.controllers.split(',')}
    # The stack benchmark's 90 s of wall time per drive, in sim time at sim_node's cap: a
    # flat 90 sim s failed plans longer than ~20 m that the stack drives.
    timeout = STACK_TIMEOUT * package_paths.shipped_parameters('sim_node')[
        'max_real_time_factor']
    t0 = time.monotonic()
    for name, grid, i, start, goal, plan, people in scen:
        line = [f'{name:12s} {i:2d} plan {path_length(plan):5.2f} m']
        for c in results:
            ctl = node_controller(c, model, params)
            res = drive(grid, start, plan, ctl, timeout=timeout, engine=args.engine,
                        scan_delay=args.scan_delay, cmd_delay=args.cmd_delay,
                        drift=args.drift, walkers=people)
            res.update(map=name, pair=i, start=start.tolist(), goal=goal.tolist(),
                       plan=np.round(plan, 3).tolist(),
                       walkers=[[float(v) for v in w] for w in people])
            results[c].append(res)
            pt = res['phase_time']
            line.append(f"{c} {res['ratio']:.2f} (s {pt['start']:.1f} m {pt['middle']:.1f} "
                        f"g {pt['goal']:.1f})")
        if args.verbose:
            print(' | '.join(line), flush=True)
    print(f'{len(scen)} drives in {time.monotonic() - t0:.0f} s')
    for c, rows in results.items():
        print(f'{c:13s} {summary(rows)}')
        for ph in ('start', 'middle', 'goal'):
            ts = [r['phase_time'][ph] for r in rows if r['success']]
            ls = [r['phase_len'][ph] for r in rows if r['success']]
            print(f'    {ph:6s}: mean time {np.mean(ts):5.2f} s, mean driven {np.mean(ls):5.2f} m')
    if len(results) == 2:
        a, b = results.values()
        slower = sum(1 for x, y in zip(a, b) if x['success'] and y['success']
                     and y['ratio'] > x['ratio'])
        print(f'second controller slower on {slower} of {len(a)}')
    if args.out:
        Path(args.out).write_text(json.dumps(
            {c: [{k: v for k, v in r.items() if k != 'trace'} for r in rows]
             for c, rows in results.items()}, indent=1))
    if args.traces:
        Path(args.traces).write_text(json.dumps(results))


if __name__ == '__main__':
    main()
