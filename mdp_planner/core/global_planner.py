"""The planning pipeline behind planner_node: map + roadmap + keepout in, plan out.

:class:`GlobalPlanner` inflates the map by the robot radius, re-checks every roadmap edge
on it (keepout-lethal edges dropped, graded ones weighted), snaps a start or goal in an
obstacle to free space within ``goal_tolerance`` (:func:`snap_to_free`), attaches both to
the roadmap (:func:`~mdp_planner.core.graph.attach`), searches
(:func:`~mdp_planner.core.search.shortest_path`; the grid when there is no roadmap) and
smooths the result (:mod:`mdp_planner.core.smoothing`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from mdp_planner.core import keepout as keepout_mod
from mdp_planner.core import smoothing as smoothing_mod
from mdp_planner.core.graph import Graph, attach
from mdp_planner.core.grid_graph import GridGraph, grid_graph
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.search import ALGORITHMS, shortest_path
from mdp_planner.core.settings import known_fields

GRAPHS = ('roadmap', 'grid')
# Plan.code: why a plan failed, named after Nav2's ComputePathToPose error codes (lower
# case), so that a planner server can report each failure as Nav2 does.
ERROR_CODES = ('unknown', 'invalid_planner', 'tf_error', 'start_outside_map',
               'goal_outside_map', 'start_occupied', 'goal_occupied', 'timeout',
               'no_valid_path')


def snap_to_free(grid: OccupancyGrid, point, tolerance: float, allow_unknown: bool = False):
    """Snap a point [m, map frame] into free space.

    Returns ``point`` itself if its cell is free, else the nearest free cell centre within
    ``tolerance`` [m], else None.
    """
    point = np.asarray(point, dtype=np.float64).reshape(2)
    if grid.is_free(point[None], allow_unknown)[0]:
        return point
    if not tolerance > 0:
        return None
    col, row = grid.world_to_cell(point[None])[0]
    r = int(math.ceil(tolerance / grid.resolution)) + 1
    cols, rows = np.meshgrid(np.arange(col - r, col + r + 1), np.arange(row - r, row + r + 1))
    cells = np.stack([cols.ravel(), rows.ravel()], axis=1)
    cells = cells[grid.in_bounds(cells)]
    if len(cells) == 0:
        return None
    # blocked() is cached; free_mask() would allocate a whole-map array per call.
    cells = cells[~grid.blocked(allow_unknown)[cells[:, 1], cells[:, 0]]]
    if len(cells) == 0:
        return None
    centres = grid.cell_to_world(cells)
    d = np.hypot(*(centres - point).T)
    j = int(np.argmin(d))
    return centres[j] if d[j] <= tolerance else None


# ---------------------------------------------------------------------- planning
@dataclass
class PlanSettings:
    """Everything a plan depends on besides the map, roadmap and keepout mask."""

    algorithm: str = 'dijkstra'
    graph: str = 'roadmap'
    smoothing: str = 'shortcut'
    robot_radius: float = 0.2         # [m] obstacles are inflated by this
    allow_unknown: bool = False
    goal_tolerance: float = 0.25      # [m] snap radius for a start/goal in an obstacle
    connect_k: int = 10               # roadmap nodes each query point joins
    keepout_weight: float = 1.0       # extra cost per metre per unit of graded mask value
    pso_particles: int = 24
    pso_iterations: int = 60
    pso_radius: float = 0.5           # [m] how far PSO may move a waypoint
    pso_inertia: float = 0.7298
    pso_c1: float = 1.49618
    pso_c2: float = 1.49618
    seed: int = 0

    @classmethod
    def from_dict(cls, values: dict) -> 'PlanSettings':
        """Settings from a parameter dict; names that are not settings are ignored."""
        return cls(**known_fields(cls, values))


@dataclass
class Plan:
    """A planning result: ``points`` (K, 2) [m, map frame].

    On failure ``error`` says why in words and ``code`` (one of ERROR_CODES) in kind.
    """

    points: np.ndarray
    cost: float = math.inf
    length: float = math.inf
    graph: str = ''
    error: str = ''
    notes: list = field(default_factory=list)
    code: str = ''

    @property
    def ok(self) -> bool:
        """True when the plan is usable."""
        return not self.error


class GlobalPlanner:
    """Map + roadmap + keepout in, collision-free plan out (the core of planner_node).

    Graphs are built once per (map, roadmap, keepout, radius, settings) and cached;
    every roadmap edge is re-checked on the planner's own inflated map, so a roadmap
    built with another radius or on an older map can never yield a colliding plan.
    """

    def __init__(self):
        self.grid = None
        self.roadmap = None
        self.keepout = None
        self._gen = {'map': 0, 'roadmap': 0, 'keepout': 0}
        self._cache = {}

    def set_map(self, grid: Optional[OccupancyGrid]):
        """Use a new (raw, uninflated) map."""
        self.grid = grid
        self._gen['map'] += 1

    def set_roadmap(self, roadmap):
        """Use a new roadmap (None: plan on the grid)."""
        self.roadmap = roadmap
        self._gen['roadmap'] += 1

    def set_keepout(self, mask: Optional[OccupancyGrid]):
        """Use a new keepout-filter mask (None: no keepout zones)."""
        self.keepout = mask
        self._gen['keepout'] += 1

    # ------------------------------------------------------------------ cached pieces
    def _cached(self, name, key, build):
        entry = self._cache.get(name)
        if entry is None or entry[0] != key:
            entry = (key, build())
            self._cache[name] = entry
        return entry[1]

    def collision_grid(self, s: PlanSettings) -> OccupancyGrid:
        """The map inflated by the robot radius, keepout-lethal cells occupied."""
        key = (self._gen['map'], self._gen['keepout'], s.robot_radius, s.allow_unknown)
        return self._cached('cgrid', key, lambda: keepout_mod.apply_lethal(
            self.grid.inflate(s.robot_radius, s.allow_unknown), self.keepout))

    def _checks(self, s: PlanSettings):
        cgrid = self.collision_grid(s)
        mask = self.keepout

        def free(p, q):
            ok = cgrid.segments_free(p, q, s.allow_unknown)
            if mask is not None:
                ok &= ~keepout_mod.segment_keepout(mask, p, q)[0]
            return ok

        def keepout_cost(p, q):
            return keepout_mod.segment_costs(mask, p, q, s.keepout_weight)

        weighted = mask is not None and s.keepout_weight > 0
        return cgrid, free, keepout_cost if weighted else None

    def roadmap_graph(self, s: PlanSettings) -> Graph:
        """The roadmap as a Graph: edges re-checked, keepout-weighted; cached."""
        key = (self._gen['map'], self._gen['roadmap'], self._gen['keepout'], s.robot_radius,
               s.allow_unknown, s.keepout_weight)

        def build():
            _, free, cost = self._checks(s)
            rm = self.roadmap
            p, q = rm.nodes[rm.edges[:, 0]], rm.nodes[rm.edges[:, 1]]
            w = rm.lengths.copy() if cost is None else cost(p, q)
            w[~free(p, q)] = np.inf
            return Graph.from_roadmap(rm, w)
        return self._cached('roadmap', key, build)

    def grid_graph(self, s: PlanSettings) -> GridGraph:
        """The 8-connected graph of the collision grid's free cells; cached."""
        key = (self._gen['map'], self._gen['keepout'], s.robot_radius, s.allow_unknown,
               s.keepout_weight)

        def build():
            cgrid = self.collision_grid(s)
            cell_cost = None
            if self.keepout is not None and s.keepout_weight > 0:
                cell_cost = s.keepout_weight * keepout_mod.cell_keepout(self.keepout, cgrid)[1]
            return grid_graph(cgrid.free_mask(s.allow_unknown), grid=cgrid, cell_cost=cell_cost)
        return self._cached('grid', key, build)

    def prepare(self, s: Optional[PlanSettings] = None):
        """Build now what a plan with settings ``s`` needs, so the next goal waits for none.

        That is the inflated map, and the re-checked roadmap graph (or the grid graph).
        """
        s = s or PlanSettings()
        if self.grid is None or s.graph not in GRAPHS:
            return
        self.collision_grid(s)
        if s.graph == 'roadmap' and self.roadmap is not None and self.roadmap.n_nodes:
            self.roadmap_graph(s)
        elif s.graph == 'grid':
            self.grid_graph(s)

    # ------------------------------------------------------------------ planning
    def plan(self, start, goal, s: Optional[PlanSettings] = None,
             goal_tolerance: Optional[float] = None) -> Plan:
        """Plan from ``start`` to ``goal`` ((x, y) [m], map frame) with settings ``s``.

        ``goal_tolerance`` [m] replaces ``s.goal_tolerance`` for the goal only (a request's
        own snap radius); the start always snaps within ``s.goal_tolerance``.
        """
        s = s or PlanSettings()
        empty = np.zeros((0, 2))
        if s.algorithm not in ALGORITHMS or s.graph not in GRAPHS:
            return Plan(empty, error=f'unknown algorithm {s.algorithm!r} or graph {s.graph!r}',
                        code='invalid_planner')
        if self.grid is None:
            return Plan(empty, error='no map received yet', code='unknown')
        start = np.asarray(start, dtype=np.float64).reshape(-1)[:2]
        goal = np.asarray(goal, dtype=np.float64).reshape(-1)[:2]
        own = goal_tolerance is not None
        tolerances = {'start': ('goal_tolerance', s.goal_tolerance),
                      'goal': ('the requested tolerance', goal_tolerance) if own
                      else ('goal_tolerance', s.goal_tolerance)}
        notes = []
        cgrid, free, cost = self._checks(s)
        ends = []
        for name, p in (('start', start), ('goal', goal)):
            if not np.all(np.isfinite(p)):
                return Plan(empty, error=f'{name} {p.tolist()} is not finite', code='unknown')
            if not self.grid.in_bounds(self.grid.world_to_cell(p[None]))[0]:
                return Plan(empty, error=f'{name} ({p[0]:.3f}, {p[1]:.3f}) is outside the map '
                            f'(bounds {tuple(round(float(b), 3) for b in self.grid.bounds())})',
                            code=f'{name}_outside_map')
            label, tolerance = tolerances[name]
            snapped = snap_to_free(cgrid, p, tolerance, s.allow_unknown)
            if snapped is None:
                return Plan(empty, code=f'{name}_occupied', error=(
                    f'{name} ({p[0]:.3f}, {p[1]:.3f}) is in an obstacle (inflated by '
                    f'{s.robot_radius} m) and no free cell is within {label} {tolerance} m'))
            if not np.array_equal(snapped, p):
                notes.append(f'{name} ({p[0]:.3f}, {p[1]:.3f}) is in an obstacle: moved '
                             f'{float(np.hypot(*(snapped - p))):.3f} m to '
                             f'({snapped[0]:.3f}, {snapped[1]:.3f})')
            ends.append(snapped)
        start, goal = ends
        mode = s.graph
        if mode == 'roadmap' and (self.roadmap is None or self.roadmap.n_nodes == 0):
            mode = 'grid'
            notes.append('no roadmap received yet: planning on the grid')
        if mode == 'roadmap':
            points, error = self._plan_roadmap(start, goal, s, free, cost)
        else:
            points, error = self._plan_grid(start, goal, s, cgrid)
        if error:
            return Plan(empty, graph=mode, error=error, notes=notes, code='no_valid_path')
        points = smoothing_mod.smooth(
            points, free, s.smoothing, cost, n_particles=s.pso_particles,
            iters=s.pso_iterations, seed=s.seed, radius=s.pso_radius, w=s.pso_inertia,
            c1=s.pso_c1, c2=s.pso_c2) if s.smoothing != 'none' else points
        if len(points) == 1:
            points = np.vstack([points, points])
        return Plan(points, smoothing_mod.path_cost(points, cost),
                    smoothing_mod.path_cost(points), mode, notes=notes)

    def _plan_roadmap(self, start, goal, s, free, cost):
        g = self.roadmap_graph(s)
        a = attach(g, start, free, s.connect_k, cost)
        b = attach(g, goal, free, s.connect_k, cost)
        direct = math.inf
        if free(start[None], goal[None])[0]:
            direct = float((cost or smoothing_mod.euclidean)(start[None], goal[None])[0])
        if not math.isfinite(direct):
            for name, att, p in (('start', a, start), ('goal', b, goal)):
                if len(att.nodes) == 0:
                    return None, (f'goal is unreachable: the {name} ({p[0]:.3f}, '
                                  f'{p[1]:.3f}) sees no roadmap node (no collision-free '
                                  f'straight line to any of them)')
        r = shortest_path(g, a, b, s.algorithm, direct)
        if not r.found:
            return None, ('goal is unreachable from the start: they lie in different '
                          'components of the roadmap')
        return r.points, ''

    def _plan_grid(self, start, goal, s, cgrid):
        g = self.grid_graph(s)
        cells = cgrid.world_to_cell(np.stack([start, goal]))
        ids = g.node_of(cells)
        if ids[0] < 0 or ids[1] < 0:
            return None, 'start or goal cell is not free on the inflated grid'
        if ids[0] == ids[1]:
            return np.stack([start, goal]), ''
        r = shortest_path(g, int(ids[0]), int(ids[1]), s.algorithm)
        if not r.found:
            return None, 'goal is unreachable from the start on the inflated grid'
        return np.vstack([start, r.points, goal]), ''
