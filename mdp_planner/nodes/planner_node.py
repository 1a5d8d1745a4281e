"""planner_node: global plans on the roadmap (or the grid), published latched on ``plan``.

Subscribes ``map``, ``roadmap``, ``keepout_mask`` (latched), ``odom`` and ``goal_pose``;
publishes a nav_msgs/Path in the map frame, or an empty one with a logged error for a
goal it cannot plan to. All planning runs in one worker thread; callbacks only hand
messages over.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import fields

import numpy as np
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.msg import Odometry, Path
from rclpy.node import Node
from visualization_msgs.msg import MarkerArray

from mdp_planner.core.global_planner import GRAPHS, GlobalPlanner, PlanSettings
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.core.roadmap import Roadmap
from mdp_planner.core.search import ALGORITHMS
from mdp_planner.core.smoothing import METHODS
from mdp_planner.nodes.conversions import (markers_to_graph, msg_to_grid, path_to_msg,
                                           pose_xy_yaw)
from mdp_planner.nodes.parameters import Param, ParameterSet
from mdp_planner.nodes.qos import LATCHED, RELIABLE
from mdp_planner.nodes.spin import spin_node
from mdp_planner.package_paths import DEFAULT_START_POSE


def _check_start(value):
    if len(value) not in (2, 3):
        return 'must be [x, y] or [x, y, yaw] (m, m, rad)'
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value):
        return 'must hold finite numbers'
    return None


PARAMS = [
    Param('algorithm', 'dijkstra', 'Graph search: Dijkstra, A* (Euclidean heuristic) or '
          'BFS (fewest edges)', choices=ALGORITHMS),
    Param('graph', 'roadmap', 'Search the PRM roadmap, or the 8-connected inflated grid',
          choices=GRAPHS),
    Param('smoothing', 'shortcut', 'Post-processing: none, greedy shortcut, or shortcut '
          'then particle swarm over the waypoints', choices=METHODS),
    Param('robot_radius', 0.2, 'Robot radius [m] obstacles are inflated by', low=0.0,
          high=5.0),
    Param('allow_unknown', False, 'Let plans cross unknown cells'),
    Param('goal_tolerance', 0.25, 'A start or goal in an obstacle moves to the nearest free '
          'point within this distance [m], else it is rejected', low=0.0, high=10.0),
    Param('frame_id', 'map', 'The map frame: goals must be given in it, plans are in it',
          check=lambda v: None if v.strip() else 'must not be empty'),
    Param('connect_k', 10, 'Roadmap nodes the start and the goal each connect to',
          low=1, high=100),
    Param('keepout_weight', 1.0, 'Extra cost per metre in a graded keepout cell, per unit '
          'of mask value / 100 (lethal mask cells are always forbidden)', low=0.0,
          high=1000.0),
    Param('pso_particles', 24, 'PSO smoothing: swarm size', low=2, high=1000),
    Param('pso_iterations', 60, 'PSO smoothing: iterations', low=1, high=10000),
    Param('pso_radius', 0.5, 'PSO smoothing: how far a waypoint may move [m]', low=0.01,
          high=10.0),
    Param('pso_inertia', 0.7298, 'PSO inertia weight w', low=0.0, high=1.5),
    Param('pso_c1', 1.49618, 'PSO cognitive weight c1', low=0.0, high=4.0),
    Param('pso_c2', 1.49618, 'PSO social weight c2', low=0.0, high=4.0),
    Param('seed', 0, 'Random seed of the PSO smoothing', low=0, high=2**31 - 1),
    Param('start', list(DEFAULT_START_POSE), 'Start pose [x, y, yaw] (m, m, rad) used while '
          'no odom and no initialpose has arrived', check=_check_start),
]
SETTINGS = {f.name for f in fields(PlanSettings)}
START_GRACE = 2.0  # [s wall] a goal waits this long after start-up for the first odometry


def _decimal_resolution(grid: OccupancyGrid) -> OccupancyGrid:
    """Undo the float32 rounding of ``info.resolution`` (0.05 arrives as 0.0500000007).

    map_server resolutions are short decimals; the shortest decimal that rounds to the
    same float32 recovers the YAML value, so the planner's cells line up exactly with the
    map every other node loads from the file (a plan that grazes an inflated corner is
    then free for them too).
    """
    res = float(str(np.float32(grid.resolution)))
    if res == grid.resolution or np.float32(res) != np.float32(grid.resolution):
        return grid
    return OccupancyGrid(grid.data, res, grid.origin)


class PlannerNode(Node):
    """Plan from the robot to each goal and publish the plan (latched).

    The start is ``odom`` (else ``initialpose``, else the ``start`` parameter). Every goal
    is attached to the roadmap, searched (``algorithm``), optionally smoothed
    (``smoothing``); each pose faces along the path, the last one carries the goal's
    orientation. A new goal, map, roadmap, keepout mask or parameter set replans; an
    identical plan is never published twice. Bad input (outside the map, in an obstacle
    beyond ``goal_tolerance``, unreachable, NaN, wrong frame) logs an error and publishes
    an empty Path. Until a roadmap arrives it plans on the 8-connected grid.
    """

    def __init__(self, **kwargs):
        super().__init__('planner_node', **kwargs)
        self.planner = GlobalPlanner()
        self._cond = threading.Condition()
        self._inbox = {}            # latest unprocessed map / roadmap / keepout messages
        self._goal = None           # latest goal message
        self._goal_new = False
        self._replan = False
        self._stop = False
        self._odom = None           # (x, y, yaw) from odom
        self._initial = None        # (x, y, yaw) from initialpose
        self._last_key = None       # what was last published, to skip identical plans
        self.plans_published = 0
        self.last_plan = None       # the core Plan behind the last publication
        self.params = ParameterSet(self, PARAMS, on_change=self._on_params)
        self.plan_pub = self.create_publisher(Path, 'plan', LATCHED)
        self.create_subscription(OccupancyGridMsg, 'map', self.map_callback, LATCHED)
        self.create_subscription(MarkerArray, 'roadmap', self.roadmap_callback, LATCHED)
        self.create_subscription(OccupancyGridMsg, 'keepout_mask', self.keepout_callback,
                                 LATCHED)
        self.create_subscription(Odometry, 'odom', self.odom_callback, RELIABLE)
        self.create_subscription(PoseWithCovarianceStamped, 'initialpose',
                                 self.initialpose_callback, RELIABLE)
        self.create_subscription(PoseStamped, 'goal_pose', self.goal_callback, RELIABLE)
        self._started = time.monotonic()
        self._worker = threading.Thread(target=self._run, name='planner', daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------ callbacks
    def _post(self, **items):
        with self._cond:
            for key, value in items.items():
                if key in ('map', 'roadmap', 'keepout'):
                    self._inbox[key] = value
                else:
                    setattr(self, key, value)
            self._cond.notify()

    def map_callback(self, msg):
        """A new map (converted in the worker)."""
        self._post(map=msg)

    def roadmap_callback(self, msg):
        """A new roadmap marker array."""
        self._post(roadmap=msg)

    def keepout_callback(self, msg):
        """A new keepout-filter mask."""
        self._post(keepout=msg)

    def odom_callback(self, msg):
        """Remember the robot pose (odom is taken to coincide with the map frame)."""
        first = self._odom is None
        self._odom = pose_xy_yaw(msg.pose.pose)
        if first and self._goal is not None:
            self._post(_replan=True)  # a goal held for the robot's pose

    def initialpose_callback(self, msg):
        """Remember an RViz initial pose as the start (used while no odom arrives)."""
        frame = self.params['frame_id']
        if msg.header.frame_id != frame:
            self.get_logger().error(f'ignoring initialpose in frame "{msg.header.frame_id}":'
                                    f' it must be in "{frame}"')
            return
        self._initial = pose_xy_yaw(msg.pose.pose)

    def goal_callback(self, msg):
        """A new goal: plan to it."""
        self._post(_goal=msg, _goal_new=True)

    def _on_params(self, names):
        self._post(_replan=True)

    # ------------------------------------------------------------------ worker
    def _run(self):
        while True:
            with self._cond:
                while not (self._stop or self._inbox or self._goal_new or self._replan):
                    self._cond.wait()
                if self._stop:
                    return
                inbox, self._inbox = self._inbox, {}
                goal, goal_new = self._goal, self._goal_new
                replan = self._replan or bool(inbox)
                self._goal_new = self._replan = False
            try:
                self._apply(inbox)
                # Inflate the map and re-check the roadmap as soon as they arrive, not when
                # the first goal does.
                self.planner.prepare(self._settings())
                if goal is not None and (goal_new or replan):
                    self._plan(goal)
            except Exception as exc:  # the worker must survive anything
                self.get_logger().error(f'planning failed: {type(exc).__name__}: {exc}')
                self._publish(np.zeros((0, 2)), None)

    def _apply(self, inbox):
        log = self.get_logger()
        if 'map' in inbox:
            try:
                grid = _decimal_resolution(msg_to_grid(inbox['map']))
            except ValueError as exc:
                log.error(f'ignoring malformed map: {exc}')
            else:
                self.planner.set_map(grid)
                log.info(f'map: {grid.width} x {grid.height} cells at {grid.resolution} m')
        if 'keepout' in inbox:
            msg = inbox['keepout']
            if msg.info.width == 0 or msg.info.height == 0:
                self.planner.set_keepout(None)
                log.info('keepout mask cleared')
            else:
                try:
                    self.planner.set_keepout(_decimal_resolution(msg_to_grid(msg)))
                    log.info('keepout mask received')
                except ValueError as exc:
                    log.error(f'ignoring malformed keepout mask: {exc}')
        if 'roadmap' in inbox:
            try:
                nodes, edges = markers_to_graph(inbox['roadmap'])
                roadmap = Roadmap.from_graph(nodes, edges)
            except ValueError as exc:
                log.error(f'ignoring malformed roadmap: {exc}')
            else:
                self.planner.set_roadmap(roadmap if roadmap.n_nodes else None)
                log.info(f'roadmap: {roadmap.n_nodes} nodes, {roadmap.n_edges} edges')

    def _settings(self) -> PlanSettings:
        return PlanSettings(**{k: v for k, v in self.params.values.items() if k in SETTINGS})

    def _start(self):
        if self._odom is not None:
            return self._odom
        if self._initial is not None:
            return self._initial
        return tuple(self.params['start'][:2])

    def _plan(self, goal: PoseStamped):
        log = self.get_logger()
        values = dict(self.params.values)
        frame = values['frame_id']
        gx, gy, gyaw = pose_xy_yaw(goal.pose)
        error = ''
        if goal.header.frame_id != frame:
            error = (f'goal is in frame "{goal.header.frame_id}", not the map frame '
                     f'"{frame}"')
        elif not all(math.isfinite(v) for v in (gx, gy, gyaw)):
            error = f'goal pose is not finite: ({gx}, {gy}, yaw {gyaw})'
        if error:
            log.error(f'rejected goal: {error}; publishing an empty plan')
            self._publish(np.zeros((0, 2)), None)
            return
        if self.planner.grid is None:
            # A restarted planner can hear a goal before the latched map: keep the goal and
            # plan when the map arrives, rather than reject it.
            log.info('goal received before the map: planning when the map arrives')
            return
        wait = START_GRACE - (time.monotonic() - self._started)
        if self._odom is None and self._initial is None and wait > 0.0:
            log.info('goal received before odometry: waiting for the robot pose')
            threading.Timer(wait, self._post, kwargs={'_replan': True}).start()
            return
        settings = self._settings()
        start = self._start()
        t0 = time.perf_counter()
        plan = self.planner.plan(start[:2], (gx, gy), settings)
        elapsed = (time.perf_counter() - t0) * 1000.0
        for note in plan.notes:
            log.warning(note)
        if not plan.ok:
            log.error(f'no plan from ({start[0]:.3f}, {start[1]:.3f}) to ({gx:.3f}, {gy:.3f}):'
                      f' {plan.error}; publishing an empty plan')
            self._publish(np.zeros((0, 2)), None, plan)
            return
        if self._publish(plan.points, gyaw, plan):
            log.info(f'plan: {len(plan.points)} poses, {plan.length:.2f} m on the {plan.graph} '
                     f'({settings.algorithm}, smoothing {settings.smoothing}) in '
                     f'{elapsed:.1f} ms')

    def _publish(self, points, final_yaw, plan=None) -> bool:
        """Publish unless identical to the last plan; True when published."""
        frame = self.params['frame_id']
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        key = (frame, pts.tobytes(), None if final_yaw is None else float(final_yaw))
        if key == self._last_key:
            return False
        msg = path_to_msg(pts, frame, self.get_clock().now().to_msg(),
                          final_yaw=final_yaw)
        self.plan_pub.publish(msg)
        self._last_key = key
        self.last_plan = plan
        self.plans_published += 1
        return True

    def destroy_node(self):
        with self._cond:
            self._stop = True
            self._cond.notify()
        if self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout=5.0)
        return super().destroy_node()


def main(args=None):
    """Run planner_node until interrupted."""
    spin_node(PlannerNode, args)


if __name__ == '__main__':
    main()
