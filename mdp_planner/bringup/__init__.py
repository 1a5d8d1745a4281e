"""stack: run the whole mdp_planner stack, drive one goal, print a summary.

All the nodes (map, planner, decision, controller, sim, navigator) start from one
parameter file, each in its own process (talking over DDS exactly as on separate
machines, as ``ros2 launch`` runs them) or with ``--one-process`` in this one (one executor
thread per node: less memory, but the nodes share one interpreter lock, and on 2 cores
decision_node's worker then spent most of a drive waiting for it), optionally in a
namespace (``--namespace``). Everything runs on sim time from sim_node's ``/clock``, so a
drive of minutes takes seconds. The bringup's own settings (``--map``, ``--start``, each
``-p``) win over the parameter file in both modes. Exit status 0 only when the robot
reached the goal; a map that cannot be loaded stops it before anything starts, a goal the
planner rejects ends the run at once with the planner's reason.
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import importlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mdp_planner import package_paths
from mdp_planner.tools.record import RunRecord, format_table
from mdp_planner.tools.topics import TAP_NAME

#: node name -> (module, class); each module also has main() for its own process.
#: In start-up order: what the first plan needs first (map, planner, the robot's pose),
#: the controller, which loads its model for a second or more, last.
NODES = {
    'map_node': ('mdp_planner.nodes.map_node', 'MapNode'),
    'planner_node': ('mdp_planner.nodes.planner_node', 'PlannerNode'),
    'sim_node': ('mdp_planner.nodes.sim_node', 'SimNode'),
    'decision_node': ('mdp_planner.nodes.decision_node', 'DecisionNode'),
    # Serves navigate_to_pose; without nav2_msgs it logs why and idles.
    'navigator_node': ('mdp_planner.nodes.navigator_node', 'NavigatorNode'),
    'controller_node': ('mdp_planner.nodes.controller_node', 'ControllerNode'),
}

DEFAULT_GOAL = (1.9, 0.5, 0.0)   # [m, m, rad] on the embedded TurtleBot3 sandbox map


def parse_args(argv=None):
    """Command-line options of the ``stack`` executable."""
    p = argparse.ArgumentParser(prog='stack', description=__doc__.split('\n\n')[0])
    p.add_argument('--map', default='', help='map_server YAML (default: the embedded map)')
    p.add_argument('--start', nargs=3, type=float, metavar=('X', 'Y', 'YAW'),
                   default=package_paths.DEFAULT_START_POSE, help='robot start pose [m m rad]')
    p.add_argument('--goal', nargs=3, type=float, metavar=('X', 'Y', 'YAW'),
                   default=DEFAULT_GOAL, help='goal pose [m m rad]')
    p.add_argument('--params-file', default=str(package_paths.default_params()),
                   help='ROS parameter file for every node')
    p.add_argument('--timeout', type=float, default=180.0, help='wall-clock limit [s]')
    p.add_argument('--record', default='', help='write the run record (JSON) here')
    p.add_argument('--png', default='', help='render the run to this PNG')
    p.add_argument('--processes', action='store_true', default=True,
                   help='one process per node (the default)')
    p.add_argument('--one-process', dest='processes', action='store_false',
                   help='every node in this process, one executor thread each')
    p.add_argument('--namespace', default='', metavar='NS',
                   help='run every node (and the monitor) in this namespace, e.g. /robot1; '
                   'sim time stays on the global /clock')
    p.add_argument('--blocker', nargs=2, type=float, action='append', default=[],
                   metavar=('X', 'Y'), help='place a blocker box here when the goal is sent')
    p.add_argument('--blocker-size', type=float, default=0.5,
                   help='side of the blocker boxes [m]')
    p.add_argument('--demo-blocker', action='store_true',
                   help='drop a blocker on the first plan so the decision layer reroutes')
    p.add_argument('--walker', nargs=5, type=float, action='append', default=[],
                   metavar=('X0', 'Y0', 'X1', 'Y1', 'SPEED'),
                   help='a person walking back and forth between (X0, Y0) and (X1, Y1) [m] at '
                   'SPEED [m/s] from the start (repeatable)')
    p.add_argument('--demo', action='store_true',
                   help='the README demo: embedded map, default start and goal, a blocker on '
                   'the planned route')
    p.add_argument('-p', '--param', action='append', default=[], metavar='NODE:NAME:=VALUE',
                   help='override one parameter of one node, e.g. planner_node:smoothing:=pso')
    p.add_argument('--nodes', nargs='+', choices=list(NODES), default=list(NODES),
                   help='run only these nodes here (the rest run elsewhere, e.g. another '
                   'host on the same ROS domain)')
    p.add_argument('--serve', action='store_true',
                   help='only run the nodes (no goal, no record) until --timeout or Ctrl-C')
    p.add_argument('--quiet', action='store_true', help='no progress line')
    p.add_argument('--verbose', action='store_true',
                   help='every node log line on the terminal too (default: warnings and '
                   'errors there, everything in the log file)')
    p.add_argument('--log-dir', default='',
                   help='folder for stack.log (default: beside --record, else a new folder '
                   'under ~/.ros/log)')
    p.add_argument('--bag', default='', metavar='DIR',
                   help='record every topic into this new rosbag2 (MCAP) folder')
    p.add_argument('--foxglove', action='store_true',
                   help='serve a Foxglove WebSocket live view while the stack runs')
    p.add_argument('--foxglove-port', type=int, default=8765, help='port of the live view')
    args = p.parse_args(argv)
    if args.demo:
        args.demo_blocker = True
    if args.bag and Path(args.bag).exists():
        p.error(f'--bag {args.bag} exists already; a bag goes into a new folder')
    # Everything that can be checked here is, before a node starts: never a demo-map run
    # in place of the map asked for.
    if not Path(args.params_file).is_file():
        p.error(f'--params-file {args.params_file}: no such file')
    from mdp_planner.sim.walkers import check_walkers
    for walker in args.walker:
        if check_walkers(walker):
            p.error(f'--walker {" ".join(f"{v:g}" for v in walker)}: {check_walkers(walker)}')
    try:
        args.namespace = normalize_namespace(args.namespace)
    except ValueError as exc:
        p.error(f'--namespace {args.namespace!r}: {exc}')
    if args.map:
        from mdp_planner.core.occupancy import MapLoadError, OccupancyGrid
        try:
            OccupancyGrid.from_yaml(args.map)
        except (MapLoadError, OSError) as exc:
            p.error(f'--map {args.map}: {exc}')
    return args


def normalize_namespace(text: str) -> str:
    """``robot1`` or ``/robot1/`` -> ``/robot1``; '' stays '' (the root namespace).

    Raises ValueError with rcl's reason for a name ROS would refuse.
    """
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace
    body = text.strip().strip('/')
    if not body:
        return ''
    try:
        validate_namespace('/' + body)
    except InvalidNamespaceException as exc:
        raise ValueError(str(exc).splitlines()[0]) from None
    return '/' + body


def parse_value(text: str):
    """A command-line parameter value as YAML would read it (number, bool, list, string)."""
    import yaml
    return yaml.safe_load(text)


def node_overrides(args, map_path: str) -> dict:
    """Per-node parameter overrides the bringup applies on top of the parameter file."""
    overrides = {name: {'use_sim_time': True} for name in NODES}
    overrides['sim_node'] = {'use_sim_time': False, 'start_pose': [float(v) for v in args.start],
                             'blocker_size': float(args.blocker_size)}
    overrides['map_node']['yaml_filename'] = map_path
    overrides['sim_node']['yaml_filename'] = map_path
    if args.walker:
        overrides['sim_node']['walkers'] = [float(v) for w in args.walker for v in w]
    # The planner's start before odometry arrives: where the robot is put.
    overrides['planner_node']['start'] = [float(v) for v in args.start]
    for item in args.param:
        node, _, rest = item.partition(':')
        name, _, value = rest.partition(':=')
        if node not in overrides or not name or not value:
            raise SystemExit(f'bad --param {item!r}: expected NODE:NAME:=VALUE')
        overrides[node][name] = parse_value(value)
    return overrides


def fully_qualified_name(name: str, namespace: str = '') -> str:
    """``/robot1/planner_node`` for node ``name`` in ``namespace`` ('' is the root)."""
    return f'{namespace}/{name}'


def write_overrides(path, name: str, values: dict, namespace: str = '') -> str:
    """Write ``values`` as a ROS parameter file for node ``name`` alone; return the path.

    Keyed by the node's fully qualified name, as launch_ros keys a node's dict parameters:
    rclpy applies the matching keys of all parameter files in the order they first appear,
    so a key new to the stack's file, in a file given after it, wins over its
    ``/**/name`` section. ``-p name:=value`` would not: it goes into ``/**``, which the
    file names first.
    """
    import yaml
    doc = {fully_qualified_name(name, namespace): {'ros__parameters': dict(values)}}
    Path(path).write_text(yaml.safe_dump(doc, default_flow_style=None))
    return str(path)


def node_command(name: str, params_file: str, overrides: dict, namespace: str = '',
                 directory=None) -> list:
    """The command line that runs node ``name`` in a process of its own.

    ``overrides`` win over ``params_file``; they go into ``<directory>/<name>.yaml`` (a new
    temporary file when no directory is given).
    """
    if directory is None:
        fd, path = tempfile.mkstemp(prefix=f'mdp_planner_{name}_', suffix='.yaml')
        os.close(fd)
    else:
        path = Path(directory) / f'{name}.yaml'
    cmd = [sys.executable, '-m', NODES[name][0], '--ros-args']
    if namespace:
        cmd += ['-r', f'__ns:={namespace}']
    return cmd + ['--params-file', params_file, '--params-file',
                  write_overrides(path, name, overrides, namespace)]


def _die_with_parent(libc, parent: int):
    """In a child before exec: SIGKILL when the stack dies (Linux prctl PR_SET_PDEATHSIG).

    The nodes run in sessions of their own (a terminal's Ctrl-C reaches the stack, which
    stops them in order); if the stack itself is killed, they must not live on as orphans
    publishing a robot nobody watches.
    """
    libc.prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    if os.getppid() != parent:     # the stack died before prctl
        os._exit(1)


def child_process(cmd, **kwargs) -> subprocess.Popen:
    """Start ``cmd`` in a session of its own that dies with this process."""
    if sys.platform.startswith('linux'):
        # Loaded here: the child runs only preexec_fn between fork and exec (no imports).
        kwargs['preexec_fn'] = functools.partial(
            _die_with_parent, ctypes.CDLL(None, use_errno=True), os.getpid())
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, start_new_session=True,
                            **kwargs)


def start_processes(args, overrides) -> dict:
    """Start every node in its own Python process; return {name: Popen}.

    Each process's override file lies beside the run's log, for a look at what it got.
    """
    quiet = [] if args.verbose else ['--disable-stdout-logs']
    folder = args.log_path.parent / 'params'
    folder.mkdir(parents=True, exist_ok=True)
    return {name: child_process(
        node_command(name, args.params_file, overrides[name], args.namespace, folder) + quiet)
        for name in args.nodes}


def make_nodes(names, overrides):
    """Construct the nodes ``names`` in this process with their overrides, one at a time.

    A generator: the caller spins each node as soon as it is built, so the planner has
    the map while the controller still loads its model.
    """
    from rclpy.parameter import Parameter
    for name in names:
        module, cls = NODES[name]
        node_cls = getattr(importlib.import_module(module), cls)
        params = [Parameter(k, value=v) for k, v in overrides[name].items()]
        yield node_cls(parameter_overrides=params)


def start_tap(args, record):
    """The bag recorder and the live view the options ask for, as one process (or None)."""
    if not (args.bag or args.foxglove):
        return None
    cmd = [sys.executable, '-m', 'mdp_planner.tools.topics']
    if args.bag:
        cmd += ['--bag', args.bag, '--settings', json.dumps({
            'map': record.map, 'start': record.start, 'goal': record.goal,
            'blocker_size': record.blocker_size, 'goal_tolerance': record.goal_tolerance,
            'walkers': [list(w) for w in args.walker]})]
    if args.foxglove:
        cmd += ['--foxglove-port', str(args.foxglove_port)]
        print(f'Foxglove live view on ws://localhost:{args.foxglove_port}', flush=True)
    return child_process(cmd)


def interrupt(proc, timeout: float) -> None:
    """Ctrl-C ``proc``'s process group, wait up to ``timeout`` [s], then SIGKILL it."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def stop_tap(tap, args) -> None:
    """Stop the tap process: on SIGINT it writes the bag's metadata and closes the server."""
    if tap is None:
        return
    interrupt(tap, 15)
    if args.bag:
        print(f'bag written to {args.bag}')


def run(args):
    """Start the stack, drive to the goal; return (record, why it failed or '')."""
    from mdp_planner.bringup.console import Console, LogSink, default_log_dir

    map_path = str(Path(args.map).resolve()) if args.map else str(package_paths.default_map())
    overrides = node_overrides(args, map_path)
    args.log_path = Path(args.log_dir or default_log_dir(args.record)) / 'stack.log'
    # The node processes first: their start-up (~0.5 s of imports each) is most of the time
    # to the first plan, and the monitor's imports below overlap it. The log sink catches up
    # on their first lines (rosout is transient local).
    procs = start_processes(args, overrides) if args.processes else {}

    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from mdp_planner.bringup.monitor import StackMonitor
    from mdp_planner.core.occupancy import MapLoadError
    from mdp_planner.nodes.parameters import ParameterError
    from mdp_planner.nodes.spin import IsolatedExecutors

    record = RunRecord(map=map_path, start=list(args.start), goal=list(args.goal),
                       blocker_size=args.blocker_size)
    record.set_walkers(args.walker)
    console = Console(show_progress=not args.quiet)
    console.line(f'node logs: {args.log_path}')
    # A namespace remap here applies to every node of this process, the monitor included.
    # rclpy's own SIGINT handler would shut the context down under the spinning nodes
    # (publish errors in every thread); Ctrl-C raises KeyboardInterrupt here instead, and
    # the nodes stop before the context does.
    rclpy.init(args=['--ros-args', '--params-file', args.params_file]
               + (['-r', f'__ns:={args.namespace}'] if args.namespace else [])
               + ([] if args.verbose else ['--disable-stdout-logs']),
               signal_handler_options=SignalHandlerOptions.NO)
    # Verbose runs print every line through rcutils already; the sink then only files them.
    log_sink = LogSink(args.log_path, terminal_level=1000 if args.verbose else 30)
    nodes = [log_sink]
    monitor = None
    if not args.serve:
        monitor = StackMonitor(record, blockers=args.blocker, demo_blocker=args.demo_blocker,
                               recorder=TAP_NAME if args.bag else '',
                               stack_nodes=args.nodes,
                               parameter_overrides=[Parameter('use_sim_time', value=True)])
        nodes.append(monitor)
    tap = start_tap(args, record)
    executors = IsolatedExecutors(nodes)
    executors.start()
    wall0 = time.monotonic()
    last_print = 0.0
    failure = ''
    try:
        # While the nodes are built, the threads of those already up (the sim stepping, the
        # planner taking the map) wait on the building thread for the interpreter: at the
        # default 5 ms switch interval a goal sent at launch got its plan 1.5 s after it
        # (median of 6), at 1 ms 1.2 s.
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, 0.001))
        try:
            for node in ([] if args.processes else make_nodes(args.nodes, overrides)):
                executors.add(node)
        except (MapLoadError, ParameterError) as exc:
            failure = f'a node could not start: {exc}'
            record.events.append(failure)
        finally:
            sys.setswitchinterval(switch)
        while (not failure and time.monotonic() - wall0 < args.timeout
               and not (monitor and monitor.done.is_set())):
            if monitor:
                monitor.done.wait(0.05)
            else:
                time.sleep(0.05)
            console.drain(log_sink)
            if monitor and time.monotonic() - last_print > 0.5:
                last_print = time.monotonic()
                console.progress(monitor.progress_line())
            exited = [(name, p.returncode) for name, p in procs.items()
                      if p.poll() is not None]
            if exited:
                failure = ', '.join(f'{name} exited early (exit code {code})'
                                    for name, code in exited)
                record.events.append(failure)
                break
        # Let the controller bring the robot to rest and the last messages land.
        settle = time.monotonic()
        while monitor and monitor.done.is_set() and time.monotonic() - settle < 1.0:
            time.sleep(0.05)
        if monitor and monitor.failure:
            failure = monitor.failure
        elif monitor and not monitor.done.is_set() and not failure:
            failure = f'the goal was not reached within --timeout {args.timeout:g} s'
    except KeyboardInterrupt:
        record.events.append('interrupted')
        failure = 'interrupted'
    finally:
        record.wall_time = time.monotonic() - wall0
        console.drain(log_sink)
        if monitor:
            console.end_progress(monitor.progress_line())
        executors.shutdown()
        for proc in procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        for proc in procs.values():
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        rclpy.try_shutdown()
        console.drain(log_sink)
        stop_tap(tap, args)
    return record, failure


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv=None):
    """Entry point of the ``stack`` executable; exits 0 only on success."""
    # SIGTERM shuts down as Ctrl-C does, so node processes are never left behind.
    signal.signal(signal.SIGTERM, _interrupt)
    if argv is None:
        # `ros2 run` may append ROS arguments; the stack takes its own options only.
        argv = sys.argv[1:]
        if '--ros-args' in argv:
            argv = argv[:argv.index('--ros-args')]
    args = parse_args(argv)
    record, failure = run(args)
    if args.serve:
        print(f'node logs: {args.log_path}')
        return
    print(format_table(record.summary()))
    if args.record:
        record.save(args.record)
        print(f'record written to {args.record}')
    if args.png:
        from mdp_planner.tools.render import render
        render(record, args.png)
        print(f'picture written to {args.png}')
    print(f'node logs: {args.log_path}')
    if failure and not record.success:
        print(f'failed: {failure}', file=sys.stderr, flush=True)
    sys.exit(0 if record.success else 1)


if __name__ == '__main__':
    main()
