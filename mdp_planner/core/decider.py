"""The decision layer: edge beliefs from scans and driving, the route MDP, the route to follow.

:class:`Decider` is everything decision_node decides, without ROS: feed it the roadmap,
the map, the plan, map-frame poses and scans with :meth:`Decider.step`, and it returns the
route polyline to publish and the status. The graph-level benchmark drives the same class.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple, Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

from mdp_planner.core import robot
from mdp_planner.core.beliefs import (EdgeBeliefs, MappedObstacles, blocked_edges, check_scan,
                                      scan_points)
from mdp_planner.core.mdp import logistic_prior
from mdp_planner.core.occupancy import MAX_COORDINATE
from mdp_planner.core.polyline import (distance_to_polyline, nearest_segment,
                                       point_segment_distance)
from mdp_planner.core.qlearning import BatchQLearning
from mdp_planner.core.roadmap import Roadmap
from mdp_planner.core.route_mdp import RouteChooser, RouteEnv, RouteMDP
from mdp_planner.core.settings import known_fields

SOLVERS = ('value_iteration', 'policy_iteration', 'q_learning')
PRIORS = ('constant', 'logistic')
#: settings whose change rebuilds the beliefs (the evidence so far is dropped).
BELIEF_SETTINGS = {'prior_model', 'prior_success', 'prior_strength', 'max_evidence'}
#: settings whose change re-inflates the map.
GRID_SETTINGS = {'robot_radius', 'allow_unknown'}
#: settings whose change starts a new Q-learning agent.
AGENT_SETTINGS = {'solver', 'seed', 'gamma', 'q_learning_rate', 'q_learning_envs',
                  'q_exploration_initial_eps', 'q_exploration_final_eps',
                  'q_exploration_fraction'}
SNAP_CANDIDATES = 8      # nearest roadmap nodes tried for a visible one when snapping
# A Q-learning episode is cut after this many times the plan's hops, plus the slack: a
# robot that wandered that far teaches little about the route from here.
Q_EPISODE_HOPS, Q_EPISODE_SLACK = 3, 10


@dataclass(frozen=True)
class DeciderSettings:
    """What the decision layer is tuned by; decision_node's parameters of the same names."""

    robot_radius: float = 0.2             # [m] map inflation for the snapping visibility test
    allow_unknown: bool = False           # snapping segments may cross unknown cells
    prior_model: str = 'constant'         # one of PRIORS
    prior_success: float = 0.95           # prior open probability of an edge (constant)
    prior_strength: float = 10.0          # prior weight [pseudo-observations]
    belief_half_life: float = 3600.0      # [s] evidence decays half way to the prior
    sighting_half_life: float = 30.0      # [s] a sighting's scans fade once none shows it
    scan_evidence: float = 1.0            # blocked pseudo-observations per sighting / scan
    traverse_evidence: float = 1.0        # open pseudo-observations per traversal
    max_evidence: float = 500.0           # cap on the evidence beyond the prior
    blocked_belief: float = 0.5           # below this an edge is reported blocked
    # [m] a return this close to an edge blocks it. Edges keep robot_radius from the map's
    # walls; an obstacle nearer than that takes the edge away as a wall would (at 0.12 m
    # a box's face seen at a grazing angle gave fewer than scan_min_hits returns that
    # close, and the robot drove up to it before rerouting).
    scan_block_distance: float = 0.2
    scan_min_hits: int = 3                # returns near an edge that block it
    node_reached_distance: float = 0.3    # [m] at a roadmap node this close
    switch_margin: float = 0.1            # hysteresis: a new route must save this fraction
    solver: str = 'value_iteration'       # one of SOLVERS
    gamma: float = 1.0                    # route MDP discount
    tolerance: float = 1e-6               # [s] value iteration accuracy
    max_iterations: int = 100_000         # value / policy iteration sweep limit
    nominal_speed: float = robot.MAX_LINEAR_SPEED  # [m/s] edge length -> time
    blocked_cost: float = 10.0            # [s] lost per blocked try (MDP failure cost)
    resolve_belief_change: float = 0.02   # re-solve when a belief moved this much
    q_learning_steps: int = 50_000        # env steps per Q-learning re-solve (all robots)
    q_learning_envs: int = 256            # robots learning side by side
    q_learning_rate: float = 0.02         # a pair's first step a, its n-th a / (1 + a (n - 1))
    q_exploration_initial_eps: float = 0.3
    q_exploration_final_eps: float = 0.05
    q_exploration_fraction: float = 0.5   # share of the steps over which epsilon decays
    seed: int = 0                         # Q-learning agent seed

    @classmethod
    def from_dict(cls, values: dict) -> 'DeciderSettings':
        """Settings from a parameter dict; names that are not settings are ignored."""
        return cls(**known_fields(cls, values))


class Scan(NamedTuple):
    """A laser scan placed in the map: ``pose`` (x, y, yaw) [m, m, rad] of the sensor.

    Beam ``i`` looks at ``yaw + angle_min + i * angle_increment`` [rad]; ``angle_max``
    (None: implied by the beam count) is only checked for consistency.
    """

    pose: Optional[np.ndarray]
    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    angle_max: Optional[float] = None


@dataclass
class Decision:
    """What one :meth:`Decider.step` has to say.

    ``route``: the (K, 2) map-frame polyline [m] to publish, None while it is unchanged
    (empty when an empty plan stopped the robot; ``stopped`` is then True). ``status``:
    the decision status (None when nothing was decided). ``notes``: ``(level, text)``
    for the log, level ``info`` or ``warning``. ``rejected``: why each garbage scan was
    ignored; ``ignored``: ``(input, why)`` for each other input dropped (``roadmap``,
    ``plan``, ``pose``). Both come at sensor rates: log them throttled, per cause.
    """

    route: Optional[np.ndarray] = None
    status: Optional[dict] = None
    stopped: bool = False
    notes: list = field(default_factory=list)
    rejected: list = field(default_factory=list)
    ignored: list = field(default_factory=list)


class Decider:
    """Keep edge beliefs from scans and traversals; choose the best-expected-time route."""

    def __init__(self, settings: Optional[DeciderSettings] = None):
        self.settings = settings or DeciderSettings()
        self.roadmap = None
        self.tree = None
        self.grid = None           # inflated, for snapping
        self.mapped = None         # tells returns on the map's walls from news
        self._raw_grid = None
        self.beliefs = None
        self.route_mdp = None
        self.agent = None
        self.agent_layout = None   # (goal, states) the Q-table was learned for
        self._learned_success = None   # (E,) edge beliefs the Q-table was learned on
        self.plan = np.zeros((0, 2))
        self.goal_node = None
        self.pose = None
        self.current_node = None
        self.reached_node = None
        self.chooser = RouteChooser()
        self.followed = np.zeros(0, dtype=np.int64)
        self.rejected_scans = 0
        self.last_scan_problem = ''
        self._last_route_key = None
        self._solved_mean = None
        self._need_solve = False
        self._solve_info = {'solver': None, 'iterations': 0, 'solve_time': 0.0}
        self.solves = 0            # route MDP solves so far
        self._notes = []

    # ------------------------------------------------------------------ one step
    def step(self, now: float, *, settings: Optional[DeciderSettings] = None, roadmap=None,
             grid=None, plan=None, pose=None, scans: Sequence[Scan] = ()) -> Decision:
        """Take the inputs that arrived since the last step and decide at time ``now`` [s].

        ``roadmap``: ``(nodes (N, 2) [m], edges (E, 2))``; ``grid``: the map, an
        :class:`~mdp_planner.core.occupancy.OccupancyGrid` (not inflated); ``plan``: (K, 2)
        [m]; ``pose``: the latest (x, y, yaw) [m, m, rad]; all in the map frame. ``now``
        is any monotonic clock (sim time works).
        """
        out = Decision()
        self._notes = out.notes        # what the steps below have to say goes to the log
        changed = self._configure(settings) if settings is not None else set()
        if grid is not None or changed & GRID_SETTINGS:
            self._set_grid(grid)
        if roadmap is not None:
            self._set_roadmap(roadmap, now, out)
        elif changed & BELIEF_SETTINGS and self.roadmap is not None:
            self._reset_beliefs(now)
        if changed - BELIEF_SETTINGS:
            self._need_solve = True
        s = self.settings
        if self.beliefs is not None:
            self.beliefs.half_life = s.belief_half_life
            self.beliefs.sighting_half_life = s.sighting_half_life
        if plan is not None:
            plan = np.asarray(plan, dtype=np.float64).reshape(-1, 2)
            problem = points_problem(plan)
            if problem is None:
                self._set_plan(plan, out)
            else:
                out.ignored.append(('plan', f'{problem}; keeping the plan in use'))
        if pose is not None:
            problem = pose_problem(pose)
            if problem is None:
                self.pose = np.asarray(pose, dtype=np.float64).reshape(3)
            else:
                out.ignored.append(('pose', f'{problem}; keeping the last good pose'))
                pose = None
        scans = [scan for scan in scans if self._usable(scan, out)]
        if self.roadmap is None or self.beliefs is None:
            return out
        self.beliefs.relax(now)
        if self.pose is not None and (pose is not None or self.current_node is None):
            self._track(now)
        for scan in scans:
            self._observe(scan, now)
        if self.goal_node is None or self.current_node is None:
            return out
        mean = self.beliefs.mean
        if (self._need_solve or self.route_mdp is None or self._solved_mean is None
                or np.abs(mean - self._solved_mean).max(initial=0.0) > s.resolve_belief_change
                or not np.array_equal(self.beliefs.lasting(), self.route_mdp.persistent > 0.0)):
            self._solve(mean)
        self._decide()
        points, key = self._route_points()
        if key != self._last_route_key:
            self._last_route_key = key
            out.route = points
        out.status = self._status()
        return out

    def _configure(self, settings: DeciderSettings) -> set:
        old, self.settings = self.settings, settings
        changed = {f.name for f in dataclasses.fields(settings)
                   if getattr(old, f.name) != getattr(settings, f.name)}
        if changed & AGENT_SETTINGS:
            self.agent = None
        return changed

    # ------------------------------------------------------------------ inputs
    def _set_grid(self, grid):
        raw = grid if grid is not None else self._raw_grid
        if raw is None:
            return
        s = self.settings
        self._raw_grid = raw
        self.grid = raw.inflate(s.robot_radius, s.allow_unknown)
        self.mapped = MappedObstacles(raw, s.allow_unknown)

    def _set_roadmap(self, roadmap, now, out: Decision):
        """Adopt ``(nodes, edges)`` whole, or keep the roadmap in use and say why not."""
        try:
            nodes, edges = roadmap
            nodes = np.asarray(nodes, dtype=np.float64).reshape(-1, 2)
            problem = points_problem(nodes, 'roadmap node')
            if problem is None:
                roadmap = Roadmap.from_graph(nodes, edges)
        except (TypeError, ValueError) as exc:
            problem = f'malformed roadmap: {exc}'
        if problem is not None:
            out.ignored.append(('roadmap', f'{problem}; keeping the roadmap in use'))
            return
        self.route_mdp, self.agent, self.agent_layout, self._solved_mean = None, None, None, None
        self.reached_node = self.current_node = self.goal_node = None
        self.chooser.reset()
        self.followed = np.zeros(0, dtype=np.int64)
        if roadmap.n_edges == 0:
            # No roadmap to decide on (no route anywhere): nothing is decided until one is.
            self.roadmap = self.tree = self.beliefs = None
            self._notes.append(('warning', f'roadmap without edges ({roadmap.n_nodes} nodes): '
                                           'no route decisions until a roadmap with edges '
                                           'arrives'))
            return
        self.roadmap, self.tree = roadmap, cKDTree(roadmap.nodes)
        self._reset_beliefs(now)
        if len(self.plan):
            self._set_plan(self.plan, None)
        self._notes.append(('info', f'roadmap: {self.roadmap.n_nodes} nodes, '
                                    f'{self.roadmap.n_edges} edges'))

    def _reset_beliefs(self, now):
        rm, s = self.roadmap, self.settings
        if s.prior_model == 'logistic' and rm.n_edges:
            prior = np.clip(logistic_prior(rm.lengths), 1e-3, 1.0 - 1e-3)
        else:
            prior = np.full(rm.n_edges, s.prior_success)
        self.beliefs = EdgeBeliefs(prior, strength=s.prior_strength,
                                   half_life=s.belief_half_life,
                                   sighting_half_life=s.sighting_half_life,
                                   max_evidence=s.max_evidence, now=now)
        self._need_solve = True

    def _set_plan(self, plan, out: Optional[Decision]):
        self.plan = plan
        self.chooser.reset()
        self._last_route_key = None
        self._need_solve = True
        if len(plan) == 0:
            self.goal_node = None
            if out is not None:
                out.route, out.stopped = np.zeros((0, 2)), True
                out.status = {'goal_node': None, 'following': 'none',
                              'reason': 'empty plan: route stopped'}
            return
        if self.roadmap is None or self.roadmap.n_nodes == 0:
            self.goal_node = None
            return
        self.goal_node = self.snap(plan[-1])
        if self.pose is None:
            self.current_node = self.snap(plan[0])

    def _usable(self, scan: Scan, out: Decision) -> bool:
        """Count and report a garbage scan; a scan without a good pose cannot be placed."""
        angle_max = scan.angle_max
        if angle_max is None:
            angle_max = scan.angle_min + scan.angle_increment * (len(scan.ranges) - 1)
        problem = check_scan(scan.ranges, scan.angle_min, angle_max, scan.angle_increment,
                             scan.range_min, scan.range_max)
        if problem is not None:
            self.rejected_scans += 1
            self.last_scan_problem = problem
            out.rejected.append(problem)
            return False
        return scan.pose is not None and pose_problem(scan.pose) is None

    # ------------------------------------------------------------------ where the robot is
    def snap(self, point) -> int:
        """Nearest roadmap node that ``point`` [m] sees (the nearest of all without a map)."""
        k = min(SNAP_CANDIDATES, self.roadmap.n_nodes)
        _, idx = self.tree.query(point, k=k)
        idx = np.atleast_1d(idx)
        if self.grid is not None:
            free = self.grid.segments_free(np.repeat([point], len(idx), axis=0),
                                           self.roadmap.nodes[idx], self.settings.allow_unknown)
            if free.any():
                return int(idx[np.argmax(free)])
        return int(idx[0])

    def _track(self, now):
        """Current node for routing, and edge traversals for the beliefs."""
        xy, reach = self.pose[:2], self.settings.node_reached_distance
        node = self.snap(xy)
        route = self.followed if self.chooser.mode == 'roadmap' else np.zeros(0, np.int64)
        if len(route):
            # On a roadmap route, stay on it: the robot cuts corners and passes other nodes.
            d = np.linalg.norm(self.roadmap.nodes[route] - xy, axis=1)
            k = int(np.argmin(d))
            slack = np.linalg.norm(self.roadmap.nodes[node] - xy) + reach
            if d[k] <= max(3.0 * reach, slack):
                node = int(route[k])
        self.current_node = node
        dist, nearest = self.tree.query(xy)
        if dist > reach:
            return
        nearest = int(nearest)
        if self.reached_node is not None and nearest != self.reached_node:
            edges = self._traversed(self.reached_node, nearest)
            if len(edges):
                self.beliefs.observe_open(edges, self.settings.traverse_evidence, now)
        self.reached_node = nearest

    def _traversed(self, u, v) -> np.ndarray:
        """Edges driven from node u to node v: the edge u-v, or the followed route's hops."""
        e = self.edge_index(u, v)
        if e >= 0:
            return np.array([e])
        route = self.followed
        iu, iv = np.flatnonzero(route == u), np.flatnonzero(route == v)
        if len(iu) and len(iv) and iu[0] < iv[0] and self.route_mdp is not None:
            hops = self.route_mdp.route_edges(route[iu[0]:iv[0] + 1])
            return hops[hops >= 0]
        return np.zeros(0, dtype=np.int64)

    def edge_index(self, u: int, v: int) -> int:
        """Index of the roadmap edge between nodes u and v (either order), -1 if none."""
        u, v = min(u, v), max(u, v)
        edges = self.roadmap.edges
        i = np.searchsorted(edges[:, 0], u, side='left')
        j = np.searchsorted(edges[:, 0], u, side='right')
        k = i + np.searchsorted(edges[i:j, 1], v)
        return int(k) if k < j and edges[k, 1] == v else -1

    def _observe(self, scan: Scan, now):
        s, rm = self.settings, self.roadmap
        pose = scan.pose
        sighted = self.beliefs.sighted()
        if len(sighted):
            # Out of scan range of a sighted edge: the robot left it, still blocked.
            ends = rm.edges[sighted]
            d = point_segment_distance(pose[:2], rm.nodes[ends[:, 0]], rm.nodes[ends[:, 1]])[0]
            self.beliefs.end_sighting(sighted[d > scan.range_max + s.scan_block_distance])
        points = scan_points(pose, scan.ranges, scan.angle_min, scan.angle_increment,
                             scan.range_min, scan.range_max)
        if self.mapped is not None:
            points = points[~self.mapped(points)]      # walls of the map are not news
        edges, _ = blocked_edges(points, rm.nodes, rm.edges, s.scan_block_distance,
                                 s.scan_min_hits, center=pose[:2], radius=scan.range_max)
        if len(edges) and s.scan_evidence > 0.0:
            self.beliefs.see_blocked(edges, s.scan_evidence, now)

    # ------------------------------------------------------------------ solving
    def _solve(self, mean):
        t0 = time.perf_counter()
        s, previous = self.settings, self.route_mdp
        mdp = RouteMDP(self.roadmap, self.goal_node, success=mean,
                       nominal_speed=s.nominal_speed, failure_cost=s.blocked_cost,
                       gamma=s.gamma, persistent=self.beliefs.lasting())
        if s.solver == 'q_learning':
            iterations = self._learn(mdp)
        else:
            warm = (previous.V if previous is not None and previous.goal == mdp.goal
                    and len(previous.V) == len(mdp.V) else None)
            sol = mdp.solve(s.solver, tol=s.tolerance, V0=warm, max_iter=s.max_iterations)
            iterations = sol.iterations
            if not sol.converged:
                self._notes.append(('warning', f'{s.solver} stopped after {sol.iterations} '
                                               'iterations without converging'))
        self.route_mdp = mdp
        self._solved_mean = mean.copy()
        self._need_solve = False
        self.solves += 1
        self._solve_info = {'solver': s.solver, 'iterations': int(iterations),
                            'solve_time': time.perf_counter() - t0}

    def _learn(self, mdp) -> int:
        """Q-learning on the route env from the current node; the MDP adopts its policy.

        The table carries over from re-solve to re-solve toward one goal (the agent's
        memory of the route values), and each re-solve first moves it by what the model
        says the new evidence changed: :meth:`RouteMDP.retry_q` of the beliefs now minus
        that of the beliefs the table was learned on. A blocker's evidence touches the
        values of every state upstream of its edge; learned by experience alone, a
        running mean whose old samples predate the sighting, they lagged by seconds of
        scans (the robot stood at the blocker while the table still chose its edge). A new
        goal or roadmap starts from the model's values outright. What the retry model
        leaves out (failures that last the visit: going round instead of retrying), the
        agent learns from the env's experience.
        """
        s = self.settings
        env = RouteEnv(mdp, start=self.current_node,
                       max_episode_steps=Q_EPISODE_HOPS * (len(mdp.shortest_route(
                           self.current_node)) + Q_EPISODE_SLACK))
        # The extra 'just found blocked' states come and go with the lasting edges; a table
        # learned for another layout would put its rows on the wrong states.
        layout = (mdp.goal, mdp.state_node.tobytes(), mdp.blocked_slot.tobytes())
        model = mdp.retry_q(mdp.success)
        agent = self.agent
        if agent is None or self.agent_layout is None or self.agent_layout[0] != mdp.goal:
            q_init = model
        else:
            if self.agent_layout == layout:
                known = agent.q_table
            else:
                # Same goal, other extra states: a node keeps its row, an extra state takes
                # its node's (the ways on from there, less the edge just found blocked).
                known = agent.q_table[:self.roadmap.n_nodes][mdp.state_node]
            then, ok = mdp.retry_q(self._learned_success), np.isfinite(known) & mdp.action_mask
            q_init = model.copy()
            q_init[ok] = known[ok] + (model[ok] - then[ok])
        if agent is not None and self.agent_layout == layout:
            agent.set_env(env)
            agent.q_table[...] = q_init
        else:
            self.agent = agent = BatchQLearning(
                env, n_envs=s.q_learning_envs, learning_rate=s.q_learning_rate,
                gamma=s.gamma, exploration_initial_eps=s.q_exploration_initial_eps,
                exploration_final_eps=s.q_exploration_final_eps,
                exploration_fraction=s.q_exploration_fraction, q_init=q_init, seed=s.seed)
            self.agent_layout = layout
        self._learned_success = mdp.success.copy()
        agent.learn(s.q_learning_steps)
        q = np.where(mdp.action_mask, agent.q_table, -np.inf)
        mdp.set_policy(q.argmax(axis=1), V=np.where(mdp.state_reachable, q.max(axis=1), 0.0))
        return agent.num_timesteps

    # ------------------------------------------------------------------ deciding
    def _decide(self):
        chooser = self.chooser
        chooser.margin = self.settings.switch_margin
        self.followed = chooser.update(self.route_mdp, self.current_node,
                                       doubted=self.beliefs.doubted(),
                                       near_plan=self._near_plan())
        if chooser.switched is not None:
            before, after = chooser.switched
            onto = 'plan' if chooser.mode == 'plan' else 'roadmap route'
            self._notes.append(('info', f'route switch: expected {before:.1f} s -> '
                                        f'{after:.1f} s ({onto})'))

    def _near_plan(self) -> bool:
        if self.pose is None or len(self.plan) == 0:
            return True
        return distance_to_polyline(self.pose[:2], self.plan) \
            <= 2 * self.settings.node_reached_distance

    def _route_points(self):
        """The route polyline: the robot, then the rest of the plan or the roadmap route.

        Returns ``(points (K, 2) [m], key)``; the route is news when the key changes.
        """
        plan, nodes = self.plan, self.roadmap.nodes
        robot = self.pose[:2] if self.pose is not None else None
        if self.chooser.mode == 'plan':
            if robot is None:
                return plan, (('plan', -1), self.current_node)
            i = nearest_segment(robot, plan)
            return np.vstack([robot, plan[i + 1:]]), (('plan', i), self.current_node)
        route = self.followed
        pts = nodes[route]
        if robot is not None and len(route) >= 2 and (
                np.linalg.norm(robot - pts[0]) <= self.settings.node_reached_distance
                or np.linalg.norm(robot - pts[1]) < np.linalg.norm(pts[0] - pts[1])):
            pts = pts[1:]          # at the first node, or already on the way to the second
        if robot is not None:
            pts = np.vstack([robot, pts])
        if len(pts) == 0 or np.linalg.norm(pts[-1] - plan[-1]) > 1e-6:
            pts = np.vstack([pts, plan[-1]])
        return pts, (('roadmap', tuple(route.tolist())), self.current_node)

    def _status(self) -> dict:
        """The decision status in plain JSON types: where, whither, why, and the solve."""
        route, mdp, b = self.followed, self.route_mdp, self.beliefs
        blocked = b.blocked(self.settings.blocked_belief)
        return {
            'current_node': int(self.current_node),
            'goal_node': int(self.goal_node),
            'following': self.chooser.mode,
            'route_nodes': [int(v) for v in route],
            'next_edge': [int(route[0]), int(route[1])] if len(route) >= 2 else None,
            'expected_time_to_goal': _finite(mdp.route_time(route)),
            'mdp_expected_time': _finite(mdp.expected_time(self.current_node)),
            'blocked_edges': [[int(u), int(v)] for u, v in self.roadmap.edges[blocked]],
            'blocked_beliefs': [round(float(x), 4) for x in b.mean[blocked]],
            'solver': self._solve_info['solver'],
            'iterations': self._solve_info['iterations'],
            'solve_time': self._solve_info['solve_time'],
            'rejected_scans': self.rejected_scans,
        }


def pose_problem(pose) -> Optional[str]:
    """Why a map-frame pose ``(x, y, yaw)`` [m, m, rad] is unusable, or None."""
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape != (3,):
        return f'a pose has 3 values (x, y, yaw), not {p.size}'
    if not np.isfinite(p).all():
        return 'non-finite pose'
    if np.abs(p[:2]).max() > MAX_COORDINATE:
        return f'pose out of range: more than {MAX_COORDINATE:g} m from the origin'
    return None


def points_problem(points, what: str = 'plan point') -> Optional[str]:
    """Why map-frame points (K, 2) [m] are unusable (non-finite or out of range), or None."""
    points = np.asarray(points, dtype=np.float64)
    if not np.isfinite(points).all():
        return f'non-finite {what}'
    if points.size and np.abs(points).max() > MAX_COORDINATE:
        return f'{what} out of range: more than {MAX_COORDINATE:g} m from the origin'
    return None


def _finite(value):
    return float(value) if math.isfinite(value) else None
