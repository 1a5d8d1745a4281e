"""Global planner benchmark: search speed, ROS latency, PSO, smoothed path length.

Four parts, each compared side by side in one run against its anchor:

1. search: single-pair Dijkstra and A* on kNN roadmaps (k = 10, build_prm on an open
   square) of 1k / 10k / 100k nodes, against networkx ``dijkstra_path`` / ``astar_path``,
   scipy.sparse.csgraph's Dijkstra (one source, no early exit) and a textbook heap loop,
   same graph and same queries; plus the full query at 10k nodes (attach start and goal,
   search, extract the path) against OMPL's PRM query on its own 10k-milestone roadmap,
   held fixed during the queries (only each query's start and goal join it).
2. ros: goal_pose -> plan latency through ROS (planner_node in this process, a separate
   node publishing goals and timing the plan's arrival), p50 / p99 over 200 goals on
   depot (5k-node roadmap) and warehouse (20k-node roadmap); beside it the ``get_plan``
   service (nav_msgs/srv/GetPlan) round trip and the ``compute_path_to_pose`` action
   (nav2_msgs, send goal -> result) from the same client node, 200 requests each.
3. pso: our PSO against pyswarms ``GlobalBestPSO`` at equal evaluations (same swarm,
   same iterations, same weights) on f(x, y) = x^2 + y^2 + 1 and a 30-D sphere.
4. smoothing: roadmap plan length (none / shortcut / PSO) over the 8-connected grid
   optimum between the same cells, 500 queries on depot.

Prints tables on stdout (progress on stderr) and writes benchmarks/results/planner.json
(``--out`` another file). ``--quick`` runs a smaller configuration in a minute or two.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MAPS = ROOT / 'config' / 'maps'
os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

from mdp_planner.core import pso  # noqa: E402
from mdp_planner.core.global_planner import GlobalPlanner, PlanSettings  # noqa: E402
from mdp_planner.core.graph import Graph, attach  # noqa: E402
from mdp_planner.core.occupancy import OccupancyGrid  # noqa: E402
from mdp_planner.core.roadmap import build_prm  # noqa: E402
from mdp_planner.core.search import astar, dijkstra, dijkstra_heap, shortest_path  # noqa: E402

K = 10
RADIUS = 0.2  # [m]
SEED = 0


def bar(total, desc):
    """A progress bar on stderr."""
    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False)


def open_square(n):
    """An obstacle-free map sized for about 40 milestones per square metre."""
    side = max(40, int(math.ceil(math.sqrt(n / 40.0) / 0.05)))
    return OccupancyGrid(np.zeros((side, side), np.int8), 0.05)


def timed(fn, items):
    """Mean seconds per call of ``fn(*item)`` and the results."""
    out = []
    t0 = time.perf_counter()
    for item in items:
        out.append(fn(*item))
    return (time.perf_counter() - t0) / max(len(items), 1), out


# ---------------------------------------------------------------------- 1. search
def part_search(cfg):
    """Single-pair Dijkstra and A* against networkx, csgraph and a heap loop."""
    import networkx as nx
    from scipy.sparse import csgraph
    rows = []
    for n in cfg['sizes']:
        grid = open_square(n)
        rm = build_prm(grid, n, k=K, robot_radius=0.0, seed=SEED)
        g = Graph.from_roadmap(rm)
        labels = rm.components()
        ids = np.flatnonzero(labels == np.bincount(labels).argmax())
        rng = np.random.default_rng(SEED + n)
        q = rng.choice(ids, (cfg['queries'], 2)).tolist()
        nq = q[:cfg['nx_queries'][n]]
        progress = bar(6, f'search {n}')
        dij_s, dij = timed(lambda s, t: dijkstra(g, s, t), q)
        progress.update()
        ast_s, ast = timed(lambda s, t: astar(g, s, t), q)
        progress.update()
        base = rm.csr()

        def scipy_query(s, t):
            dist, pred = csgraph.dijkstra(base, directed=True, indices=s,
                                          return_predecessors=True)
            path = [t]
            while path[-1] != s:
                path.append(int(pred[path[-1]]))
            return dist[t]
        cs_s, cs = timed(scipy_query, q[:cfg['scipy_queries']])
        progress.update()
        heap_s, heap = timed(lambda s, t: dijkstra_heap(g, s, t), nq)
        progress.update()
        ref = nx.Graph()
        ref.add_weighted_edges_from(zip(rm.edges[:, 0].tolist(), rm.edges[:, 1].tolist(),
                                        rm.lengths.tolist()))
        pts = rm.nodes

        def euclid(a, b):
            return math.hypot(pts[a, 0] - pts[b, 0], pts[a, 1] - pts[b, 1])

        def nx_path_cost(path):
            return sum(ref[a][b]['weight'] for a, b in zip(path[:-1], path[1:]))
        nx_s, nxp = timed(lambda s, t: nx.dijkstra_path(ref, s, t), nq)
        progress.update()
        nxa_s, nxa = timed(lambda s, t: nx.astar_path(ref, s, t, heuristic=euclid), nq)
        progress.update()
        progress.close()
        want = np.array([nx_path_cost(p) for p in nxp])
        agree = bool(np.allclose([r.cost for r in dij[:len(nq)]], want)
                     and np.allclose([r.cost for r in ast[:len(nq)]], want)
                     and np.allclose([nx_path_cost(p) for p in nxa], want)
                     and np.allclose([r.cost for r in heap], want)
                     and np.allclose(cs, [r.cost for r in dij[:len(cs)]]))
        rows.append(dict(nodes=n, edges=rm.n_edges, queries=len(q), nx_queries=len(nq),
                         ours_dijkstra_ms=dij_s * 1e3, ours_astar_ms=ast_s * 1e3,
                         csgraph_ms=cs_s * 1e3, heap_ms=heap_s * 1e3, nx_dijkstra_ms=nx_s * 1e3,
                         nx_astar_ms=nxa_s * 1e3, costs_agree=agree))
    return rows


def part_full_query(cfg):
    """Attach start and goal, search, extract the path, at 10k nodes; OMPL's PRM query."""
    n = 10000
    grid = open_square(n)
    rm = build_prm(grid, n, k=K, robot_radius=0.0, seed=SEED)
    g = Graph.from_roadmap(rm)
    lo, hi = np.array(grid.bounds()[:2]), np.array(grid.bounds()[2:])
    rng = np.random.default_rng(SEED)
    pairs = lo + rng.random((cfg['full_queries'], 2, 2)) * (hi - lo)
    free = grid.segments_free
    times = []
    ok = 0
    for s, t in tqdm(pairs, desc='full query', file=sys.stderr, leave=False):
        t0 = time.perf_counter()
        a = attach(g, s, free, K)
        b = attach(g, t, free, K)
        r = shortest_path(g, a, b, 'dijkstra')
        pts = r.points
        times.append(time.perf_counter() - t0)
        ok += bool(r.found and len(pts) >= 2)
    ompl = ompl_query_ms(grid, n, pairs[:cfg['ompl_queries']])
    return dict(nodes=n, queries=len(pairs), found=ok,
                ours_p50_ms=float(np.median(times) * 1e3),
                ours_mean_ms=float(np.mean(times) * 1e3), **ompl)


def ompl_query_ms(grid, n, pairs):
    """OMPL PRM grown to n milestones (C++ all-valid checker), then timed queries on it.

    ``PRM::solve`` grows the roadmap in the calling thread while a second thread searches
    for a solution, so timing plain ``solve()`` calls lets the roadmap grow with every
    query (here by up to a few hundred milestones each), and later queries search a larger
    graph than ours. After the growth phase the valid-state sampler is switched off: growRoadmap
    then finds no sample and adds nothing, so each ``solve()`` only adds its own start and
    goal milestones, connects them (k nearest, motion-checked) and runs its A* - the same
    work as our full query, on a roadmap of the same size. The milestone count is checked
    to grow by exactly two per query.
    """
    import ompl.base as ob
    import ompl.geometric as og
    import ompl.util as ou

    class GatedSampler(ob.ValidStateSampler):
        """Uniform valid-state sampling while ``on``; no state at all once it is off."""

        on = True

        def __init__(self, si):
            super().__init__(si)
            self.inner = ob.UniformValidStateSampler(si)

        def sample(self, state):
            return GatedSampler.on and self.inner.sample(state)

        def sampleNear(self, state, near, distance):
            return GatedSampler.on and self.inner.sampleNear(state, near, distance)

    ou.RNG.setSeed(SEED + 1)
    ou.setLogLevel(ou.LOG_WARN)
    x0, y0, x1, y1 = grid.bounds()
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, x0)
    bounds.setHigh(0, x1)
    bounds.setLow(1, y0)
    bounds.setHigh(1, y1)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(ob.AllValidStateValidityChecker(si))
    samplers = []  # PRM keeps a C++ reference; the Python object must outlive it

    def alloc(si_):
        samplers.append(GatedSampler(si_))
        return samplers[-1]
    si.setValidStateSamplerAllocator(alloc)
    si.setup()
    pdef = ob.ProblemDefinition(si)
    objective = ob.PathLengthOptimizationObjective(si)
    objective.setCostThreshold(ob.Cost(math.inf))  # the first solution satisfies it
    pdef.setOptimizationObjective(objective)
    planner = og.PRM(si)
    planner.setProblemDefinition(pdef)
    planner.setMaxNearestNeighbors(K)
    planner.setup()
    planner.growRoadmapPtc(ob.PlannerTerminationCondition(
        lambda: planner.milestoneCount() >= n))
    GatedSampler.on = False
    before = int(planner.milestoneCount())
    times = []
    found = 0
    for s_xy, g_xy in pairs:
        s, g = space.allocState(), space.allocState()
        s[0], s[1] = float(s_xy[0]), float(s_xy[1])
        g[0], g[1] = float(g_xy[0]), float(g_xy[1])
        planner.clearQuery()
        pdef.clearSolutionPaths()
        pdef.setStartAndGoalStates(s, g)
        t0 = time.perf_counter()
        planner.solve(ob.timedPlannerTerminationCondition(2.0))
        times.append(time.perf_counter() - t0)
        found += bool(pdef.hasExactSolution())
    after = int(planner.milestoneCount())
    if after != before + 2 * len(pairs):
        raise RuntimeError(f'OMPL roadmap grew during the queries: {before} -> {after}')
    return dict(ompl_queries=len(times), ompl_found=found,
                ompl_p50_ms=float(np.median(times) * 1e3),
                ompl_mean_ms=float(np.mean(times) * 1e3),
                ompl_milestones_before=before, ompl_milestones_after=after)


# ---------------------------------------------------------------------- 2. ROS latency
def part_ros(cfg):
    """Goal-to-plan latency through ROS on depot and warehouse."""
    import rclpy
    rclpy.init()
    try:
        return [row for name, n in (('depot', 5000), ('warehouse', 20000))
                for row in ros_latency(name, n, cfg['goals'], cfg['plan_requests'])]
    finally:
        rclpy.try_shutdown()


def latency_row(name, rm, interface, lat, empty):
    """One latency table row: ``lat`` [s] per request (NaN: no answer)."""
    lat = np.array(lat) * 1e3
    ok = np.isfinite(lat)
    return dict(map=name, interface=interface, roadmap_nodes=rm.n_nodes, goals=len(lat),
                answered=int(ok.sum()), empty_plans=int(empty),
                p50_ms=float(np.percentile(lat[ok], 50)),
                p99_ms=float(np.percentile(lat[ok], 99)), max_ms=float(lat[ok].max()))


def ros_latency(name, n_nodes, n_goals, n_requests):
    """Run planner_node on map ``name``; time goal_pose -> plan and on-request round trips.

    ``n_goals`` goals, then ``n_requests`` get_plan requests and as many
    compute_path_to_pose goals (when nav2_msgs imports); one row for each interface.
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
    from nav_msgs.msg import Odometry, Path as PathMsg
    from nav_msgs.srv import GetPlan
    from rclpy.parameter import Parameter
    from visualization_msgs.msg import MarkerArray

    from mdp_planner.nodes.conversions import grid_to_msg, roadmap_to_markers
    from mdp_planner.nodes.planner_node import PlannerNode
    from mdp_planner.nodes.qos import LATCHED, RELIABLE
    from mdp_planner.nodes.spin import IsolatedExecutors

    grid = OccupancyGrid.from_yaml(str(MAPS / f'{name}.yaml'))
    rm = build_prm(grid, n_nodes, k=K, robot_radius=RADIUS, seed=SEED)
    labels = rm.components()
    ids = np.flatnonzero(labels == np.bincount(labels).argmax())
    rng = np.random.default_rng(SEED)
    inflated = grid.inflate(RADIUS)
    # The offset moves a node's point off the node; a few such points leave inflated free
    # space, so draw from a seeded permutation until exactly n_goals + 1 (start) are free.
    cand = rm.nodes[rng.permutation(ids)] + 0.005
    goals = cand[inflated.is_free(cand)][:max(n_goals, n_requests) + 1]
    if len(goals) < max(n_goals, n_requests) + 1:
        raise RuntimeError(f'{name}: only {len(goals)} free goals on the roadmap')
    start = goals[0]
    requests = goals[1:n_requests + 1]
    goals = goals[1:n_goals + 1]
    # The map-frame pose from amcl_pose (the pip-only set-up's source; a distro's TF too).
    planner = PlannerNode(parameter_overrides=[Parameter('pose_source', value='topic')])
    io = rclpy.create_node('planner_bench_io')
    got = threading.Event()
    arrivals = []

    def on_plan(msg):
        arrivals.append((time.perf_counter(), len(msg.poses)))
        got.set()
    io.create_subscription(PathMsg, 'plan', on_plan, LATCHED)
    map_pub = io.create_publisher(OccupancyGridMsg, 'map', LATCHED)
    rm_pub = io.create_publisher(MarkerArray, 'roadmap', LATCHED)
    odom_pub = io.create_publisher(Odometry, 'odom', RELIABLE)
    amcl_pub = io.create_publisher(PoseWithCovarianceStamped, 'amcl_pose', LATCHED)
    goal_pub = io.create_publisher(PoseStamped, 'goal_pose', RELIABLE)
    client = io.create_client(GetPlan, 'get_plan')
    action = compute_path_client(io)
    executors = IsolatedExecutors([planner, io])  # as the stack runs them in one process
    executors.start()
    try:
        deadline = time.monotonic() + 30
        while (goal_pub.get_subscription_count() == 0 or odom_pub.get_subscription_count() == 0
               or planner.plan_pub.get_subscription_count() == 0
               or not client.service_is_ready()
               or (action is not None and not action.server_is_ready())):
            if time.monotonic() > deadline:
                raise RuntimeError('discovery timed out')
            time.sleep(0.01)
        stamp = io.get_clock().now().to_msg()
        map_pub.publish(grid_to_msg(grid, 'map', stamp))
        rm_pub.publish(roadmap_to_markers(rm.nodes, rm.edges, 'map', stamp))
        # The robot at the start: amcl_pose in map, odometry (identity map -> odom) in odom.
        odom, fix = Odometry(), PoseWithCovarianceStamped()
        odom.header.frame_id, fix.header.frame_id = 'odom', 'map'
        for pose in (odom.pose.pose, fix.pose.pose):
            pose.position.x, pose.position.y = map(float, start)
            pose.orientation.w = 1.0
        while planner.planner._gen['roadmap'] == 0 or planner.localization.pose() is None:
            odom.header.stamp = fix.header.stamp = io.get_clock().now().to_msg()
            odom_pub.publish(odom)
            amcl_pub.publish(fix)
            time.sleep(0.05)

        def pose(xy):
            msg = PoseStamped()
            msg.header.frame_id = 'map'
            msg.header.stamp = io.get_clock().now().to_msg()
            msg.pose.position.x, msg.pose.position.y = map(float, xy)
            msg.pose.orientation.w = 1.0
            return msg

        def send(xy):
            msg = pose(xy)
            got.clear()
            t0 = time.perf_counter()
            goal_pub.publish(msg)
            ok = got.wait(10.0)
            return (arrivals[-1][0] - t0) if ok else math.nan, arrivals[-1][1] if ok else 0
        send(goals[-1] - 0.01)  # warm-up: the first plan builds the graph and caches
        lat, empty = [], 0
        for xy in tqdm(goals, desc=f'ros {name}', file=sys.stderr, leave=False):
            dt, poses = send(xy)
            lat.append(dt)
            empty += poses == 0
        rows = [latency_row(name, rm, 'goal_pose', lat, empty)]

        def call(xy):
            # From the start pose, as the goals above plan from the odometry pose.
            done = threading.Event()
            t0 = time.perf_counter()
            future = client.call_async(GetPlan.Request(start=pose(start), goal=pose(xy)))
            future.add_done_callback(lambda _: done.set())
            ok = done.wait(10.0)
            dt = time.perf_counter() - t0
            return (dt, len(future.result().plan.poses)) if ok else (math.nan, 0)
        call(requests[-1] - 0.01)  # warm-up
        lat, empty = [], 0
        for xy in tqdm(requests, desc=f'get_plan {name}', file=sys.stderr, leave=False):
            dt, poses = call(xy)
            lat.append(dt)
            empty += poses == 0
        rows.append(latency_row(name, rm, 'get_plan', lat, empty))
        if action is not None:
            rows.append(action_latency(name, rm, action, pose(start), [pose(xy) for xy in
                                                                       requests]))
    finally:
        executors.shutdown()
    return rows


def compute_path_client(node):
    """An ActionClient for compute_path_to_pose on ``node``; None without nav2_msgs."""
    try:
        from nav2_msgs.action import ComputePathToPose
    except ImportError as exc:
        print(f'compute_path_to_pose not timed: nav2_msgs cannot be imported ({exc})',
              file=sys.stderr)
        return None
    from rclpy.action import ActionClient
    return ActionClient(node, ComputePathToPose, 'compute_path_to_pose')


def action_latency(name, rm, action, start, goals):
    """One row: compute_path_to_pose from ``start`` to each goal, send -> result [s]."""
    from nav2_msgs.action import ComputePathToPose

    def call(goal):
        done, answer = threading.Event(), []

        def on_result(future):
            answer.append(future.result().result)
            done.set()

        def on_accepted(future):
            handle = future.result()
            if handle.accepted:
                handle.get_result_async().add_done_callback(on_result)
            else:
                done.set()
        t0 = time.perf_counter()
        action.send_goal_async(ComputePathToPose.Goal(
            goal=goal, start=start, use_start=True)).add_done_callback(on_accepted)
        ok = done.wait(10.0) and answer
        dt = time.perf_counter() - t0
        return (dt, len(answer[0].path.poses)) if ok else (math.nan, 0)
    call(goals[-1])  # warm-up
    lat, empty = [], 0
    for goal in tqdm(goals, desc=f'compute_path_to_pose {name}', file=sys.stderr,
                     leave=False):
        dt, poses = call(goal)
        lat.append(dt)
        empty += poses == 0
    return latency_row(name, rm, 'compute_path_to_pose', lat, empty)


# ---------------------------------------------------------------------- 3. PSO
def part_pso(cfg):
    """Our PSO against pyswarms GlobalBestPSO at equal evaluations."""
    import logging

    import pyswarms
    logging.getLogger('pyswarms').setLevel(logging.ERROR)

    def seed_f(x):
        return x[:, 0] ** 2 + x[:, 1] ** 2 + 1.0

    def sphere(x):
        return np.sum(x * x, axis=1)

    rows = []
    for name, f, dim, particles, iters, half, best in (
            ('x^2+y^2+1', seed_f, 2, 30, 100, 10.0, 1.0),
            ('sphere 30-D', sphere, 30, 50, cfg['sphere_iters'], 5.0, 0.0)):
        lo, hi = -half * np.ones(dim), half * np.ones(dim)
        ours_t, ours_f, ps_t, ps_f = [], [], [], []
        for seed in tqdm(range(cfg['pso_repeats']), desc=f'pso {name}', file=sys.stderr,
                         leave=False):
            t0 = time.perf_counter()
            _, fx, _ = pso.minimize(f, (lo, hi), particles, iters, seed)
            ours_t.append(time.perf_counter() - t0)
            ours_f.append(fx)
            np.random.seed(seed)
            opt = pyswarms.single.GlobalBestPSO(
                n_particles=particles, dimensions=dim, bounds=(lo, hi),
                options={'w': pso.W, 'c1': pso.C1, 'c2': pso.C2})
            t0 = time.perf_counter()
            fx, _ = opt.optimize(f, iters=iters, verbose=False)
            ps_t.append(time.perf_counter() - t0)
            ps_f.append(fx)
        rows.append(dict(problem=name, dim=dim, particles=particles, iters=iters, optimum=best,
                         evaluations=particles * iters, repeats=cfg['pso_repeats'],
                         ours_ms=float(np.median(ours_t) * 1e3),
                         pyswarms_ms=float(np.median(ps_t) * 1e3),
                         ours_cost_median=float(np.median(ours_f)),
                         pyswarms_cost_median=float(np.median(ps_f)),
                         ours_cost_worst=float(np.max(ours_f)),
                         pyswarms_cost_worst=float(np.max(ps_f))))
    return rows


# ---------------------------------------------------------------------- 4. smoothing
def part_smoothing(cfg):
    """Plan length over the 8-connected grid optimum for each smoothing method."""
    name = 'depot'
    grid = OccupancyGrid.from_yaml(str(MAPS / f'{name}.yaml'))
    planner = GlobalPlanner()
    planner.set_map(grid)
    planner.set_roadmap(build_prm(grid, 5000, k=K, robot_radius=RADIUS, seed=SEED))
    base = PlanSettings()
    gg = planner.grid_graph(base)
    cgrid = planner.collision_grid(base)
    labels = gg.components()
    big = np.flatnonzero(labels == np.bincount(labels).argmax())
    rng = np.random.default_rng(SEED)
    methods = ('none', 'shortcut', 'pso')
    ratios = {m: [] for m in methods}
    times = {m: [] for m in methods}
    failed = 0
    progress = bar(cfg['smooth_queries'], 'smoothing')
    while progress.n < cfg['smooth_queries']:
        a, b = rng.choice(big, 2, replace=False)
        opt = dijkstra(gg, int(a), int(b)).cost
        if opt < 1.0:
            continue  # a metre at least, so the ratio measures a route
        pa, pb = gg.coords[[a, b]]
        plans = {}
        for m in methods:
            t0 = time.perf_counter()
            plans[m] = planner.plan(pa, pb, PlanSettings(smoothing=m))
            times[m].append(time.perf_counter() - t0)
        if not all(p.ok for p in plans.values()):
            failed += 1
            continue
        for m in methods:
            assert cgrid.segments_free(plans[m].points[:-1], plans[m].points[1:]).all()
            ratios[m].append(plans[m].length / opt)
        progress.update()
    progress.close()
    return dict(map=name, roadmap_nodes=5000, queries=cfg['smooth_queries'],
                roadmap_failures=failed,
                **{f'{m}_median': float(np.median(ratios[m])) for m in methods},
                **{f'{m}_p90': float(np.percentile(ratios[m], 90)) for m in methods},
                **{f'{m}_ms': float(np.median(times[m]) * 1e3) for m in methods})


# ---------------------------------------------------------------------- output
def print_tables(res):
    """Print every part's table."""
    if 'search' in res:
        print('Single-pair search on kNN roadmaps (k = 10, open square), mean ms per query,'
              ' same graph and queries for all')
        print(f"{'nodes':>7}{'edges':>8}{'ours Dij':>10}{'ours A*':>9}{'csgraph':>9}"
              f"{'heap':>8}{'nx Dij':>9}{'nx A*':>8}{'nxDij/ours':>12}{'nxA*/ours':>11}"
              f"{'csg/ours':>10}{'agree':>7}")
        for r in res['search']:
            print(f"{r['nodes']:>7}{r['edges']:>8}{r['ours_dijkstra_ms']:>10.2f}"
                  f"{r['ours_astar_ms']:>9.2f}{r['csgraph_ms']:>9.2f}{r['heap_ms']:>8.1f}"
                  f"{r['nx_dijkstra_ms']:>9.1f}{r['nx_astar_ms']:>8.1f}"
                  f"{r['nx_dijkstra_ms'] / r['ours_dijkstra_ms']:>11.1f}x"
                  f"{r['nx_astar_ms'] / r['ours_astar_ms']:>10.1f}x"
                  f"{r['csgraph_ms'] / r['ours_dijkstra_ms']:>9.1f}x"
                  f"{'yes' if r['costs_agree'] else 'NO':>7}")
        print()
    if 'full_query' in res:
        f = res['full_query']
        print(f"Full query at {f['nodes']} nodes (attach start + goal, Dijkstra, path): "
              f"p50 {f['ours_p50_ms']:.2f} ms, mean {f['ours_mean_ms']:.2f} ms "
              f"({f['found']}/{f['queries']} found); OMPL PRM solve() on its fixed "
              f"{f['ompl_milestones_before']}-milestone roadmap: "
              f"p50 {f['ompl_p50_ms']:.2f} ms, mean {f['ompl_mean_ms']:.2f} ms "
              f"({f['ompl_found']}/{f['ompl_queries']} found) "
              f"-> OMPL/ours {f['ompl_p50_ms'] / f['ours_p50_ms']:.2f}x at p50")
        print()
    if 'ros' in res:
        print('Latency through ROS (planner_node defaults: dijkstra, shortcut): goal_pose '
              '-> latched plan, the get_plan service round trip, and the '
              'compute_path_to_pose action (send goal -> result)')
        print(f"{'map':<10}{'interface':<21}{'roadmap':>8}{'answered':>10}{'p50 ms':>9}"
              f"{'p99 ms':>9}{'max ms':>9}{'empty':>7}")
        for r in res['ros']:
            print(f"{r['map']:<10}{r.get('interface', 'goal_pose'):<21}{r['roadmap_nodes']:>8}"
                  f"{r['answered']:>6}/{r['goals']:<3}"
                  f"{r['p50_ms']:>9.1f}{r['p99_ms']:>9.1f}{r['max_ms']:>9.1f}"
                  f"{r['empty_plans']:>7}")
        print()
    if 'pso' in res:
        print('PSO vs pyswarms GlobalBestPSO, equal evaluations and weights '
              '(w 0.7298, c1 = c2 = 1.49618); median ms over seeds')
        print(f"{'problem':<13}{'evals':>7}{'ours ms':>9}{'pyswarms ms':>13}{'speed-up':>10}"
              f"{'ours f - f*':>13}{'pyswarms f - f*':>17}  (median over seeds)")
        for r in res['pso']:
            print(f"{r['problem']:<13}{r['evaluations']:>7}{r['ours_ms']:>9.2f}"
                  f"{r['pyswarms_ms']:>13.2f}{r['pyswarms_ms'] / r['ours_ms']:>9.1f}x"
                  f"{r['ours_cost_median'] - r['optimum']:>13.2e}"
                  f"{r['pyswarms_cost_median'] - r['optimum']:>17.2e}")
        print()
    if 'smoothing' in res:
        s = res['smoothing']
        print(f"Plan length / 8-connected grid optimum, {s['queries']} queries on {s['map']} "
              f"({s['roadmap_nodes']}-node roadmap; {s['roadmap_failures']} queries skipped "
              f"where the roadmap found no route)")
        print(f"{'smoothing':<10}{'median':>8}{'p90':>8}{'plan ms (p50)':>15}")
        for m in ('none', 'shortcut', 'pso'):
            print(f"{m:<10}{s[f'{m}_median']:>8.3f}{s[f'{m}_p90']:>8.3f}"
                  f"{s[f'{m}_ms']:>15.1f}")


def main():
    """Run the benchmark parts (all by default) and write the JSON results."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true', help='small configuration (1-2 minutes)')
    parts = {'search': part_search, 'full_query': part_full_query, 'ros': part_ros,
             'pso': part_pso, 'smoothing': part_smoothing}
    p.add_argument('--parts', nargs='+', default=list(parts), choices=list(parts))
    p.add_argument('--out', type=Path, default=ROOT / 'benchmarks' / 'results' / 'planner.json',
                   help='JSON results file (default: benchmarks/results/planner.json)')
    args = p.parse_args()
    if args.quick:
        cfg = dict(sizes=(1000, 10000, 100000), queries=60, scipy_queries=20,
                   nx_queries={1000: 20, 10000: 10, 100000: 3}, full_queries=100,
                   ompl_queries=30, goals=50, plan_requests=200, sphere_iters=300,
                   pso_repeats=3, smooth_queries=100)
    else:
        cfg = dict(sizes=(1000, 10000, 100000), queries=300, scipy_queries=60,
                   nx_queries={1000: 100, 10000: 40, 100000: 12}, full_queries=500,
                   ompl_queries=100, goals=200, plan_requests=200, sphere_iters=1000,
                   pso_repeats=10, smooth_queries=500)
    res = {'quick': args.quick, 'config': {k: (v if not isinstance(v, dict) else
                                               {str(a): b for a, b in v.items()})
                                           for k, v in cfg.items()}}
    if set(args.parts) != set(parts) and args.out.exists():
        # Some parts only: the others keep their saved results (of the same configuration).
        saved = json.loads(args.out.read_text())
        if saved.get('quick') == args.quick:
            res = {**saved, **res}
    for name in args.parts:
        res[name] = parts[name](cfg)
    print_tables(res)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + '\n')


if __name__ == '__main__':
    main()
