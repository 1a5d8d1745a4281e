"""ROS-free replay of the stack benchmark's drives: TD3 against pure pursuit.

Takes ``benchmarks/stack.py``'s start/goal pairs (same maps, seeds and distances), plans
them as planner_node does (map_node's PRM, ``GlobalPlanner`` with config/params.yaml's
settings; decision_node passes the plan on as the route), and drives each plan in the
planar simulation with exactly controller_node's control step (:class:`NodeController`,
a copy of ``ControllerNode._control_step`` without ROS) at its 10 Hz, for TD3 and for
pure pursuit. Prints the time ratio (drive time / (plan length / 0.22 m/s)) as the stack
benchmark does, and the time per phase (start: until the robot is within 0.5 rad of the
path direction and has moved 0.3 m along it; goal: the last 0.6 m of the path; middle: the
rest).

    python benchmarks/td3_replay.py --pairs 25                 # 100 drives, both controllers
    python benchmarks/td3_replay.py --pairs 3 --maps depot --controllers td3 --verbose

``--scan-delay`` / ``--cmd-delay`` [control periods] add the ROS loop's latencies (the
scan the controller sees is that many periods old; the command takes effect that many
periods late), to measure what latency alone costs.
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

import torch  # noqa: E402

from mdp_planner import package_paths  # noqa: E402
from mdp_planner.core.global_planner import GlobalPlanner, PlanSettings  # noqa: E402
from mdp_planner.core.maps import rooms_and_doors  # noqa: E402
from mdp_planner.core.observation import (ObservationConfig, action_to_command,  # noqa: E402
                                          build_observation)
from mdp_planner.core.occupancy import OccupancyGrid  # noqa: E402
from mdp_planner.core.polyline import path_length  # noqa: E402
from mdp_planner.core.pure_pursuit import PathTracker, PurePursuit, to_robot_frame  # noqa
from mdp_planner.core.roadmap import (DEFAULT_SAMPLER, NARROW_FRACTION,  # noqa: E402
                                      PASSAGE_WIDTH, build_prm)
from mdp_planner.sim.world import LidarConfig, RobotConfig, World  # noqa: E402
from mdp_planner.tools.scenarios import sample_start_goal  # noqa: E402

MAPS = ROOT / 'config' / 'maps'
MAP_NAMES = ('tb3_sandbox', 'depot', 'warehouse', 'office')
MAX_SPEED = 0.22
STOPPED_SPEED = 0.02  # monitor: at rest below this
ARRIVE_TOLERANCE = 0.3  # monitor's goal_tolerance

# controller_node's constants and defaults (config/params.yaml)
TRAVEL_CONE = math.radians(35.0)
BODY_MARGIN = 0.02
LOOKAHEAD_PER_CLEARANCE = 1.5
RECOVERY_SPEED = 0.25
RECOVERY_TURN_GAIN = 1.5
RECOVERY_SPIN = 0.5
NODE_PARAMS = dict(lookahead=0.6, goal_tolerance=0.15, max_linear_speed=0.22,
                   max_angular_speed=2.84, max_angular_accel=3.2, safety_distance=0.2,
                   footprint_radius=0.105, rotate_to_heading_angle=0.4,
                   recovery_lookahead=0.25, recovery_distance=1.0, control_rate=10.0)


def auto_samples(grid, robot_radius=0.2, allow_unknown=False):
    """Roadmap milestones as map_node picks them (imported lazily: it imports rclpy)."""
    from mdp_planner.nodes.map_node import auto_samples as f
    return f(grid, robot_radius, allow_unknown)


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
    """A GlobalPlanner with map_node's roadmap (its defaults, config/params.yaml)."""
    n = auto_samples(grid)
    roadmap = build_prm(grid, n_samples=n, k=10, robot_radius=0.2, seed=seed,
                        connection='knn', sampler=DEFAULT_SAMPLER, max_edge_length=5.0,
                        allow_unknown=False, narrow_fraction=NARROW_FRACTION,
                        passage_width=PASSAGE_WIDTH, cache=True)
    planner = GlobalPlanner()
    planner.set_map(grid)
    planner.set_roadmap(roadmap)
    return planner


class NodeController:
    """controller_node's control step (``ControllerNode._control_step``) without ROS."""

    def __init__(self, kind, model=None, params=None, turn_in_place=None):
        self.kind = kind
        self.model = model
        self.p = dict(NODE_PARAMS, **(params or {}))
        self.cfg = ObservationConfig.from_dict(model.metadata.get('obs')) if model \
            else ObservationConfig()
        self.turn_in_place = turn_in_place  # [rad] or None: the tried rotation shim
        self.binner = None
        self.log = []

    def set_path(self, points, scan_angles, range_min):
        p = self.p
        self.tracker = PathTracker(points)
        self.pursuit = PurePursuit(p['lookahead'], p['max_linear_speed'],
                                   p['max_angular_speed'], p['goal_tolerance'],
                                   rotate_angle=p['rotate_to_heading_angle'],
                                   max_angular_accel=p['max_angular_accel'])
        self.pursuit.set_path(points)
        self.pursuit.tracker = self.tracker
        self.careful_until = 0.0
        self.arrived = False
        self.angles = np.asarray(scan_angles, dtype=np.float64)
        self.off = np.abs(np.angle(np.exp(1j * self.angles)))
        self.range_min = range_min
        self.binner = self.cfg.binner(self.angles, range_min)

    # -- helpers as in the node
    def _readings(self, ranges):
        valid = np.isfinite(ranges) & (ranges >= self.range_min)
        return ranges[valid], self.off[valid]

    def _obstacle_within(self, ranges, backward=False):
        d = self.p['safety_distance']
        if d <= 0.0:
            return False
        r, off = self._readings(ranges)
        rel = math.pi - off if backward else off
        body = self.p['footprint_radius'] + BODY_MARGIN
        return bool(np.any(((rel <= TRAVEL_CONE) & (r < d))
                           | ((rel < 0.5 * math.pi) & (r < body))))

    def _regulated_lookahead(self, ranges):
        p = self.p
        r, off = self._readings(ranges)
        front = off < 0.5 * math.pi
        if not front.any():
            return p['lookahead']
        near = float(r[front].min())
        return min(p['lookahead'], max(p['recovery_lookahead'], LOOKAHEAD_PER_CLEARANCE * near))

    def _nearest_reading_angle(self, ranges):
        valid = np.isfinite(ranges) & (ranges >= self.range_min)
        if not valid.any():
            return 0.0
        return float(np.angle(np.exp(1j * self.angles[valid][np.argmin(ranges[valid])])))

    def _recovery(self, pose, ranges):
        p = self.p
        self.careful_until = self.tracker.progress + p['recovery_distance']
        if self._obstacle_within(ranges, backward=True):
            return 0.0, -math.copysign(RECOVERY_SPIN, self._nearest_reading_angle(ranges))
        target = to_robot_frame(self.tracker.lookahead_point(pose[:2], p['recovery_lookahead']),
                                pose)
        bearing = math.atan2(target[1], target[0])
        return -RECOVERY_SPEED * p['max_linear_speed'], RECOVERY_TURN_GAIN * bearing

    def step(self, pose, vel, ranges):
        """One control step: the (v, omega) the node publishes (zeros once arrived)."""
        p = self.p
        if self.arrived:
            return 0.0, 0.0, 'arrived'
        goal = self.tracker.goal
        if math.hypot(goal[0] - pose[0], goal[1] - pose[1]) <= p['goal_tolerance']:
            self.arrived = True
            return 0.0, 0.0, 'arrived'
        ranges = np.asarray(ranges, dtype=np.float64)
        careful = self.tracker.progress < self.careful_until
        mode = 'pp'
        if self.kind == 'td3' and not careful:
            target = to_robot_frame(self.tracker.lookahead_point(pose[:2], p['lookahead']),
                                    pose)
            bearing = math.atan2(target[1], target[0])
            if self.turn_in_place is not None and abs(bearing) > self.turn_in_place:
                rate = min(p['max_angular_speed'],
                           math.sqrt(2.0 * p['max_angular_accel'] * abs(bearing)))
                v, omega, mode = 0.0, math.copysign(rate, bearing), 'spin'
            else:
                obs = build_observation(ranges, None, target, vel[0], vel[1], self.cfg,
                                        binner=self.binner)
                action, _ = self.model.predict(obs, deterministic=True)
                v, omega = action_to_command(action, self.cfg.max_linear, self.cfg.max_angular)
                mode = 'td3'
        else:
            self.pursuit.lookahead = (p['recovery_lookahead'] if careful
                                      else self._regulated_lookahead(ranges))
            v, omega = self.pursuit.command(pose)
        if v > 0.0 and self._obstacle_within(ranges):
            v, omega = self._recovery(pose, ranges)
            mode = 'safety'
        v = min(max(v, -p['max_linear_speed']), p['max_linear_speed'])
        omega = min(max(omega, -p['max_angular_speed']), p['max_angular_speed'])
        return v, omega, mode


def path_heading(tracker):
    """Direction [rad] of the path at the tracker's progress."""
    a = tracker.point_at(tracker.progress)
    b = tracker.point_at(tracker.progress + 0.05)
    if np.allclose(a, b):
        b = tracker.goal
        a = tracker.point_at(tracker.progress - 0.05)
    return math.atan2(b[1] - a[1], b[0] - a[0])


def drive(grid, start, plan, controller, timeout=90.0, engine='planar', scan_delay=0,
          cmd_delay=0, drift=0.0):
    """Drive ``plan`` from ``start``; returns a dict with the time and per-phase figures."""
    robot, lidar = RobotConfig(), LidarConfig()
    world = World(grid, robot, lidar, physics_dt=0.01, engine=engine)
    world.reset(start)
    controller.set_path(plan, lidar.angles, lidar.range_min)
    tracker = controller.tracker
    period = 1.0 / controller.p['control_rate']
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
        v, omega, mode = controller.step(pose, vel, ranges)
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


def scenarios(names, pairs, seed=0):
    """[(map name, grid, pair index, start, goal, plan points)] as the stack drives them."""
    out = []
    grids = load_maps(names, seed)
    for name, grid in grids.items():
        planner = make_planner(grid, seed)
        settings = PlanSettings()
        scen = sample_start_goal(grid, pairs, seed=seed, min_distance=2.0, max_distance=6.0)
        for i, (start, goal) in enumerate(scen):
            plan = planner.plan(start[:2], goal[:2], settings)
            if not plan.ok:
                print(f'{name} {i}: no plan ({plan.error})', file=sys.stderr)
                continue
            out.append((name, grid, i, start, goal, plan.points))
    return out


def summary(rows):
    """Median, mean and p90 of the time ratios of the arrived drives."""
    r = np.array([x['ratio'] for x in rows if x['success']])
    if not len(r):
        return 'n/a'
    return (f'n {len(rows)} ok {len(r)} median {np.median(r):.3f} mean {r.mean():.3f} '
            f'p90 {np.percentile(r, 90):.3f}')


def main():
    """Plan and drive the pairs, print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--pairs', type=int, default=25)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--maps', default=','.join(MAP_NAMES))
    ap.add_argument('--controllers', default='pure_pursuit,td3')
    ap.add_argument('--model', default=str(package_paths.shipped_model()))
    ap.add_argument('--engine', default='planar')
    ap.add_argument('--scan-delay', type=int, default=0)
    ap.add_argument('--cmd-delay', type=int, default=0)
    ap.add_argument('--drift', type=float, default=0.0, help='odometry twist scale error')
    ap.add_argument('--turn-in-place', type=float, default=None,
                    help='TD3: turn on the spot above this bearing [rad] (the tried shim)')
    ap.add_argument('--lookahead', type=float, default=None)
    ap.add_argument('--goal-tolerance', type=float, default=None)
    ap.add_argument('--out', default=None, help='JSON of the rows (traces left out)')
    ap.add_argument('--traces', default=None, help='JSON with the traces too')
    ap.add_argument('--verbose', action='store_true')
    args = ap.parse_args()
    torch.set_num_threads(1)
    from mdp_planner.core.td3 import TD3
    model = TD3.load(args.model)
    params = {}
    if args.lookahead is not None:
        params['lookahead'] = args.lookahead
    if args.goal_tolerance is not None:
        params['goal_tolerance'] = args.goal_tolerance
    scen = scenarios(args.maps.split(','), args.pairs, args.seed)
    results = {c: [] for c in args.controllers.split(',')}
    t0 = time.monotonic()
    for name, grid, i, start, goal, plan in scen:
        line = [f'{name:12s} {i:2d} plan {path_length(plan):5.2f} m']
        for c in results:
            ctl = NodeController(c, model if c == 'td3' else None, params,
                                 turn_in_place=args.turn_in_place if c == 'td3' else None)
            res = drive(grid, start, plan, ctl, engine=args.engine,
                        scan_delay=args.scan_delay, cmd_delay=args.cmd_delay,
                        drift=args.drift)
            res.update(map=name, pair=i, start=start.tolist(), goal=goal.tolist(),
                       plan=np.round(plan, 3).tolist())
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
