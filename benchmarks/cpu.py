"""CPU per node: each node's CPU time per second of wall time, driving one goal and idle.

The stack runs one process per node (``stack --processes``) with sim_node at
``max_real_time_factor: 1``, so sim time runs no faster than wall time, as on a robot. A
node's CPU time is utime + stime of its process (``/proc/<pid>/stat``, all its threads),
sampled twice a second; its share is CPU seconds over wall seconds (100 % = one core).

- Driving: one seeded start/goal pair per map; from the first non-empty ``plan`` to the
  end of the drive (the record's drive time, sim seconds, which at a real-time factor of
  1 are wall seconds; a sim that lags ends the window early, still inside the drive).
- Idle: ``stack --serve`` (no goal), from ``--settle`` seconds after the roadmap is
  published, for ``--idle`` seconds; then again with every node but sim_node on wall
  time (``use_sim_time`` false: no ``/clock``, as on a robot).
- Floor (``--floor``): what one sim-time node costs doing nothing but take messages: a
  bare rclpy node (``use_sim_time``, one ``odom`` subscription, an empty callback) in its
  own process, spun by rclpy's SingleThreadedExecutor and by its experimental
  EventsExecutor, while another process publishes ``/clock`` and ``odom`` at 20 and
  50 Hz, as sim_node does; and the same node with odometry in a closed
  :class:`~mdp_planner.nodes.polled.Gate` and on wall time (nothing wakes it: the
  messages queue).

Prints a table (node, driving %, idle % per map) and writes benchmarks/results/cpu.json
(cpu_quick.json with --quick).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from stack import MAP_NAMES, ROOT, STACK, bench_environment, bench_maps, \
    choice_list, descendants, stop

from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.tools.record import RunRecord
from mdp_planner.tools.scenarios import sample_start_goal

NAVIGATION = ('map_node', 'planner_node', 'decision_node', 'controller_node')
OTHERS = ('sim_node', 'navigator_node')
BRINGUP = 'stack (monitor, log sink)'
TARGET = {'driving': 10.0, 'idle': 2.0}  # [% of one core] the navigation nodes together
PHASES = {'driving': 'driving', 'idle': 'idle', 'idle_wall': 'idle, no /clock'}
REAL_TIME = ['-p', 'sim_node:max_real_time_factor:=1']
SAMPLE_PERIOD = 0.5  # [s wall]
CLOCK_TICK = os.sysconf('SC_CLK_TCK')  # [1/s] the unit of utime and stime


def cpu_seconds(pid):
    """CPU time [s] (user + system, every thread) of process ``pid``; None if it is gone."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return None
    # Fields 14 and 15 of proc(5); the split starts at field 3 (state).
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICK


def node_pids(stack_pid) -> dict:
    """{node name: pid} of the stack's node processes (``-m mdp_planner.nodes.<name>``).

    The bringup process itself (the monitor and the log sink) is ``BRINGUP``.
    """
    out = {BRINGUP: stack_pid}
    for pid in descendants(stack_pid)[1:]:
        try:
            argv = Path(f'/proc/{pid}/cmdline').read_bytes().decode().split('\0')
        except OSError:
            continue
        if '-m' in argv[:-1]:
            module = argv[argv.index('-m') + 1]
            if module.startswith('mdp_planner.nodes.'):
                out[module.rsplit('.', 1)[1]] = pid
    return out


class Sampler:
    """Wall time and CPU time of every node process, sampled; shares over a window."""

    def __init__(self, stack_pid):
        self.stack_pid = stack_pid
        self.pids = {}
        self.samples = []   # (wall [s], {name: cpu [s]}) with every process found alive

    def sample(self) -> None:
        """Record the CPU times now, once all node processes have started."""
        if len(self.pids) < len(NAVIGATION + OTHERS) + 1:
            self.pids = node_pids(self.stack_pid)
            if len(self.pids) < len(NAVIGATION + OTHERS) + 1:
                return
        now = time.monotonic()
        cpu = {name: cpu_seconds(pid) for name, pid in self.pids.items()}
        if None not in cpu.values():
            self.samples.append((now, cpu))

    def shares(self, t0, t1) -> dict:
        """{name: CPU % of one core} between the samples nearest inside [t0, t1] (wall)."""
        inside = [s for s in self.samples if t0 <= s[0] <= t1]
        if len(inside) < 2:
            raise RuntimeError(f'fewer than 2 CPU samples in a {t1 - t0:.1f} s window')
        (ta, a), (tb, b) = inside[0], inside[-1]
        out = {name: 100.0 * (b[name] - a[name]) / (tb - ta) for name in a}
        out['window_s'] = tb - ta
        return out


class Listener:
    """The first non-empty ``plan`` and the ``roadmap``: wall times they arrived."""

    def __init__(self):
        import rclpy
        from nav_msgs.msg import Path as PathMsg
        from visualization_msgs.msg import MarkerArray

        from mdp_planner.nodes.qos import LATCHED
        rclpy.init()
        self.node = rclpy.create_node('cpu_bench_listener')
        self.plan_at = self.roadmap_at = None
        self.node.create_subscription(PathMsg, 'plan', self.plan_callback, LATCHED)
        self.node.create_subscription(MarkerArray, 'roadmap', self.roadmap_callback, LATCHED)

    def plan_callback(self, msg):
        if msg.poses and self.plan_at is None:
            self.plan_at = time.monotonic()

    def roadmap_callback(self, msg):
        if self.roadmap_at is None:
            self.roadmap_at = time.monotonic()

    def spin(self, seconds):
        import rclpy
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(self.node, timeout_sec=max(0.0, min(0.05, end - time.monotonic())))

    def close(self):
        import rclpy
        self.node.destroy_node()
        rclpy.shutdown()


def measure_driving(map_path, start, goal, workdir, timeout=150.0) -> dict:
    """CPU shares while driving ``start`` -> ``goal``, plus the drive's own figures."""
    rec_path = Path(workdir) / 'cpu_run.json'
    listener = Listener()
    cmd = STACK + ['--map', str(map_path), '--start', *map(str, start),
                   '--goal', *map(str, goal), '--timeout', str(timeout), '--record',
                   str(rec_path), *REAL_TIME]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    sampler = Sampler(proc.pid)
    try:
        while proc.poll() is None:
            listener.spin(SAMPLE_PERIOD)
            sampler.sample()
    finally:
        stop(proc)
        listener.close()
    rec = RunRecord.load(str(rec_path)) if rec_path.exists() else None
    if not (rec and rec.success and listener.plan_at and rec.drive_time()):
        raise RuntimeError(f'the drive on {map_path} failed; no driving window')
    out = sampler.shares(listener.plan_at, listener.plan_at + rec.drive_time())
    out['drive_sim_s'] = rec.drive_time()
    return out


def measure_idle(map_path, settle, idle, wall_clock=False) -> dict:
    """CPU shares of the served stack with no goal, ``settle`` s after the roadmap.

    ``wall_clock``: every node but sim_node on wall time, not listening to ``/clock``, as
    on a robot (idle, nothing compares a stamp with the node's clock).
    """
    listener = Listener()
    wall = [a for n in NAVIGATION + ('navigator_node',)
            for a in ('-p', f'{n}:use_sim_time:=false')] if wall_clock else []
    cmd = STACK + ['--serve', '--map', str(map_path),
                   '--timeout', str(settle + idle + 120), *REAL_TIME, *wall]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    sampler = Sampler(proc.pid)
    try:
        while proc.poll() is None and (listener.roadmap_at is None or time.monotonic()
                                       < listener.roadmap_at + settle + idle + SAMPLE_PERIOD):
            listener.spin(SAMPLE_PERIOD)
            sampler.sample()
    finally:
        stop(proc)
        listener.close()
    if listener.roadmap_at is None:
        raise RuntimeError(f'no roadmap on {map_path}; no idle window')
    t0 = listener.roadmap_at + settle
    return sampler.shares(t0, t0 + idle + SAMPLE_PERIOD)


def floor_child(role: str, rate: float, executor: str = 'single') -> None:
    """``--floor-child``: publish /clock and odom at ``rate`` [Hz], or take them, forever."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    rclpy.init()
    if role == 'pub':
        node = rclpy.create_node('cpu_floor_pub')
        clock_pub = node.create_publisher(Clock, '/clock', 10)
        odom_pub = node.create_publisher(Odometry, 'odom', 10)
        t0, ns, step = time.monotonic(), 0, int(1e9 / rate)
        while True:
            ns += step
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(ns, 10**9)
            clock_pub.publish(msg)
            odom_pub.publish(Odometry())
            time.sleep(max(0.0, t0 + ns * 1e-9 - time.monotonic()))
    node = rclpy.create_node('cpu_floor_sub', parameter_overrides=[
        Parameter('use_sim_time', value=executor != 'polled')])
    if executor == 'polled':  # in a closed gate: the messages queue, nothing waits on them
        from mdp_planner.nodes.polled import Gate
        Gate(node, is_open=False).subscribe(Odometry, 'odom', lambda msg: None, 10)
    else:
        node.create_subscription(Odometry, 'odom', lambda msg: None, 10)
    if executor == 'events':
        from rclpy.experimental import EventsExecutor
        spinner = EventsExecutor()
    else:
        from rclpy.executors import SingleThreadedExecutor
        spinner = SingleThreadedExecutor()
    spinner.add_node(node)
    spinner.spin()


def measure_floor(window: float = 10.0, settle: float = 4.0) -> dict:
    """{f'{executor} at {rate} Hz': CPU % of one core} of the bare node (``--floor``)."""
    me = [sys.executable, __file__, '--floor-child']
    out = {}
    for rate in (20.0, 50.0):
        pub = subprocess.Popen(me + ['pub', str(rate)], start_new_session=True)
        try:
            for executor in ('single', 'polled', 'events'):
                sub = subprocess.Popen(me + ['sub', str(rate), executor],
                                       start_new_session=True)
                try:
                    time.sleep(settle)
                    c0, t0 = cpu_seconds(sub.pid), time.monotonic()
                    time.sleep(window)
                    c1, t1 = cpu_seconds(sub.pid), time.monotonic()
                finally:
                    sub.kill()
                    sub.wait()
                out[f'{executor} at {rate:g} Hz'] = 100.0 * (c1 - c0) / (t1 - t0)
        finally:
            pub.kill()
            pub.wait()
    return out


def with_sums(shares) -> dict:
    """``shares`` plus the navigation nodes' sum and the sum of every process."""
    out = dict(shares)
    out['navigation nodes (4)'] = sum(shares[n] for n in NAVIGATION)
    out['all processes'] = sum(shares[n] for n in NAVIGATION + OTHERS + (BRINGUP,))
    return out


def table(results) -> str:
    """Markdown table: one row per node, driving and idle CPU % of one core per map."""
    maps = list(results['maps'])
    cols = [(m, phase) for m in maps for phase in PHASES if phase in results['maps'][m]]
    lines = ['| node | ' + ' | '.join(f'{m} {PHASES[phase]} %' for m, phase in cols) + ' |',
             '|---|' + '---|' * len(cols)]
    for name in NAVIGATION + ('navigation nodes (4)',) + OTHERS + (BRINGUP, 'all processes'):
        cells = [f"{results['maps'][m][phase][name]:.1f}" for m, phase in cols]
        lines.append(f'| {name} | ' + ' | '.join(cells) + ' |')
    lines.append('| window [s wall] | ' + ' | '.join(
        f"{results['maps'][m][phase]['window_s']:.1f}" for m, phase in cols) + ' |')
    if 'floor' in results:
        lines += ['', '| one bare sim-time node (clock + odom, empty callback) '
                  '| CPU % of one core |', '|---|---|']
        lines += [f'| {k} | {v:.1f} |' for k, v in results['floor'].items()]
    lines.append(f"\ntarget: navigation nodes together <= {TARGET['driving']:g} % driving, "
                 f"<= {TARGET['idle']:g} % idle (tb3_sandbox)")
    return '\n'.join(lines)


def main():
    """Measure every map asked for and print the table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true', help='tb3_sandbox only, 10 s idle')
    p.add_argument('--maps', action='append', default=[], metavar='NAME[,NAME]',
                   help=f'maps: {", ".join(MAP_NAMES)} (default tb3_sandbox, warehouse)')
    p.add_argument('--idle', type=float, default=None, help='idle window [s] (default 30)')
    p.add_argument('--settle', type=float, default=5.0,
                   help='wait after the roadmap before the idle window [s]')
    p.add_argument('--seed', type=int, default=0, help='seed of the start/goal pair')
    p.add_argument('--floor', action='store_true',
                   help='only measure one bare sim-time node (the per-message floor), '
                   'added to the saved results')
    p.add_argument('--report', action='store_true', help='print the saved table (no runs)')
    p.add_argument('--floor-child', nargs='+', help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.floor_child:
        role, rate, *executor = args.floor_child
        return floor_child(role, float(rate), *executor)
    out = ROOT / 'benchmarks' / 'results' / ('cpu_quick.json' if args.quick else 'cpu.json')
    if args.report:
        print(table(json.loads(out.read_text())))
        return
    if args.floor:
        bench_environment()
        results = json.loads(out.read_text())
        results['floor'] = measure_floor()
        out.write_text(json.dumps(results, indent=1))
        print(table(results))
        return
    default_maps = ['tb3_sandbox'] if args.quick else ['tb3_sandbox', 'warehouse']
    idle = args.idle or (10.0 if args.quick else 30.0)
    bench_environment()
    work = tempfile.mkdtemp(prefix='cpu_bench_')
    maps = bench_maps(choice_list(args.maps or default_maps, MAP_NAMES, 'maps'), work,
                      args.seed)
    results = {'maps': {}, 'config': {'idle_s': idle, 'settle_s': args.settle,
                                      'seed': args.seed, 'max_real_time_factor': 1.0,
                                      'cpu_count': os.cpu_count()}}
    for name, path in maps.items():
        grid = OccupancyGrid.from_yaml(str(path))
        start, goal = sample_start_goal(grid, 1, seed=args.seed, min_distance=3.0,
                                        max_distance=6.0)[0]
        print(f'{name}: driving {start.tolist()} -> {goal.tolist()}', file=sys.stderr)
        driving = measure_driving(path, start, goal, work)
        print(f'{name}: idle', file=sys.stderr)
        results['maps'][name] = {'start': start.tolist(), 'goal': goal.tolist(),
                                 'driving': with_sums(driving),
                                 'idle': with_sums(measure_idle(path, args.settle, idle))}
        print(f'{name}: idle, the nodes on wall time', file=sys.stderr)
        results['maps'][name]['idle_wall'] = with_sums(
            measure_idle(path, args.settle, idle, wall_clock=True))
    print(table(results))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))


if __name__ == '__main__':
    main()
