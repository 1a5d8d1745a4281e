"""Soak: planner_node at 20 Hz on warehouse, and the whole stack for an hour of sim time.

- planner: map_node and planner_node on warehouse, each in a process of its own (as the
  stack runs them, wall time); this process plays the robot (amcl_pose and odometry at
  the start pose, 10 Hz) and publishes a goal on ``goal_pose`` every 50 ms for
  ``--planner-minutes``. A goal is answered when a plan ending at it arrives (latency:
  sent to received), superseded when planner_node says so on /rosout; any other is lost.
  Resident memory of each node process every 10 s, and planner_node's own planning time
  (from its log lines): the rest of the latency is the messages and the executors. Then
  the same plans again without ROS (``GlobalPlanner`` in this process, CPU time).
- stack: ``stack --serve`` on warehouse (a process per node, the shipped params: odometry
  drift on) and, here, the stack's own StackMonitor sending a new goal at each arrival
  (``scenarios.sample_tour``: 2-5 m on from the last) for ``--stack-minutes`` of sim time.
  Arrivals, time-outs, collisions; each node process's resident memory every 10 s, and
  its growth after the first 5 sim minutes (least-squares slope per sim hour).

Prints the tables and writes benchmarks/results/soak.json (soak_quick.json with --quick:
1 planner minute, 10 stack minutes).
"""

import argparse
import json
import re
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
from tqdm import tqdm

from cpu import node_pids
from stack import MAPS, ROOT, STACK, bench_environment, rss_of_tree, stop

from mdp_planner import package_paths
from mdp_planner.bringup import child_process, interrupt, node_command
from mdp_planner.core.global_planner import GlobalPlanner, PlanSettings
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.roadmap import RoadmapSettings, build_roadmap
from mdp_planner.tools.record import RunRecord
from mdp_planner.tools.scenarios import sample_poses, sample_tour

PARAMS_FILE = ROOT / 'config' / 'params.yaml'
MAP = MAPS / 'warehouse.yaml'
GOAL_RATE = 20.0      # [Hz] planner part: goals per second
RSS_PERIOD = 10.0     # [s wall] between memory samples
WARM_UP = 300.0       # [s sim] stack part: memory growth is fitted after this
GOAL_TIMEOUT = 150.0  # [s sim] stack part: a goal not reached by then counts as failed
TARGET = {'p99_ms': 15.0, 'max_ms': 50.0, 'growth_mb_per_h': 10.0}
QUIET = ['--ros-args', '--disable-stdout-logs']  # this process's nodes: tqdm is the output
SUPERSEDED = re.compile(r'(\d+) goal\(s\) superseded')
PLANNED_IN = re.compile(r'^plan: .* in ([0-9.]+) ms$')  # planner_node's own planning time


def rss_samples(pids: dict) -> dict:
    """{name: resident memory [MB]} of each process in ``pids`` ({name: pid})."""
    return {name: round(rss_of_tree(pid), 1) for name, pid in pids.items()}


# ---------------------------------------------------------------------- planner
class PlannerClient:
    """The robot and the goal stream for planner_node; plans and its /rosout lines."""

    def __init__(self, start):
        import rclpy
        from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry, Path as PathMsg
        from rcl_interfaces.msg import Log

        from mdp_planner.bringup.console import ROSOUT_QOS
        from mdp_planner.nodes.qos import LATCHED, RELIABLE
        self.node = rclpy.create_node('soak_planner_client')
        self.sent = {}        # (x, y) rounded -> wall time sent [s]
        self.latency = {}     # (x, y) rounded -> seconds to its plan
        self.empty = 0
        self.superseded = 0
        self.planner_lines = []
        self.goal_msg = PoseStamped
        self.goal_pub = self.node.create_publisher(PoseStamped, 'goal_pose', RELIABLE)
        self.odom_pub = self.node.create_publisher(Odometry, 'odom', RELIABLE)
        self.amcl_pub = self.node.create_publisher(PoseWithCovarianceStamped, 'amcl_pose',
                                                   LATCHED)
        self.node.create_subscription(PathMsg, 'plan', self.plan_callback, LATCHED)
        self.node.create_subscription(Log, '/rosout', self.rosout_callback, ROSOUT_QOS)
        self.odom, self.fix = Odometry(), PoseWithCovarianceStamped()
        self.odom.header.frame_id, self.fix.header.frame_id = 'odom', 'map'
        for pose in (self.odom.pose.pose, self.fix.pose.pose):
            pose.position.x, pose.position.y = map(float, start[:2])
            pose.orientation.w = 1.0
        self.node.create_timer(0.1, self.publish_pose)

    @staticmethod
    def key(x, y):
        return (round(float(x), 4), round(float(y), 4))

    def publish_pose(self):
        self.odom.header.stamp = self.fix.header.stamp = self.node.get_clock().now().to_msg()
        self.odom_pub.publish(self.odom)
        self.amcl_pub.publish(self.fix)

    def send(self, xy):
        msg = self.goal_msg()
        msg.header.frame_id = 'map'
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.pose.position.x, msg.pose.position.y = map(float, xy)
        msg.pose.orientation.w = 1.0
        self.sent[self.key(*xy)] = time.perf_counter()
        self.goal_pub.publish(msg)

    def plan_callback(self, msg):
        now = time.perf_counter()
        if not msg.poses:
            self.empty += 1
            return
        end = msg.poses[-1].pose.position
        key = self.key(end.x, end.y)
        if key in self.sent and key not in self.latency:
            self.latency[key] = now - self.sent[key]

    def rosout_callback(self, msg):
        if msg.name != 'planner_node':
            return
        self.planner_lines.append(msg.msg)
        found = SUPERSEDED.search(msg.msg)
        if found:
            self.superseded += int(found.group(1))


def part_planner(minutes: float, seed: int, workdir: str) -> dict:
    """The 20 Hz goal stream against map_node + planner_node processes on warehouse."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    grid = OccupancyGrid.from_yaml(str(MAP))
    n_goals = int(minutes * 60 * GOAL_RATE)
    points = sample_poses(grid, n_goals + 2, seed)
    start, warm, goals = points[0], points[1], points[2:, :2]
    rclpy.init(args=QUIET)
    client = PlannerClient(start)
    executor = SingleThreadedExecutor()
    executor.add_node(client.node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    procs = {
        'map_node': child_process(node_command(
            'map_node', str(PARAMS_FILE), {'yaml_filename': str(MAP)}, directory=workdir)
            + QUIET[1:]),
        'planner_node': child_process(node_command(
            'planner_node', str(PARAMS_FILE), {'pose_source': 'topic',
                                               'start': [float(v) for v in start]},
            directory=workdir) + QUIET[1:])}
    pids = {name: p.pid for name, p in procs.items()}
    memory = []
    try:
        deadline = time.monotonic() + 180
        while not any(line.startswith('roadmap:') for line in client.planner_lines):
            if time.monotonic() > deadline:
                raise RuntimeError('planner_node got no roadmap in 180 s')
            time.sleep(0.1)
        while client.key(*warm[:2]) not in client.latency:  # the first plan fills caches
            client.send(warm[:2])
            time.sleep(1.0)
            if time.monotonic() > deadline:
                raise RuntimeError('planner_node answered no goal')
        time.sleep(0.5)  # its log lines land
        # The warm-up goal, resent each second until answered, is not one of the goals: a
        # copy of it superseded by the next made the lost count -1 (seen in a 5-min run).
        warm_lines, client.superseded = len(client.planner_lines), 0
        period = 1.0 / GOAL_RATE
        t0 = next_rss = time.monotonic()
        for i, xy in enumerate(tqdm(goals, desc='planner soak', file=sys.stderr)):
            now = time.monotonic()
            if now >= next_rss:
                memory.append({'t': round(now - t0, 1), **rss_samples(pids)})
                next_rss += RSS_PERIOD
            client.send(xy)
            time.sleep(max(0.0, t0 + (i + 1) * period - time.monotonic()))
        time.sleep(2.0)  # the last plans land
        memory.append({'t': round(time.monotonic() - t0, 1), **rss_samples(pids)})
    finally:
        for proc in procs.values():
            interrupt(proc, 10)
        executor.shutdown()
        client.node.destroy_node()
        rclpy.try_shutdown()
    lat = np.array([client.latency[client.key(*xy)] for xy in goals
                    if client.key(*xy) in client.latency]) * 1e3
    answered = len(lat)
    lost = len(goals) - answered - client.superseded
    planning = np.array([float(m.group(1)) for m in
                         map(PLANNED_IN.match, client.planner_lines[warm_lines:]) if m])
    # No plan lines (planner_node logging above info): the row is left out, not a crash.
    split = {} if not len(planning) else {
        'planning_p50_ms': float(np.percentile(planning, 50)),
        'planning_p99_ms': float(np.percentile(planning, 99)),
        'planning_max_ms': float(planning.max())}
    return {'map': 'warehouse', 'rate_hz': GOAL_RATE, 'minutes': minutes,
            'goals': len(goals), 'answered': answered, 'superseded': client.superseded,
            'lost': lost, 'empty_plans': client.empty,
            'p50_ms': float(np.percentile(lat, 50)), 'p99_ms': float(np.percentile(lat, 99)),
            'max_ms': float(lat.max()), **split, **core_planning(grid, start, goals),
            'memory_mb': memory}


def core_planning(grid, start, goals) -> dict:
    """The same plans without ROS: GlobalPlanner in this process, map_node's roadmap.

    Planning time [ms] per goal as this thread's CPU time (steadier than wall time on a
    shared machine), percentiles over the goals: what planner_node's worker would take
    with the interpreter to itself.
    """
    values = package_paths.shipped_parameters('planner_node')
    settings = PlanSettings.from_dict(values)
    planner = GlobalPlanner()
    planner.set_map(grid)
    planner.set_roadmap(build_roadmap(
        grid, RoadmapSettings.from_dict(package_paths.shipped_parameters('map_node'))))
    planner.prepare(settings)
    ms = []
    for xy in tqdm(goals, desc='same plans without ROS', file=sys.stderr):
        t0 = time.thread_time()
        planner.plan(start[:2], xy, settings)
        ms.append((time.thread_time() - t0) * 1e3)
    return {'core_p50_ms': float(np.percentile(ms, 50)),
            'core_p99_ms': float(np.percentile(ms, 99)), 'core_max_ms': float(np.max(ms))}


# ---------------------------------------------------------------------- stack
def drive_once(monitor, executor, wall_limit: float):
    """Spin ``monitor`` until its goal ends (arrived, rejected, GOAL_TIMEOUT or wall)."""
    wall0 = time.monotonic()
    while not monitor.done.is_set() and time.monotonic() - wall0 < wall_limit:
        executor.spin_once(timeout_sec=0.05)
        rec = monitor.record
        if rec.goal_time is not None and rec.sim_time - rec.goal_time > GOAL_TIMEOUT:
            break
        yield


def part_stack(minutes: float, seed: int, workdir: str) -> dict:
    """``stack --serve`` on warehouse, a new goal at each arrival, ``minutes`` of sim time."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from mdp_planner.bringup.monitor import StackMonitor
    grid = OccupancyGrid.from_yaml(str(MAP))
    tour = sample_tour(grid, int(minutes * 6) + 50, seed)  # a drive takes ~10-30 s
    cmd = STACK + ['--serve', '--map', str(MAP), '--start', *map(str, tour[0]),
                   '--timeout', str(minutes * 60 * 3 + 600), '--log-dir', workdir]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    rclpy.init(args=QUIET)
    executor = SingleThreadedExecutor()
    drives, memory = [], []
    pids = {}
    next_rss = time.monotonic()
    here = tour[0]
    sim_now = 0.0
    bar = tqdm(total=int(minutes * 60), desc='stack soak [sim s]', file=sys.stderr)
    try:
        for goal in tour[1:]:
            record = RunRecord(map=str(MAP), start=list(map(float, here)),
                               goal=list(map(float, goal)))
            monitor = StackMonitor(record, parameter_overrides=[
                Parameter('use_sim_time', value=True)])
            executor.add_node(monitor)
            collisions0 = drives[-1]['collisions_total'] if drives else 0
            for _ in drive_once(monitor, executor, wall_limit=GOAL_TIMEOUT * 2 + 120):
                if len(pids) < 6:
                    pids = {k: v for k, v in node_pids(proc.pid).items()
                            if k.endswith('_node')}
                if time.monotonic() >= next_rss and pids and record.sim_time > 0:
                    memory.append({'sim_s': round(record.sim_time, 1), **rss_samples(pids)})
                    next_rss += RSS_PERIOD
                if proc.poll() is not None:
                    raise RuntimeError(f'the stack exited (code {proc.returncode})')
            executor.remove_node(monitor)
            monitor.destroy_node()
            drives.append({'goal': list(map(float, goal)), 'success': record.success,
                           'drive_s': record.drive_time(), 'failure': monitor.failure,
                           'collisions_total': max(record.collisions, collisions0),
                           'end_sim_s': record.sim_time})
            if monitor.pose is not None:
                here = np.array(monitor.pose)
            bar.update(max(0, int(record.sim_time - sim_now)))
            sim_now = record.sim_time
            if sim_now >= minutes * 60:
                break
    finally:
        bar.close()
        executor.shutdown()
        rclpy.try_shutdown()
        stop(proc)
    return {'map': 'warehouse', 'sim_minutes': minutes, 'drives': drives, 'memory_mb': memory,
            'growth_mb_per_h': growth(memory)}


def growth(memory) -> dict:
    """{node: resident memory slope [MB per sim hour]} over the samples after WARM_UP."""
    late = [m for m in memory if m['sim_s'] >= WARM_UP]
    if len(late) < 3:
        return {}
    t = np.array([m['sim_s'] for m in late]) / 3600.0
    return {name: round(float(np.polyfit(t, [m[name] for m in late], 1)[0]), 2)
            for name in late[0] if name != 'sim_s'}


# ---------------------------------------------------------------------- report
def table(results) -> str:
    """Markdown tables of the saved parts: the planner soak and the stack soak."""
    lines = []
    p = results.get('planner')
    if p:
        lines += ['| planner soak (warehouse) | value | target |', '|---|---|---|',
                  f'| goals at {p["rate_hz"]:g} Hz for {p["minutes"]:g} min | {p["goals"]} | |',
                  f'| answered / superseded (logged) / lost | {p["answered"]} / '
                  f'{p["superseded"]} / {p["lost"]} | every goal answered or superseded |',
                  f'| empty plans | {p["empty_plans"]} | 0 |',
                  f'| latency p50 / p99 / max [ms] | {p["p50_ms"]:.1f} / {p["p99_ms"]:.1f} / '
                  f'{p["max_ms"]:.1f} | p99 <= {TARGET["p99_ms"]:g}, max <= '
                  f'{TARGET["max_ms"]:g} |']
        if 'planning_p50_ms' in p:
            lines.append(f'| of which planning in planner_node, p50 / p99 / max [ms] | '
                         f'{p["planning_p50_ms"]:.1f} / {p["planning_p99_ms"]:.1f} / '
                         f'{p["planning_max_ms"]:.1f} | |')
        if 'core_p50_ms' in p:
            lines.append(f'| the same plans without ROS (CPU time), p50 / p99 / max [ms] | '
                         f'{p["core_p50_ms"]:.1f} / {p["core_p99_ms"]:.1f} / '
                         f'{p["core_max_ms"]:.1f} | |')
        first, last = p['memory_mb'][0], p['memory_mb'][-1]
        for name in ('map_node', 'planner_node'):
            lines.append(f'| {name} resident memory, start -> end [MB] | {first[name]} -> '
                         f'{last[name]} | |')
        lines.append('')
    s = results.get('stack')
    if s:
        drives = s['drives']
        arrived = sum(d['success'] for d in drives)
        collisions = drives[-1]['collisions_total'] if drives else 0
        times = [d['drive_s'] for d in drives if d['success'] and d['drive_s'] is not None]
        lines += ['| stack soak (warehouse) | value | target |', '|---|---|---|',
                  f'| sim time [min] | {drives[-1]["end_sim_s"] / 60:.1f} | '
                  f'{s["sim_minutes"]:g} |' if drives else '| sim time | 0 | |',
                  f'| goals / arrived | {len(drives)} / {arrived} | every goal arrives |',
                  f'| collisions | {collisions} | 0 |',
                  f'| drive time median [s] | {np.median(times):.1f} |' if times else
                  '| drive time | - | |']
        if s['memory_mb']:
            first, last = s['memory_mb'][0], s['memory_mb'][-1]
            warm = next((m for m in s['memory_mb'] if m['sim_s'] >= WARM_UP), last)
            for name in sorted(k for k in first if k != 'sim_s'):
                lines.append(
                    f'| {name} memory [MB]: start, at {WARM_UP / 60:g} min, end; slope after '
                    f'| {first[name]}, {warm[name]}, {last[name]}; '
                    f'{s["growth_mb_per_h"].get(name, float("nan")):+.1f} MB/h | '
                    f'<= {TARGET["growth_mb_per_h"]:g} MB/h |')
    return '\n'.join(lines)


def main():
    """Run the soak parts and print their tables."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--parts', nargs='+', default=['planner', 'stack'],
                   choices=['planner', 'stack'])
    p.add_argument('--quick', action='store_true', help='1 planner minute, 10 stack minutes')
    p.add_argument('--planner-minutes', type=float, default=None, help='default 5')
    p.add_argument('--stack-minutes', type=float, default=None, help='sim time, default 60')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--report', action='store_true', help='print the saved results')
    args = p.parse_args()
    out = ROOT / 'benchmarks' / 'results' / ('soak_quick.json' if args.quick else 'soak.json')
    if args.report:
        print(table(json.loads(out.read_text())))
        return
    bench_environment()
    results = json.loads(out.read_text()) if out.exists() else {}
    with tempfile.TemporaryDirectory() as workdir:
        if 'planner' in args.parts:
            minutes = args.planner_minutes or (1.0 if args.quick else 5.0)
            results['planner'] = part_planner(minutes, args.seed, workdir)
        if 'stack' in args.parts:
            minutes = args.stack_minutes or (10.0 if args.quick else 60.0)
            results['stack'] = part_stack(minutes, args.seed, workdir)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
    print(table(results))
    print(f'\nwritten to {out}')


if __name__ == '__main__':
    main()
