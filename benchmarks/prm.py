"""PRM benchmark: our batched PRM against OMPL's PRM and a networkx PRM, side by side.

Three parts, all in one run so that the ratios compare like with like on a busy machine:

``maps``    ``config/maps/depot`` and ``warehouse`` at N = 1,000 / 2,000 / 5,000 / 20,000
            milestones (k = 10, robot radius 0.2 m): build time (best of 3, from the raw
            map, inflation included), peak memory (tracemalloc peak of the build, and the
            peak RSS of a fresh process that loads the map and builds), query success on
            500 random start/goal pairs in the same free region (a 4-connected component
            of the inflated grid, of 1 m^2 or more; 20 starts x 25 goals) and the roadmap
            path length over the grid-optimal 8-connected one (no corner cutting). CPU
            seconds, which a busy machine skews least (wall seconds in the JSON). Side by
            side: OMPL's PRM
            (``ompl.geometric.PRM``, a Python state-validity callback on the same inflated
            grid, motion checks every cell, grown with ``growRoadmapPtc`` to the same
            milestone count) and a plain networkx PRM in the PythonRobotics style (Python
            loops, a per-edge stepping collision check at a quarter cell).
``world``   the issue's 100 m x 100 m world (2000 x 2000 cells, 30% random rectangles),
            10,000 milestones, no inflation, k = 10 (and ours with k = 18, about OMPL's
            edge count: OMPL joins each new milestone to k earlier ones, we take the union
            of everyone's k nearest): ours against OMPL with the Python callback
            (target: >= 15x faster) and against OMPL with its C++ all-valid checker, which
            is the cost of its graph building alone (target: within 1.5x).
``narrow``  4 x 6 rooms of 5 m with 0.7 m doors (robot radius 0.2 m: 0.3 m free), a random
            spanning tree of doors (every door is on some route), N = 1,000 and 2,000:
            query success of each sampler over 10 generated buildings (target >= 99% at
            2,000), with OMPL's PRM (uniform sampling, N = 2,000) beside them.

``--quick``: N = 1,000 / 2,000, 200 query pairs, 3 buildings, one repeat.
Results go to ``benchmarks/results/prm.json`` (``prm_quick.json`` with ``--quick``).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'benchmarks' / 'results'
MAPS = ROOT / 'config' / 'maps'
sys.path.insert(0, str(ROOT))

from mdp_planner.core import maps  # noqa: E402
from mdp_planner.core.occupancy import OccupancyGrid  # noqa: E402
from mdp_planner.core.roadmap import SAMPLERS, Roadmap, build_prm  # noqa: E402

RADIUS = 0.2  # [m] robot radius, as in config/params.yaml
K = 10  # neighbours per milestone, every method
SEED = 0
NARROW_SIZES = (1000, 2000)  # milestones in the rooms-and-doors part
MIN_REGION_AREA = 1.0  # [m^2] smallest free region a query may start in
_OMPL_SEEDED = []


def clock():
    """(CPU seconds of this process, wall seconds): CPU time is what a busy machine skews least."""
    return time.process_time(), time.perf_counter()


def since(start):
    """(CPU, wall) seconds elapsed since ``start = clock()``."""
    cpu, wall = clock()
    return cpu - start[0], wall - start[1]


def fresh(grid):
    """A copy without cached clearance / tables, so that every timed build pays for them."""
    return OccupancyGrid(grid.data, grid.resolution, grid.origin)


# ---------------------------------------------------------------------- anchors
def ompl_prm(inflated, n, k=K, seed=SEED, all_valid=False):
    """Grow OMPL's PRM to ``n`` milestones on the inflated grid; (Roadmap, (CPU, wall) s)."""
    import ompl.base as ob
    import ompl.geometric as og
    import ompl.util as ou
    if not _OMPL_SEEDED:
        ou.RNG.setSeed(seed + 1)  # OMPL takes one seed per process, before any sampler
        ou.setLogLevel(ou.LOG_WARN)
        _OMPL_SEEDED.append(True)
    free = inflated.free_mask()
    res, ox, oy = inflated.resolution, inflated.origin[0], inflated.origin[1]
    h, w = free.shape
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, ox)
    bounds.setHigh(0, ox + w * res)
    bounds.setLow(1, oy)
    bounds.setHigh(1, oy + h * res)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    if all_valid:
        si.setStateValidityChecker(ob.AllValidStateValidityChecker(si))
    else:
        rows = free.tolist()  # list lookups: the fastest a Python callback gets

        def valid(state):
            c = int((state[0] - ox) / res)
            r = int((state[1] - oy) / res)
            return 0 <= c < w and 0 <= r < h and rows[r][c]
        si.setStateValidityChecker(valid)
    si.setStateValidityCheckingResolution(res / space.getMaximumExtent())  # one cell
    si.setup()
    pdef = ob.ProblemDefinition(si)
    planner = og.PRM(si)
    planner.setProblemDefinition(pdef)
    planner.setMaxNearestNeighbors(k)
    planner.setup()
    ptc = ob.PlannerTerminationCondition(lambda: planner.milestoneCount() >= n)
    t0 = clock()
    planner.growRoadmapPtc(ptc)
    seconds = since(t0)
    data = ob.PlannerData(si)
    planner.getPlannerData(data)
    nodes = np.array([[data.getVertex(i).getState()[0], data.getVertex(i).getState()[1]]
                      for i in range(data.numVertices())])
    edges = [(i, j) for i in range(data.numVertices()) for j in data.getEdges(i)]
    rm = Roadmap.from_graph(nodes, np.array(edges, np.int64).reshape(-1, 2))
    return rm, seconds


def networkx_prm(inflated, n, k=K, seed=SEED):
    """A PythonRobotics-style PRM (Python loops, per-edge stepping check, networkx); s."""
    import networkx as nx
    rng = np.random.default_rng(seed)
    free = inflated.free_mask().tolist()
    res, ox, oy = inflated.resolution, inflated.origin[0], inflated.origin[1]
    h, w = inflated.height, inflated.width
    xmin, ymin, xmax, ymax = inflated.bounds()
    step = 0.25 * res

    def is_free(x, y):
        c, r = int((x - ox) / res), int((y - oy) / res)
        return 0 <= c < w and 0 <= r < h and free[r][c]

    def collision(x0, y0, x1, y1):
        d = math.hypot(x1 - x0, y1 - y0)
        steps = int(d / step) + 1
        for i in range(steps + 1):
            t = i / steps
            if not is_free(x0 + t * (x1 - x0), y0 + t * (y1 - y0)):
                return True
        return False

    t0 = clock()
    sx, sy = [], []
    while len(sx) < n:
        x, y = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
        if is_free(x, y):
            sx.append(x)
            sy.append(y)
    tree = cKDTree(np.c_[sx, sy])
    graph = nx.Graph()
    graph.add_nodes_from(range(n))
    for i in range(n):
        dists, idx = tree.query([sx[i], sy[i]], k=k + 1)
        for d, j in zip(dists[1:], idx[1:]):
            j = int(j)
            if not graph.has_edge(i, j) and not collision(sx[i], sy[i], sx[j], sy[j]):
                graph.add_edge(i, j, weight=d)
    seconds = since(t0)
    rm = Roadmap.from_graph(np.c_[sx, sy], np.array(list(graph.edges()), np.int64).reshape(-1, 2))
    return rm, seconds


# ---------------------------------------------------------------------- queries
class Queries:
    """Start/goal pairs in one free region (>= 1 m^2) of the inflated grid; optimal lengths."""

    def __init__(self, raw, starts, goals_per_start, seed=123, optimal=True):
        self.inflated = raw.inflate(RADIUS)
        free = self.inflated.free_mask()
        labels, _ = ndimage.label(free)  # 4-connected regions
        flat = labels.ravel()
        # Inflation leaves pockets of a few cells; queries start in regions of >= 1 m^2.
        area = np.bincount(flat) * self.inflated.resolution ** 2
        big = area >= MIN_REGION_AREA
        big[0] = False
        cells = np.flatnonzero(big[flat])
        rng = np.random.default_rng(seed)
        start = cells[rng.integers(0, len(cells), starts)]
        goal = np.empty((starts, goals_per_start), np.int64)
        for s in range(starts):
            same = cells[flat[cells] == flat[start[s]]]
            goal[s] = same[rng.integers(0, len(same), goals_per_start)]
        w = raw.width
        to_world = self.inflated.cell_to_world
        self.start = to_world(np.stack([start % w, start // w], axis=1))
        self.goal = to_world(np.stack([goal.ravel() % w, goal.ravel() // w], axis=1))
        self.goal_of = np.repeat(np.arange(starts), goals_per_start)
        self.optimal = self._grid_lengths(free, start, goal) if optimal else None

    def _grid_lengths(self, free, start, goal):
        """8-connected shortest lengths [m]; a diagonal step needs both side cells free."""
        h, w = free.shape
        index = np.full(free.shape, -1, np.int64)
        index[free] = np.arange(free.sum())
        rows, cols, cost = [], [], []
        for dr, dc, c in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2))):
            r0, r1 = 0, h - dr
            c0, c1 = max(0, -dc), w - max(0, dc)
            a = free[r0:r1, c0:c1]
            b = free[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
            ok = a & b
            if dr and dc:
                ok &= free[r0 + dr:r1 + dr, c0:c1] & free[r0:r1, c0 + dc:c1 + dc]
            rows.append(index[r0:r1, c0:c1][ok])
            cols.append(index[r0 + dr:r1 + dr, c0 + dc:c1 + dc][ok])
            cost.append(np.full(ok.sum(), c))
        n = int(free.sum())
        pairs = (np.concatenate(rows), np.concatenate(cols))
        graph = sparse.csr_matrix((np.concatenate(cost), pairs), shape=(n, n))
        src = index.ravel()[start]
        dst = index.ravel()[goal]
        out = np.empty(goal.shape)
        for lo in range(0, len(src), 5):  # 5 sources at a time keeps memory small
            d = csgraph.dijkstra(graph, directed=False, indices=src[lo:lo + 5])
            out[lo:lo + 5] = np.take_along_axis(d, dst[lo:lo + 5], axis=1)
        return out.ravel() * self.inflated.resolution

    def evaluate(self, rm):
        """(success share, median and mean path length / grid-optimal) of the pairs."""
        points = np.concatenate([self.start, self.goal])
        joined, ids = rm.connect(points, self.inflated, k=K)
        s_ids, g_ids = ids[:len(self.start)], ids[len(self.start):]
        dist = csgraph.dijkstra(joined.csr(), directed=False, indices=s_ids)
        length = dist[self.goal_of, g_ids]
        ok = np.isfinite(length)
        out = {'success': float(ok.mean())}
        if self.optimal is not None and ok.any():
            ratio = length[ok] / np.maximum(self.optimal[ok], 1e-9)
            out.update(ratio_median=float(np.median(ratio)), ratio_mean=float(ratio.mean()))
        return out


# ---------------------------------------------------------------------- ours
def time_ours(raw, n, repeats, k=K, **kwargs):
    """Roadmap and best-of-``repeats`` (CPU, wall) build seconds from a fresh copy of ``raw``."""
    cpu, wall, rm = math.inf, math.inf, None
    for _ in range(repeats):
        grid = fresh(raw)
        t0 = clock()
        rm = build_prm(grid, n, k=k, seed=SEED, **kwargs)
        c, w = since(t0)
        cpu, wall = min(cpu, c), min(wall, w)
    return rm, (cpu, wall)


def traced_peak_mb(raw, n, **kwargs):
    """Peak traced memory [MB] of one build (tracemalloc; numpy buffers included)."""
    grid = fresh(raw)
    gc.collect()
    tracemalloc.start()
    build_prm(grid, n, k=K, seed=SEED, **kwargs)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2 ** 20


# VmHWM (peak RSS of this process image), not ru_maxrss: after fork + exec, ru_maxrss
# starts from the size of the parent, which here is the whole benchmark.
RSS_SCRIPT = '''
import sys
sys.path.insert(0, {root!r})
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.roadmap import build_prm


def hwm():
    with open('/proc/self/status') as f:
        return next(float(x.split()[1]) / 1024 for x in f if x.startswith('VmHWM'))


grid = OccupancyGrid.from_yaml({path!r})
before = hwm()
build_prm(grid, {n}, k={k}, seed=0)
print(before, hwm())
'''


def process_rss_mb(path, n):
    """Peak RSS [MB] of a fresh process: (after imports and map loading, after building)."""
    code = RSS_SCRIPT.format(root=str(ROOT), path=str(path), n=n, k=K)
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True)
    before, after = (float(v) for v in out.stdout.split())
    return before, after


# ---------------------------------------------------------------------- parts
def part_maps(cfg, bar):
    """Real maps: build time, memory, query success and path quality, ours vs anchors."""
    rows = []
    for name in ('depot', 'warehouse'):
        path = MAPS / f'{name}.yaml'
        raw = OccupancyGrid.from_yaml(str(path))
        queries = Queries(raw, cfg['starts'], cfg['goals'])
        for n in cfg['sizes']:
            bar.set_description(f'maps {name} N={n}')
            row = {'map': name, 'n': n}
            rm, (row['ours_s'], row['ours_wall_s']) = time_ours(raw, n, cfg['repeats'])
            row['ours_edges'] = rm.n_edges
            row['ours_traced_mb'] = traced_peak_mb(raw, n)
            row['rss_before_mb'], row['rss_after_mb'] = process_rss_mb(path, n)
            row['ours'] = queries.evaluate(rm)
            _, (row['ours_preinflated_s'], row['ours_preinflated_wall_s']) = time_ours(
                queries.inflated, n, cfg['repeats'], robot_radius=0.0)
            orm, (row['ompl_s'], row['ompl_wall_s']) = ompl_prm(queries.inflated, n)
            row['ompl_edges'] = orm.n_edges
            row['ompl'] = queries.evaluate(orm)
            if n <= cfg['nx_max']:
                nrm, (row['nx_s'], row['nx_wall_s']) = networkx_prm(queries.inflated, n)
                row['nx_edges'] = nrm.n_edges
                row['nx'] = queries.evaluate(nrm)
            rows.append(row)
            bar.update()
    return rows


def part_world(cfg, bar):
    """The issue's 100 m x 100 m random-rectangle world: ours vs OMPL at equal milestones."""
    bar.set_description('world 100 m x 100 m')
    world = maps.random_rectangles(100.0, 100.0, 0.05, fill=0.3, seed=0)
    n = cfg['world_n']
    out = {'cells': list(world.data.shape), 'occupied': float((world.data == 100).mean()),
           'n': n}
    for key, kwargs in (('uniform', {'sampler': 'uniform'}), ('passage', {}),
                        ('uniform_k18', {'sampler': 'uniform', 'k': 18})):
        rm, (out[f'ours_{key}_s'], out[f'ours_{key}_wall_s']) = time_ours(
            world, n, cfg['repeats'], robot_radius=0.0, **kwargs)
        out[f'ours_{key}_edges'] = rm.n_edges
    orm, (out['ompl_callback_s'], out['ompl_callback_wall_s']) = ompl_prm(world, n)
    out['ompl_callback_edges'] = orm.n_edges
    # OMPL's motion checks sample points; how many of its edges fail our exact check:
    out['ompl_edges_failing_exact_check'] = int(
        (~world.segments_free(orm.nodes[orm.edges[:, 0]], orm.nodes[orm.edges[:, 1]])).sum())
    arm, (out['ompl_all_valid_s'], out['ompl_all_valid_wall_s']) = ompl_prm(
        world, n, all_valid=True)
    out['ompl_all_valid_edges'] = arm.n_edges
    bar.update()
    return out


def part_narrow(cfg, bar):
    """Rooms and 0.7 m doors: query success per sampler, OMPL's PRM beside them."""
    rows = []
    for seed in range(cfg['buildings']):
        bar.set_description(f'narrow building {seed}')
        raw = maps.rooms_and_doors(4, 6, 5.0, 0.7, 0.05, seed=seed)
        queries = Queries(raw, cfg['starts'], cfg['goals'], seed=seed)
        row = {'seed': seed}
        for n in NARROW_SIZES:
            for sampler in SAMPLERS:
                rm, (secs, _) = time_ours(raw, n, 1, sampler=sampler)
                key = sampler if n == 2000 else f'{sampler}_{n}'
                row[key] = {**queries.evaluate(rm), 'seconds': secs,
                            'components': int(len(np.unique(rm.components())))}
        if seed < cfg['ompl_buildings']:
            orm, (secs, _) = ompl_prm(queries.inflated, 2000)
            row['ompl'] = {**queries.evaluate(orm), 'seconds': secs,
                           'components': int(len(np.unique(orm.components())))}
        rows.append(row)
        bar.update()
    return rows


# ---------------------------------------------------------------------- report
def fmt(v, spec='.3f'):
    """Format a number, or '-' for a missing one."""
    return '-' if v is None else format(v, spec)


def print_tables(res):
    """Print the table of every part that ran."""
    if 'maps' in res:
        print_maps(res)
    if 'world' in res:
        print_world(res['world'])
    if 'narrow' in res:
        print_narrow(res['narrow'])


def print_maps(res):
    """Print the real-map speed and query tables."""
    print('PRM build, k = 10, robot radius 0.2 m. CPU seconds (ours: best of %d). "ours": from '
          'the raw map, inflation included; "pre-infl": ours on the inflated grid that OMPL '
          'and nx get' % res['config']['repeats'])
    print(f"{'map':<10}{'N':>7}{'ours s':>8}{'wall s':>8}{'pre-infl':>9}{'OMPL s':>8}"
          f"{'OMPL/ours':>10}{'nx s':>8}{'nx/ours':>8}{'traced MB':>10}{'RSS MB':>7}")
    for r in res['maps']:
        nx_ratio = (fmt(r['nx_s'] / r['ours_s'], '.0f') + 'x') if 'nx_s' in r else '-'
        print(f"{r['map']:<10}{r['n']:>7}{r['ours_s']:>8.3f}{r['ours_wall_s']:>8.3f}"
              f"{r['ours_preinflated_s']:>9.3f}{r['ompl_s']:>8.2f}"
              f"{r['ompl_s'] / r['ours_s']:>9.1f}x{fmt(r.get('nx_s'), '.2f'):>8}{nx_ratio:>8}"
              f"{r['ours_traced_mb']:>10.0f}{r['rss_after_mb']:>7.0f}")
    print()
    print('Queries: %d start/goal pairs in one free region: success, and roadmap path length '
          'over the grid-optimal 8-connected one (median)'
          % (res['config']['starts'] * res['config']['goals']))
    print(f"{'map':<10}{'N':>7}{'edges':>8}{'OMPL edges':>11}{'ours ok':>9}{'ratio':>7}"
          f"{'OMPL ok':>9}{'ratio':>7}{'nx ok':>8}{'ratio':>7}")
    for r in res['maps']:
        nx_ = r.get('nx', {})
        nx_ok = (fmt(100 * nx_['success'], '.1f') + '%') if nx_ else '-'
        print(f"{r['map']:<10}{r['n']:>7}{r['ours_edges']:>8}{r['ompl_edges']:>11}"
              f"{100 * r['ours']['success']:>8.1f}%{fmt(r['ours'].get('ratio_median')):>7}"
              f"{100 * r['ompl']['success']:>8.1f}%{fmt(r['ompl'].get('ratio_median')):>7}"
              f"{nx_ok:>8}{fmt(nx_.get('ratio_median')):>7}")


def print_world(w):
    """Print the random-rectangle world comparison."""
    print()
    print(f"World {w['cells'][1]} x {w['cells'][0]} cells, {100 * w['occupied']:.0f}% "
          f"rectangles, {w['n']} milestones, no inflation, one-cell edge checks")
    print(f"{'method':<36}{'CPU s':>7}{'wall s':>8}{'edges':>8}{'/ ours uniform':>16}")
    base = w['ours_uniform_s']
    for label, key in (('ours, uniform sampler', 'ours_uniform'),
                       ('ours, passage sampler (default)', 'ours_passage'),
                       ('ours, uniform, k = 18 (~OMPL edges)', 'ours_uniform_k18'),
                       ('OMPL PRM, Python validity callback', 'ompl_callback'),
                       ('OMPL PRM, C++ all-valid checker', 'ompl_all_valid')):
        print(f"{label:<36}{w[key + '_s']:>7.3f}{w[key + '_wall_s']:>8.3f}"
              f"{w[key + '_edges']:>8}{w[key + '_s'] / base:>15.2f}x")
    print(f"OMPL (callback) edges that our exact check rejects: "
          f"{w['ompl_edges_failing_exact_check']} of {w['ompl_callback_edges']}")


def print_narrow(rows):
    """Print query success per sampler on the rooms-and-doors buildings."""
    print()
    print('Rooms and doors: 4 x 6 rooms of 5 m, 0.7 m doors, %d buildings; query success, '
          'mean / worst building' % len(rows))
    print(f"{'':<22}{'N = 1000':>16}{'N = 2000':>16}{'CPU s (2000)':>14}")
    for name in list(SAMPLERS) + ['ompl']:
        cols = []
        for key in (f'{name}_1000', name):
            vals = [r[key]['success'] for r in rows if key in r]
            cols.append(f'{100 * np.mean(vals):>7.1f}% {100 * np.min(vals):>6.1f}%'
                        if vals else f"{'-':>15}")
        secs = [r[name]['seconds'] for r in rows if name in r]
        label = 'OMPL PRM (uniform)' if name == 'ompl' else f'ours, {name}'
        n = len(secs)
        print(f"{label:<22}{cols[0]:>16}{cols[1]:>16}{np.median(secs):>14.3f}"
              + (f'   ({n} buildings)' if n != len(rows) else ''))


def main():
    """Run the benchmark parts and print their tables."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true', help='small configuration (a minute or two)')
    p.add_argument('--parts', nargs='*', default=['maps', 'world', 'narrow'],
                   help='parts to run (maps world narrow)')
    args = p.parse_args()
    if args.quick:
        cfg = dict(sizes=[1000, 2000], starts=10, goals=20, repeats=1, nx_max=2000,
                   world_n=10000, buildings=3, ompl_buildings=1)
    else:
        cfg = dict(sizes=[1000, 2000, 5000, 20000], starts=20, goals=25, repeats=3,
                   nx_max=20000, world_n=10000, buildings=10, ompl_buildings=3)
    res = {'config': {**cfg, 'quick': args.quick, 'k': K, 'robot_radius': RADIUS},
           'machine': {'python': platform.python_version(), 'numpy': np.__version__,
                       'cpus': os.cpu_count(), 'load_avg_start': list(os.getloadavg())}}
    total = (2 * len(cfg['sizes']) * ('maps' in args.parts) + ('world' in args.parts)
             + cfg['buildings'] * ('narrow' in args.parts))
    with tqdm(total=total, file=sys.stderr) as bar:
        if 'maps' in args.parts:
            res['maps'] = part_maps(cfg, bar)
        if 'world' in args.parts:
            res['world'] = part_world(cfg, bar)
        if 'narrow' in args.parts:
            res['narrow'] = part_narrow(cfg, bar)
    res['machine']['load_avg_end'] = list(os.getloadavg())
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / ('prm_quick.json' if args.quick else 'prm.json')
    out.write_text(json.dumps(res, indent=1))
    print_tables(res)
    print(f'\nwritten {out.relative_to(ROOT)}')


if __name__ == '__main__':
    main()
