"""Simulation benchmark: World stepping speed on real maps, sim_node, LocalNavEnv steps/s.

Three parts, in one run so that the ratios compare like with like on a busy machine:

``world``  ``config/maps/`` tb3_sandbox, depot, warehouse: the static geometry against the
           occupied cells (target: at most 5% static bodies) -- the planar engine's merged
           boxes (numpy, not pybullet bodies) and the pybullet engine's static bodies (one
           concave triangle mesh of the wall faces per map) -- and the as-fast-as-possible
           loop of sim_node (physics 100 Hz, a new command at 50 Hz, a 360-beam scan at
           10 Hz) driving a wandering robot from seeded free start poses: achieved
           real-time factor (sim s per wall s; target >= 50 on warehouse), physics steps
           and scans per second alone. Engines: ``bullet`` (pybullet: getClosestPoints +
           rayTestBatch on the wall mesh) is the anchor; ``planar`` is our exact numpy
           engine (what the stack runs); ``bullet-boxes`` is pybullet with one static body
           per merged box, the representation the mesh replaced.
``node``   sim_node itself on warehouse, ``real_time_factor`` 0 and no cap, odom, scan,
           clock and physics at config/params.yaml's rates, cmd_vel fed at 50 Hz wall:
           sim s per wall s over a few wall seconds, per engine, with no subscribers and
           with a node in the same process counting odom and scan (received per wall
           second); and pybullet with
           that listener and 3 walkers pacing 1-3 m from the robot, in its lidar's view
           (targets: RTF >= 30 without walkers, >= 15 with 3).
``env``    LocalNavEnv (24 sectors, 360 beams, difficulty ``mixed``) steps per second with
           resets included (target >= 3,000 single process): random actions and a
           go-to-target proportional controller (longer episodes), the planar engine and the
           pybullet engine as anchor; and ``gymnasium.vector.AsyncVectorEnv`` over 2
           processes (steps of all envs per second).

``--quick``: 10 s of sim per map and engine, 2 s per sim_node run, 3,000 env steps.
Results go to ``benchmarks/results/sim.json`` (``sim_quick.json`` with ``--quick``;
``--part node`` runs that part alone into ``sim_node.json``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'benchmarks' / 'results'
MAPS = ROOT / 'config' / 'maps'
sys.path.insert(0, str(ROOT))

from mdp_planner import package_paths  # noqa: E402
from mdp_planner.core.observation import command_to_action  # noqa: E402
from mdp_planner.core.occupancy import OccupancyGrid  # noqa: E402
from mdp_planner.sim.nav_env import LocalNavEnv  # noqa: E402
from mdp_planner.sim.walls import GridWalls, grid_boxes, wall_mesh  # noqa: E402
from mdp_planner.sim.world import World  # noqa: E402

MAP_NAMES = ['tb3_sandbox', 'depot', 'warehouse']
ENGINES = ['bullet', 'planar', 'bullet-boxes']  # anchor first
NODE_MAP = 'warehouse'
ROBOT_RADIUS = 0.105  # [m] World's default: sealing and boxes as World builds them
PHYSICS_DT = 0.01  # [s] 100 Hz, sim_node's default
CONTROL_DT = 0.02  # [s] 50 Hz
SCAN_EVERY = 5  # control periods per scan: 10 Hz
SEED = 0
NODE_WALKERS = 3  # walkers of the node part's walker row
WALKER_SPEED = 1.0  # [m/s]


def start_poses(grid, n, rng):
    """``n`` seeded poses in free space at least 0.3 m from obstacles."""
    cells = np.argwhere(grid.clearance() >= 0.3)
    pick = cells[rng.integers(len(cells), size=n)]
    xy = grid.cell_to_world(pick[:, ::-1])
    return [(x, y, rng.uniform(-math.pi, math.pi)) for x, y in xy]


def walker_segments(grid, start, n, rng):
    """``n`` seeded walkers ``[x0, y0, x1, y1, speed]``: free segments 1-3 m from ``start``.

    Both ends and the line between keep 0.4 m from obstacles, and the whole segment keeps
    1 m from the start, so walkers pass through the lidar's view without waiting for the
    robot circling there.
    """
    clear = grid.clearance()
    cells = np.argwhere(clear >= 0.4)
    xy = grid.cell_to_world(cells[:, ::-1])
    d = np.hypot(xy[:, 0] - start[0], xy[:, 1] - start[1])
    xy = xy[(d >= 1.0) & (d <= 3.0)]
    out = []
    while len(out) < n:
        a, b = xy[rng.integers(len(xy), size=2)]
        if not 1.0 <= np.hypot(*(b - a)) <= 3.0:
            continue
        line = a + np.linspace(0.0, 1.0, 60)[:, None] * (b - a)
        col, row = grid.world_to_cell(line).T
        near = np.hypot(line[:, 0] - start[0], line[:, 1] - start[1]).min()
        if clear[row, col].min() >= 0.4 and near >= 1.0:
            out.append([*a, *b, WALKER_SPEED])
    return out


def run_world(grid, engine, sim_seconds, bar):
    """sim_node's loop without ROS: returns build time, RTF, physics and scan rates."""
    t0 = time.perf_counter()
    if engine == 'bullet-boxes':
        world = World(None, engine='bullet', physics_dt=PHYSICS_DT)
        world.set_map(boxes=grid_boxes(grid, seal_radius=ROBOT_RADIUS))
    else:
        world = World(grid, engine=engine, physics_dt=PHYSICS_DT)
    build = time.perf_counter() - t0
    bodies = world.static_bodies
    rng = np.random.default_rng(SEED)
    poses = start_poses(grid, 5, rng)
    periods = int(round(sim_seconds / CONTROL_DT / len(poses)))
    cmds = np.column_stack([rng.uniform(0.05, 0.22, periods), rng.uniform(-1.5, 1.5, periods)])
    scans = 0
    t0 = time.perf_counter()
    for pose in poses:
        world.reset(pose)
        for k in range(periods):
            world.set_command(*cmds[k])
            world.step(CONTROL_DT)
            if k % SCAN_EVERY == 0:
                world.scan()
                scans += 1
        bar.update(1)
    wall = time.perf_counter() - t0
    sim = len(poses) * periods * CONTROL_DT
    # Scans alone, at the same poses.
    t0 = time.perf_counter()
    for pose in poses:
        world.reset(pose)
        for _ in range(40):
            world.scan()
    scan_rate = 200 / (time.perf_counter() - t0)
    out = dict(engine=engine, static_bodies=bodies, build_s=build, sim_s=sim, wall_s=wall,
               rtf=sim / wall,
               physics_steps_per_s=sim / PHYSICS_DT / wall, scans_per_s=scan_rate,
               collisions=world.collisions)
    world.close()
    return out


def run_node(engine, wall_seconds, listen=True, walkers=0):
    """sim_node's achieved real-time factor on NODE_MAP, as fast as possible, uncapped.

    With ``listen`` a node in the same process subscribes odom and scan (its callbacks
    share the interpreter with the simulation thread); without, nothing subscribes.
    ``walkers`` pace near the robot (:func:`walker_segments`).
    """
    os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    import rclpy
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import LaserScan

    from mdp_planner.nodes.sim_node import SimNode

    grid = OccupancyGrid.from_yaml(str(MAPS / f'{NODE_MAP}.yaml'))
    rng = np.random.default_rng(SEED)
    start = start_poses(grid, 1, rng)[0]
    segments = walker_segments(grid, start, walkers, rng)
    rclpy.init()
    try:
        shipped = package_paths.shipped_parameters('sim_node')
        rates = [Parameter(k, value=float(shipped[k]))
                 for k in ('odom_rate', 'scan_rate', 'clock_rate', 'physics_rate')]
        node = SimNode(parameter_overrides=rates + [
            Parameter('yaml_filename', value=str(MAPS / f'{NODE_MAP}.yaml')),
            Parameter('real_time_factor', value=0.0), Parameter('max_real_time_factor', value=0.0),
            Parameter('engine', value=engine),
            Parameter('start_pose', value=[float(v) for v in start]),
            Parameter('cmd_timeout', value=3600.0)]  # commands come at 50 Hz wall, not sim
            + ([Parameter('walkers', value=[float(v) for w in segments for v in w])]
               if segments else []))
        listener = rclpy.create_node('sim_bench_listener')
        counts = {'odom': 0, 'scan': 0}

        def count(key):
            def callback(_msg):
                counts[key] += 1
            return callback

        if listen:
            listener.create_subscription(Odometry, 'odom', count('odom'), 10)
            listener.create_subscription(LaserScan, 'scan', count('scan'),
                                         qos_profile_sensor_data)
        cmd = listener.create_publisher(Twist, 'cmd_vel', 10)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.add_node(listener)
        deadline = time.monotonic() + 30.0
        while (node.world is None or node.sim_time < 0.5) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        msg = Twist()
        msg.linear.x, msg.angular.z = 0.1, 0.3  # a circle of 0.33 m: stays in free space
        sim0, wall0 = node.sim_time, time.monotonic()
        counts.update(odom=0, scan=0)
        next_cmd = wall0
        while time.monotonic() - wall0 < wall_seconds:
            if time.monotonic() >= next_cmd:
                cmd.publish(msg)
                next_cmd += 0.02
            executor.spin_once(timeout_sec=0.005)
        wall = time.monotonic() - wall0
        sim = node.sim_time - sim0
        out = dict(engine=engine, map=NODE_MAP, listener=listen, walkers=walkers,
                   rates={r.name: r.value for r in rates},
                   walkers_waiting=int(node.world.walkers_waiting.sum()),
                   wall_s=wall, sim_s=sim, rtf=sim / wall,
                   odom_received_per_s=counts['odom'] / wall,
                   scans_received_per_s=counts['scan'] / wall,
                   collisions=node.world.collisions)
        executor.shutdown()
        listener.destroy_node()
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return out


def go_to_target(obs):
    """Turn towards the target (observation's bearing), drive when facing it."""
    bearing = math.atan2(obs[-3], obs[-4])
    return command_to_action(0.22 if abs(bearing) < 0.3 else 0.0,
                             float(np.clip(2.0 * bearing, -2.84, 2.84)))


def run_env(engine, policy, steps):
    """Single-process LocalNavEnv steps per second, resets included."""
    env = LocalNavEnv(difficulty='mixed', engine=engine)
    rng = np.random.default_rng(SEED)
    obs, _ = env.reset(seed=SEED)
    episodes = successes = collisions = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        action = rng.uniform(-1, 1, 2) if policy == 'random' else go_to_target(obs)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            episodes += 1
            successes += info['is_success']
            collisions += info['collision']
            obs, _ = env.reset()
    wall = time.perf_counter() - t0
    env.close()
    return dict(engine=engine, policy=policy, steps=steps, steps_per_s=steps / wall,
                episodes=episodes, success_rate=successes / max(episodes, 1),
                collision_rate=collisions / max(episodes, 1))


def run_vector(steps, n_envs=2):
    """Steps per second (all envs) of an AsyncVectorEnv over ``n_envs`` processes."""
    import gymnasium as gym
    envs = gym.vector.AsyncVectorEnv([lambda: LocalNavEnv(difficulty='mixed')] * n_envs)
    envs.reset(seed=SEED)
    envs.action_space.seed(SEED)
    calls = steps // n_envs
    t0 = time.perf_counter()
    for _ in range(calls):
        envs.step(envs.action_space.sample())
    wall = time.perf_counter() - t0
    envs.close()
    return dict(n_envs=n_envs, steps=calls * n_envs, steps_per_s=calls * n_envs / wall)


def print_tables(res):
    """The tables of the README (of the parts that ran)."""
    if res['maps']:
        print_world_tables(res)
    if res['node']:
        print_node_table(res)
    if res['env']:
        print_env_table(res)


def print_world_tables(res):
    """Static geometry and the World loop, per map and engine."""
    print('Static geometry (blocked = occupied + unknown + map edge + sealed pockets)')
    print(f"{'map':<12}{'cells':>9}{'occupied':>9}{'blocked':>9}{'planar boxes':>14}"
          f"{'pybullet bodies':>17}{'walls':>7}{'triangles':>10}{'mesh s':>7}")
    for m in res['maps']:
        occ = m['occupied']
        print(f"{m['map']:<12}{m['cells']:>9}{occ:>9}{m['blocked']:>9}"
              f"{m['boxes']:>6} ({100 * m['boxes'] / occ:4.1f}%)"
              f"{m['bullet_bodies']:>7} ({100 * m['bullet_bodies'] / occ:5.2f}%)"
              f"{m['wall_segments']:>7}{m['triangles']:>10}{m['mesh_s']:>7.2f}")
    print()
    print('As-fast-as-possible World loop: physics 100 Hz, command 50 Hz, 360-beam scan 10 Hz '
          '(RTF = sim s / wall s)')
    print(f"{'map':<12}{'engine':<13}{'bodies':>7}{'build s':>8}{'RTF':>7}{'steps/s':>9}"
          f"{'scans/s':>9}{'RTF vs bullet':>15}")
    for m in res['maps']:
        base = m['runs'][0]['rtf']
        for r in m['runs']:
            bodies = r['static_bodies'] if r['engine'] != 'planar' else '-'
            print(f"{m['map']:<12}{r['engine']:<13}{bodies:>7}{r['build_s']:>8.2f}"
                  f"{r['rtf']:>7.0f}{r['physics_steps_per_s']:>9.0f}{r['scans_per_s']:>9.0f}"
                  f"{r['rtf'] / base:>14.1f}x")
    print()


def print_node_table(res):
    """sim_node's uncapped real-time factor."""
    r0 = res['node'][0]
    print(f"sim_node on {r0['map']}, real_time_factor 0 (uncapped), odom "
          f"{r0['rates']['odom_rate']:.0f} Hz, scan {r0['rates']['scan_rate']:.0f} Hz, clock "
          f"{r0['rates']['clock_rate']:.0f} Hz (sim; config/params.yaml)")
    print(f"{'engine':<10}{'subscribers':<26}{'walkers':>8}{'RTF':>6}{'odom/s':>8}"
          f"{'scans/s':>9}{'wall s':>8}")
    for r in res['node']:
        who = 'odom + scan, same process' if r['listener'] else 'none'
        got = (f"{r['odom_received_per_s']:>8.0f}{r['scans_received_per_s']:>9.0f}"
               if r['listener'] else f"{'-':>8}{'-':>9}")
        print(f"{r['engine']:<10}{who:<26}{r.get('walkers', 0):>8}{r['rtf']:>6.0f}{got}"
              f"{r['wall_s']:>8.1f}")
    print()


def print_env_table(res):
    """Steps per second of LocalNavEnv."""
    print('LocalNavEnv (24 sectors, 360 beams, mixed scenes), steps/s with resets')
    print(f"{'setting':<34}{'steps/s':>9}{'episodes':>9}{'success':>8}{'vs bullet':>10}")
    base = {r['policy']: r['steps_per_s'] for r in res['env'] if r['engine'] == 'bullet'}
    for r in res['env']:
        label = f"1 process, {r['engine']}, {r['policy']}"
        print(f"{label:<34}{r['steps_per_s']:>9.0f}{r['episodes']:>9}"
              f"{100 * r['success_rate']:>7.0f}%{r['steps_per_s'] / base[r['policy']]:>9.1f}x")
    v = res['vector']
    print(f"{'AsyncVectorEnv, %d processes' % v['n_envs']:<34}{v['steps_per_s']:>9.0f}")


def main():
    """Run the parts and print their tables."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true', help='a small configuration (a minute)')
    p.add_argument('--part', choices=('all', 'world', 'node', 'env'), default='all',
                   help='run one part alone (its results go to sim_<part>.json)')
    args = p.parse_args()
    parts = {'world', 'node', 'env'} if args.part == 'all' else {args.part}
    sim_seconds = 10.0 if args.quick else 60.0
    node_seconds = 2.0 if args.quick else 5.0
    env_steps = 3000 if args.quick else 20000
    res = dict(quick=args.quick, machine=platform.platform(), python=platform.python_version(),
               maps=[], node=[], env=[])
    total = (len(MAP_NAMES) * len(ENGINES) * 5 * ('world' in parts) + 5 * ('node' in parts)
             + 5 * ('env' in parts))
    with tqdm(total=total, file=sys.stderr) as bar:
        for name in MAP_NAMES if 'world' in parts else []:
            grid = OccupancyGrid.from_yaml(str(MAPS / f'{name}.yaml'))
            t0 = time.perf_counter()
            boxes = grid_boxes(grid, seal_radius=ROBOT_RADIUS)  # what World builds
            merge = time.perf_counter() - t0
            t0 = time.perf_counter()
            walls = GridWalls(grid, seal_radius=ROBOT_RADIUS)
            _, indices = wall_mesh(walls.segments, 0.5)
            mesh = time.perf_counter() - t0
            entry = dict(map=name, cells=int(grid.data.size),
                         occupied=int(np.count_nonzero(grid.data >= 65)),
                         blocked=int(np.count_nonzero(grid.blocked())), boxes=len(boxes),
                         merge_s=merge, wall_segments=len(walls.segments),
                         triangles=len(indices) // 3, mesh_s=mesh, runs=[])
            for engine in ENGINES:
                bar.set_description(f'{name} {engine}')
                entry['runs'].append(run_world(grid, engine, sim_seconds, bar))
            entry['bullet_bodies'] = entry['runs'][0]['static_bodies']
            res['maps'].append(entry)
        node_runs = [(engine, listen, 0) for listen in (False, True)
                     for engine in ('planar', 'bullet')] + [('bullet', True, NODE_WALKERS)]
        for engine, listen, walkers in node_runs if 'node' in parts else []:
            bar.set_description(f'sim_node {engine}, {walkers} walkers')
            res['node'].append(run_node(engine, node_seconds, listen, walkers))
            bar.update(1)
        # LocalNavEnv builds its own worlds.
        for engine in ('bullet', 'planar') if 'env' in parts else []:
            for policy in ('random', 'go_to_target'):
                bar.set_description(f'env {engine} {policy}')
                steps = env_steps if engine == 'planar' else env_steps // 4
                res['env'].append(run_env(engine, policy, steps))
                bar.update(1)
        if 'env' in parts:
            bar.set_description('vector env')
            res['vector'] = run_vector(env_steps)
            bar.update(1)
    RESULTS.mkdir(parents=True, exist_ok=True)
    name = 'sim' if args.part == 'all' else f'sim_{args.part}'
    out = RESULTS / (f'{name}_quick.json' if args.quick else f'{name}.json')
    out.write_text(json.dumps(res, indent=1))
    print_tables(res)
    print(f'\nwritten {out.relative_to(ROOT)}')


if __name__ == '__main__':
    main()
