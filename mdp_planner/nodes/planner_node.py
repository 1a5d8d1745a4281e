"""planner_node: global plans on the roadmap (or the grid), on ``plan`` and on request.

Subscribes ``map``, ``roadmap``, ``keepout_mask`` (latched), the robot's map-frame pose
(TF or ``amcl_pose`` moved on by ``odom``: :mod:`~mdp_planner.nodes.localization`),
``initialpose`` and ``goal_pose``; publishes a nav_msgs/Path (latched) for every goal, an
empty one with a logged error for a goal it cannot plan to, and serves ``get_plan``
(nav_msgs/srv/GetPlan), Nav2's ``compute_path_to_pose`` (nav2_msgs/action/ComputePathToPose,
when nav2_msgs imports) and ``~/clear_goal`` (std_srvs/srv/Trigger: forget the goal).
Every message is checked where it arrives; a bad one is dropped with a throttled log line
and nothing is half-applied. All planning runs in one worker thread: callbacks only check
and hand over, so the executor never waits for a plan.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Optional

import numpy as np
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, Quaternion
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.msg import Odometry, Path
from nav_msgs.srv import GetPlan
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.task import Future
from std_msgs.msg import Header
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from mdp_planner.core.global_planner import GRAPHS, GlobalPlanner, Plan, PlanSettings
from mdp_planner.core.occupancy import MAX_CELLS, OccupancyGrid
from mdp_planner.core.roadmap import Roadmap
from mdp_planner.core.search import ALGORITHMS
from mdp_planner.core.smoothing import METHODS
from mdp_planner.nodes import localization
from mdp_planner.nodes.conversions import (markers_to_graph, msg_to_grid, path_to_msg,
                                           quaternion_to_yaw, roadmap_from_cdr)
from mdp_planner.nodes.lifecycle import ManagedNode
from mdp_planner.nodes.localization import MapPose
from mdp_planner.nodes.parameters import Param, ParameterSet
from mdp_planner.nodes.polled import Gate
from mdp_planner.nodes.qos import LATCHED, ODOM_QUEUE, RELIABLE
from mdp_planner.nodes.spin import spin_node
from mdp_planner.nodes.validation import (DropLog, check_frame, check_occupancy_grid,
                                          check_pose_stamped,
                                          check_pose_with_covariance_stamped,
                                          check_roadmap_markers)
from mdp_planner.package_paths import DEFAULT_START_POSE

try:
    from nav2_msgs.action import ComputePathToPose
    NAV2_MSGS_ERROR = ''
except ImportError as exc:  # a pip-only set-up whose interface build failed
    ComputePathToPose = None
    NAV2_MSGS_ERROR = str(exc)

START_GRACE = 2.0  # [s wall] a goal waits this long after start-up for the first robot pose
# [s wall] a goal waits this long for the latched keepout mask of a publisher already there
# (matched after map and roadmap: a plan without it may cross a keepout zone)
KEEPOUT_WAIT = 2.0
# [s wall] ... and for the roadmap (``graph: roadmap``): without it the first plan is on
# the grid, 4.4 s on warehouse (building the grid graph), against 0.3-0.6 s for map_node
# to build the roadmap after it published the map
ROADMAP_WAIT = 3.0


def _check_start(value):
    if len(value) not in (2, 3):
        return 'must be [x, y] or [x, y, yaw] (m, m, rad)'
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value):
        return 'must hold finite numbers'
    return None


def _check_planner_ids(value):
    if not all(isinstance(v, str) and v.strip() for v in value):
        return 'must be a list of non-empty names'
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
          'point within this distance [m], else it is rejected (get_plan: the request\'s '
          'tolerance, capped at this)', low=0.0, high=10.0),
    Param('frame_id', 'map', 'The map frame: goals must be given in it, plans are in it',
          check=check_frame),
    Param('max_map_cells', MAX_CELLS, 'Most cells a map or keepout mask message may have; '
          'a larger one is dropped (as map_node\'s max_map_cells bounds its files)',
          low=1, high=2**40),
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
          'no map-frame robot pose and no initialpose has arrived', check=_check_start),
    Param('planning_timeout', 5.0, 'compute_path_to_pose: a goal with no plan after this long '
          '[s, wall clock] ends with error code TIMEOUT', low=0.01, high=3600.0),
    Param('map_wait', 5.0, 'get_plan / compute_path_to_pose before the first map: the '
          'request waits this long [s, wall clock] for it (as Nav2\'s planner server waits '
          'for its costmap), then is answered with an empty plan', low=0.0, high=3600.0),
    Param('planner_ids', ['GridBased'], 'compute_path_to_pose: planner_id values answered '
          '(an empty planner_id always is; any other is INVALID_PLANNER, as in Nav2). '
          "GridBased is the id Nav2's default behaviour trees ask for",
          check=_check_planner_ids),
    *localization.PARAMS,
]


def xy_yaw(pose):
    """``(x, y, yaw)`` [m, m, rad] of a Pose that passed validation.

    The quaternion is normalised first (validation lets a norm 1 +- 0.01 through): the
    yaw formula holds for unit quaternions only.
    """
    q = pose.orientation
    n = math.hypot(q.x, q.y, q.z, q.w)
    unit = Quaternion(x=q.x / n, y=q.y / n, z=q.z / n, w=q.w / n)
    return pose.position.x, pose.position.y, quaternion_to_yaw(unit)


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


@dataclass
class PlanRequest:
    """One plan to make, checked: goal (x, y, yaw) [m, m, rad] in the map frame.

    ``start`` (x, y) [m], or None for the robot's pose; ``tolerance`` [m] is the goal's
    snap radius (None: ``goal_tolerance``); a request still queued at ``deadline``
    [s, time.monotonic()] is answered with code ``timeout``; ``source`` names the caller.
    """

    goal: tuple
    start: Optional[tuple] = None
    tolerance: Optional[float] = None
    deadline: float = math.inf
    source: str = 'get_plan'
    future: Future = field(default_factory=Future)
    received: float = field(default_factory=time.monotonic)  # [s wall]


@dataclass
class PlanOutcome:
    """What a request got: ``path`` (empty on failure), ``error`` and ``code`` as in Plan.

    ``code`` is '' on success, else one of global_planner.ERROR_CODES (Nav2's
    ComputePathToPose error names in lower case); ``planning_time`` [s].
    """

    path: Path
    plan: Optional[Plan] = None
    error: str = ''
    code: str = ''
    planning_time: float = 0.0

    @property
    def ok(self) -> bool:
        """True when ``path`` is a plan."""
        return not self.code


@dataclass
class _Goal:
    """A goal_pose message, checked where it arrived: (x, y, yaw) or why it is refused."""

    xy_yaw: tuple
    error: str = ''
    received: float = field(default_factory=time.monotonic)  # [s wall]


class PlannerNode(ManagedNode):
    """Plan from the robot to each goal and publish the plan (latched); plan on request.

    The start is the robot's map-frame pose (else ``initialpose``, else the ``start``
    parameter); an odometry pose is never taken for it. Every goal
    is attached to the roadmap, searched (``algorithm``), optionally smoothed
    (``smoothing``); each pose faces along the path, the last one carries the goal's
    orientation. Every goal gets a plan published, unless a newer goal arrives before
    the worker reaches it: that older goal is superseded (logged at info, counted in
    ``goals_superseded``) and only the newest is planned. A new map, roadmap, keepout mask
    or parameter set replans the current goal, published only when the plan changes.
    A goal that cannot be planned (outside the map, in an obstacle beyond
    ``goal_tolerance``, unreachable, NaN, wrong frame) logs an error and publishes an
    empty Path. Until a roadmap arrives it plans on the 8-connected grid.

    ``get_plan`` plans from the request's start to its goal without touching ``plan``;
    ``compute_path_to_pose`` does the same through :meth:`request_plan` with Nav2's result
    (path, planning_time, error_code, error_msg), ``planning_timeout`` and cancel. A
    request made before the first map waits up to ``map_wait`` for it (and one from the
    robot's pose, for that pose as a goal does).
    ``~/clear_goal`` forgets the current goal (no replan of it on a new map) and publishes
    an empty plan: the way to stop a goal given on ``goal_pose``.
    """

    LAZY_CLOCK = True  # sim time read when asked (ManagedNode.now)

    def __init__(self, **kwargs):
        super().__init__('planner_node', **kwargs)
        # Not self.get_logger() itself: resolved at each drop, so a replaced logger hears it.
        self._drops = DropLog(SimpleNamespace(warning=lambda m: self.get_logger().warning(m)))
        self.plans_published = 0
        self.goals_superseded = 0
        self.dropped = Counter()    # messages dropped at the boundary, per topic
        self.compute_path_server = None
        self._worker = None
        self.params = ParameterSet(self, PARAMS, on_change=self.when_configured(self._on_params))
        self.autostart()

    def configure(self):
        """Fresh planning state, the pose source, topics, services and the worker thread."""
        self.planner = GlobalPlanner()
        self._cond = threading.Condition()
        self._inbox = {}            # latest unprocessed map / roadmap / keepout messages
        self._goal = None           # latest _Goal
        self._goal_seq = 0          # goals received
        self._goal_taken = 0        # goals the worker has seen
        self._goal_waiting = False  # the current goal waits for a map or a robot pose
        self._requests = []         # queued PlanRequests, answered first come first served
        self._held = []             # requests that came before the map, waiting for it
        self._clears = []           # clear_goal Futures the worker has not answered yet
        self._actions = {}          # compute_path_to_pose goal id -> its request's Future
        self._replan = False
        self._stop = False
        self._pose_seen = False     # the map-frame robot pose has been there
        self._initial = None        # (x, y, yaw) from initialpose
        self._last_key = None       # what was last published, to skip identical replans
        self._grace = None          # the one timer that replans when a wait is over
        self._keepout_seen = False  # a keepout_mask message (a mask or an empty grid) came
        self._roadmap_seen = False  # a roadmap message came (good or not)
        self._latched_deadlines = {}  # input -> [s wall] goals wait for it until then
        self.last_plan = None       # the core Plan behind the last publication
        # Odometry and the pose topic wake the executor only until the first pose; then
        # they queue, and each plan reads them (at 20 Hz they cost more than the plans).
        self._pose_inputs = Gate(self)
        self.localization = MapPose(self, self.params, self._drop, gate=self._pose_inputs)
        # The worker triggers this after answering a request: it wakes the executor, which
        # then resumes the service coroutine awaiting the answer. Both in a reentrant group:
        # in the default (mutually exclusive) one a waiting coroutine would hold back every
        # other callback of the node, this guard condition included.
        self._requests_group = ReentrantCallbackGroup()
        self._answered = self.create_guard_condition(lambda: None,
                                                     callback_group=self._requests_group)
        self.plan_pub = self.create_lifecycle_publisher(Path, 'plan', LATCHED)
        self.create_subscription(OccupancyGridMsg, 'map', self.map_callback, LATCHED)
        # roadmap raw: read in the worker by cdr (rclpy's deserializer takes ~0.2 s on
        # warehouse).
        self._roadmap_topic = self.create_subscription(
            MarkerArray, 'roadmap', self.roadmap_callback, LATCHED, raw=True).topic_name
        self._keepout_topic = self.create_subscription(
            OccupancyGridMsg, 'keepout_mask', self.keepout_callback, LATCHED).topic_name
        self._pose_inputs.subscribe(Odometry, 'odom', self.odom_callback, ODOM_QUEUE)
        self.create_subscription(PoseWithCovarianceStamped, 'initialpose',
                                 self.initialpose_callback, RELIABLE)
        self.create_subscription(PoseStamped, 'goal_pose', self.goal_callback, RELIABLE)
        self.create_service(GetPlan, 'get_plan', self.get_plan_callback,
                            callback_group=self._requests_group)
        self.create_service(Trigger, '~/clear_goal', self.clear_goal_callback,
                            callback_group=self._requests_group)
        if ComputePathToPose is None:
            self.get_logger().error(
                f'nav2_msgs cannot be imported ({NAV2_MSGS_ERROR}): compute_path_to_pose is '
                'not served. Build it with `make` (mdp_planner/tools/build_interfaces.py) or '
                'source a ROS 2 distro with nav2_msgs; goal_pose and get_plan work without it.')
        else:
            self.compute_path_server = ActionServer(
                self, ComputePathToPose, 'compute_path_to_pose', self.compute_path_callback,
                cancel_callback=self.compute_path_cancel_callback,
                callback_group=self._requests_group)
        self._started = time.monotonic()
        self._worker = threading.Thread(target=self._run, name='planner', daemon=True)
        self._worker.start()

    def activate(self):
        """Publish a plan for the goal held (one that came while inactive was not)."""
        with self._cond:
            self._last_key = None
            self._replan = self._replan or self._goal is not None
            self._cond.notify()

    def cleanup(self):
        """Stop the worker (queued requests are answered 'shutting down')."""
        if self.compute_path_server is not None:
            self.compute_path_server.destroy()
            self.compute_path_server = None
        if self._worker is None:
            return  # configure failed before the worker
        if self._grace is not None:
            self._grace.cancel()
        with self._cond:
            self._stop = True
            self._cond.notify()
        if self._worker.is_alive() and threading.current_thread() is not self._worker:
            self._worker.join(timeout=5.0)
        self._worker = None

    def _drop(self, topic: str, reason: str):
        """Count a message dropped at the boundary; one throttled line per topic and cause."""
        self.dropped[topic] += 1
        self._drops.drop(topic, reason)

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
        """A new map (checked and converted in the worker)."""
        self._post(map=msg)

    def roadmap_callback(self, data):
        """A new roadmap marker array, serialized (read, checked, converted in the worker)."""
        self._post(roadmap=data)

    def keepout_callback(self, msg):
        """A new keepout-filter mask (checked and converted in the worker)."""
        self._post(keepout=msg)

    def odom_callback(self, msg):
        """Odometry moves the map pose on; its own pose (frame odom) is never the start.

        A message that is not finite or not in the odom frame is dropped.
        """
        error = self.localization.odometry(msg)
        if error:
            self._drop('odom', f'{error}; keeping the last good pose')
            return
        if not self._pose_seen and self.localization.pose() is not None:
            self._pose_seen = True
            self._pose_inputs.close()
            self._post(_replan=True)  # a goal or a request held for the robot's pose

    def robot_pose(self):
        """The robot's latest map-frame pose (Pose2D) or None, from what has queued."""
        self._pose_inputs.poll()
        return self.localization.pose()

    def initialpose_callback(self, msg):
        """Remember an RViz initial pose as the start (used while no robot pose is known)."""
        error = check_pose_with_covariance_stamped(msg, self.params['frame_id'])
        if error:
            self._drop('initialpose', f'{error}; keeping the last good pose')
            return
        self._initial = xy_yaw(msg.pose.pose)

    def goal_callback(self, msg):
        """A new goal: plan to it (it supersedes a goal the worker has not reached)."""
        error = check_pose_stamped(msg, self.params['frame_id'])
        goal = _Goal(() if error else xy_yaw(msg.pose), error or '')
        with self._cond:
            self._goal = goal
            self._goal_seq += 1
            self._cond.notify()

    def request_plan(self, goal: PoseStamped, start: Optional[PoseStamped] = None,
                     tolerance: Optional[float] = None, timeout: Optional[float] = None,
                     source: str = 'get_plan') -> Future:
        """Queue a plan from ``start`` (None: the robot's pose) to ``goal``; a Future.

        The planning call behind ``get_plan``, meant for any other server as well (a Nav2
        ComputePathToPose action: ``start=None`` when ``use_start`` is false). Poses must
        be in the map frame (an empty frame_id counts as the map frame) and finite.
        ``tolerance`` [m] is how far a goal in an obstacle may move to free space, capped
        at ``goal_tolerance`` (None: ``goal_tolerance``). The Future's result is a
        :class:`PlanOutcome`; it completes from the worker thread and wakes this node's
        executor, so ``await`` it in a coroutine callback (or poll ``done()``), never
        block on it in a callback. ``timeout`` [s]: answer 'timeout' if still queued then;
        ``source`` names the caller in log lines.
        """
        if not self.is_active:  # configured but not active: no plans served
            request = PlanRequest(goal=(), source=source)
            request.future.set_result(PlanOutcome(self._path(()), code='unknown',
                                                  error='planner_node is not active'))
            self.get_logger().warning(f'{source}: planner_node is not active; answering an '
                                      'empty plan')
            return request.future
        frame = self.params['frame_id']
        error, what = None, 'tolerance'
        for what, msg in (('goal', goal), ('start', start)):
            if msg is not None:
                # An empty frame_id is the map frame (GetPlan's convention).
                error = check_pose_stamped(msg if msg.header.frame_id else PoseStamped(
                    header=Header(frame_id=frame), pose=msg.pose), frame)
                if error:
                    break
        if not error and tolerance is not None and not (math.isfinite(tolerance)
                                                        and tolerance >= 0.0):
            what, error = 'tolerance', f'not a finite distance >= 0 m: {tolerance}'
        request = PlanRequest(
            goal=() if error else xy_yaw(goal.pose),
            start=None if error or start is None else xy_yaw(start.pose)[:2],
            tolerance=tolerance,
            deadline=math.inf if timeout is None else time.monotonic() + timeout,
            source=source)
        if error:
            code = 'tf_error' if 'frame' in error else 'unknown'
            self._drop(f'{source} {what}', f'{error}; answering an empty plan')
            request.future.set_result(PlanOutcome(self._path(()), error=f'{what}: {error}',
                                                  code=code))
            return request.future
        with self._cond:
            self._requests.append(request)
            self._cond.notify()
        return request.future

    async def get_plan_callback(self, request, response):
        """nav_msgs/srv/GetPlan: a plan from ``start`` to ``goal``, empty on failure.

        Answered by the worker while the executor keeps spinning (this coroutine waits).
        """
        outcome = await self.request_plan(request.goal, request.start, request.tolerance)
        response.plan = outcome.path
        return response

    async def clear_goal_callback(self, request, response):
        """std_srvs/srv/Trigger ``~/clear_goal``: forget the goal, publish an empty plan.

        Answered once the worker has published the empty plan (after any plan it was
        making), so a caller that hears the answer has the empty plan on ``plan``. A new
        map, roadmap or parameter set replans nothing until the next goal.
        """
        future = Future()
        with self._cond:
            goal, self._goal = self._goal, None
            self._goal_taken = self._goal_seq   # a goal not reached yet is dropped too
            self._clears.append(future)
            self._cond.notify()
        response.success = True
        response.message = await future
        if goal is not None and not goal.error:
            response.message = (f'goal ({goal.xy_yaw[0]:.3f}, {goal.xy_yaw[1]:.3f}) dropped; '
                                + response.message)
        self.get_logger().info(f'clear_goal: {response.message}')
        return response

    async def compute_path_callback(self, handle):
        """nav2_msgs ComputePathToPose: a plan through :meth:`request_plan`, Nav2's result.

        ``use_start`` false plans from the robot's pose; a ``planner_id`` other than '' or
        one of ``planner_ids`` is INVALID_PLANNER. Succeeded with the path and
        ``planning_time``; aborted with an empty path, Nav2's error code and the reason
        (TIMEOUT after ``planning_timeout``); canceled on a cancel request.
        """
        goal = handle.request
        timeout = self.params['planning_timeout']
        if goal.planner_id and goal.planner_id not in self.params['planner_ids']:
            outcome = PlanOutcome(self._path(()), code='invalid_planner', error=(
                f'planner_id "{goal.planner_id}" is not one of planner_ids '
                f'{list(self.params["planner_ids"])} (or empty)'))
            self.get_logger().error(f'compute_path_to_pose: {outcome.error}')
        else:
            future = self.request_plan(goal.goal, goal.start if goal.use_start else None,
                                       timeout=timeout, source='compute_path_to_pose')
            key = bytes(handle.goal_id.uuid)
            self._actions[key] = future
            expired = []

            def expire():
                # Wakes the await below; the worker skips a request whose Future is
                # cancelled, and a plan it finishes later is dropped.
                timer.cancel()
                expired.append(True)
                future.cancel()
            # Wall clock: planning takes wall time, and sim time may stand still.
            timer = self.create_timer(timeout, expire, callback_group=self._requests_group,
                                      clock=Clock(clock_type=ClockType.STEADY_TIME))
            try:
                outcome = await future
            finally:
                self.destroy_timer(timer)
                del self._actions[key]
            if handle.is_cancel_requested:
                self.get_logger().info('compute_path_to_pose: canceled')
                handle.canceled()
                return ComputePathToPose.Result()
            if expired or outcome is None:
                outcome = PlanOutcome(self._path(()), code='timeout', error=(
                    f'no plan within planning_timeout {timeout} s'), planning_time=timeout)
                self.get_logger().error(f'compute_path_to_pose: {outcome.error}')
        codes = ComputePathToPose.Result
        result = codes(
            path=outcome.path, error_msg=outcome.error,
            planning_time=Duration(nanoseconds=int(outcome.planning_time * 1e9)).to_msg(),
            error_code=getattr(codes, outcome.code.upper(), codes.UNKNOWN) if outcome.code
            else codes.NONE)
        if outcome.ok:
            handle.succeed()
        else:
            handle.abort()
        return result

    def compute_path_cancel_callback(self, handle):
        """Accept a cancel of a goal still planning; its execute then answers canceled."""
        future = self._actions.get(bytes(handle.goal_id.uuid))
        if future is None:
            return CancelResponse.REJECT
        future.cancel()
        return CancelResponse.ACCEPT

    def _on_params(self, names):
        self._post(_replan=True)

    # ------------------------------------------------------------------ worker
    def _run(self):
        while True:
            with self._cond:
                while not (self._stop or self._inbox or self._requests or self._replan
                           or self._clears or self._goal_seq != self._goal_taken
                           or self._held_due() <= 0.0):
                    self._cond.wait(self._held_due() if self._held else None)
                if self._stop:
                    break
                inbox, self._inbox = self._inbox, {}
                requests, self._requests = self._requests, []
                clears, self._clears = self._clears, []
                goal = self._goal
                fresh = self._goal_seq - self._goal_taken
                self._goal_taken = self._goal_seq
                replan = self._replan or bool(inbox)
                self._replan = False
            try:
                self._apply(inbox)
                # Inflate the map and re-check the roadmap as soon as they arrive, not when
                # the first goal does.
                self.planner.prepare(self._settings())
            except Exception as exc:  # the worker must survive anything
                self.get_logger().error(f'preparing the map failed: {type(exc).__name__}: '
                                        f'{exc}')
            held, self._held = self._held, []
            for request in held + requests:
                if time.monotonic() < self._hold_until(request):
                    self._held.append(request)
                else:
                    self._answer(request)
            if clears:
                self._clear(clears)
            if goal is not None and (fresh or replan):
                self._superseded(fresh - 1 + (fresh > 0 and self._goal_waiting))
                try:
                    self._plan_goal(goal, fresh > 0)
                except Exception as exc:  # the worker must survive anything
                    self.get_logger().error(f'planning failed: {type(exc).__name__}: {exc}')
                    self._publish(np.zeros((0, 2)), None, force=fresh > 0)
        with self._cond:
            requests, self._requests = self._held + self._requests, []
            clears, self._clears = self._clears, []
        for request in requests:
            request.future.set_result(PlanOutcome(self._path(()), code='unknown',
                                                  error='planner_node is shutting down'))
        for future in clears:
            future.set_result('planner_node is shutting down')

    def _hold_until(self, request: PlanRequest) -> float:
        """[s wall] Until when ``request`` waits: for a map, the robot's pose, the roadmap.

        A request from the robot's pose (``start`` None) made in the first START_GRACE
        after start-up waits for that pose, and any request for the latched inputs a goal
        waits for (:meth:`_awaited_inputs`), as a goal does. -inf: answer it now.
        """
        if self.planner.grid is None:
            return min(request.deadline, request.received + self.params['map_wait'])
        until = self._latched_until(request.received, request.source)
        if (request.start is None and self.robot_pose() is None
                and self._initial is None):
            until = max(until, self._started + START_GRACE)
        return min(request.deadline, until)

    def _held_due(self) -> float:
        """[s] Until the first held request must be answered (inf when none is held)."""
        if not self._held:
            return math.inf
        return min(map(self._hold_until, self._held)) - time.monotonic()

    def _clear(self, futures):
        """Answer clear_goal calls: the goal is gone (taken in the callback); empty plan."""
        self._goal_waiting = False
        try:
            published = self._publish(np.zeros((0, 2)), None, force=True)
            message = 'empty plan published' if published else 'inactive: nothing published'
        except Exception as exc:  # the worker must survive anything
            message = f'publishing the empty plan failed: {type(exc).__name__}: {exc}'
            self.get_logger().error(message)
        for future in futures:
            future.set_result(message)
        self._answered.trigger()

    def _superseded(self, count: int):
        if count > 0:
            self.goals_superseded += count
            self.get_logger().info(f'{count} goal(s) superseded by a newer goal before they '
                                   f'were planned: planning only the newest')

    def _apply(self, inbox):
        frame, cells = self.params['frame_id'], self.params['max_map_cells']
        log = self.get_logger()
        if 'map' in inbox:
            grid = self._grid('map', inbox['map'], frame, cells)
            if grid is not None:
                self.planner.set_map(grid)
                log.info(f'map: {grid.width} x {grid.height} cells at {grid.resolution} m')
        if 'keepout' in inbox:
            msg = inbox['keepout']
            self._keepout_seen = True
            if msg.info.width == 0 or msg.info.height == 0:
                if self.planner.keepout is not None:  # else: map_node says it has none
                    self.planner.set_keepout(None)
                    log.info('keepout mask cleared')
            else:
                mask = self._grid('keepout_mask', msg, frame, cells)
                if mask is not None:
                    self.planner.set_keepout(mask)
                    log.info('keepout mask received')
        if 'roadmap' in inbox:
            self._roadmap_seen = True
            msg = roadmap_from_cdr(inbox['roadmap'])
            error = check_roadmap_markers(msg, frame)
            if not error:
                try:
                    roadmap = Roadmap.from_graph(*markers_to_graph(msg))
                except ValueError as exc:
                    error = f'malformed roadmap: {exc}'
            if error:
                self._drop('roadmap', error)
            else:
                self.planner.set_roadmap(roadmap if roadmap.n_nodes else None)
                log.info(f'roadmap: {roadmap.n_nodes} nodes, {roadmap.n_edges} edges')

    def _grid(self, topic, msg, frame, max_cells) -> Optional[OccupancyGrid]:
        """The core grid of a checked OccupancyGrid message, or None (dropped, logged)."""
        error = check_occupancy_grid(msg, frame, max_cells)
        if not error:
            try:
                return _decimal_resolution(msg_to_grid(msg))
            except ValueError as exc:
                error = f'malformed grid: {exc}'
        self._drop(topic, f'{error} (max_map_cells {max_cells})' if 'too large' in error
                   else error)
        return None

    def _settings(self) -> PlanSettings:
        return PlanSettings.from_dict(self.params.values)

    def _start(self):
        pose = self.robot_pose()
        if pose is not None:
            return tuple(pose[:3])
        if self._initial is not None:
            return self._initial
        return tuple(self.params['start'][:2])

    def _compute(self, request: PlanRequest):
        """Plan ``request`` now: ``(Plan, start, settings, seconds)``; notes logged."""
        settings = self._settings()
        start = request.start if request.start is not None else self._start()[:2]
        tolerance = None
        if request.tolerance is not None:
            tolerance = min(request.tolerance, settings.goal_tolerance)
        t0 = time.perf_counter()
        plan = self.planner.plan(start, request.goal[:2], settings, goal_tolerance=tolerance)
        elapsed = time.perf_counter() - t0
        for note in plan.notes:
            self.get_logger().warning(note)
        return plan, start, settings, elapsed

    def _answer(self, request: PlanRequest):
        """Answer one queued request (its Future) and wake the executor."""
        if request.future.cancelled():
            return  # canceled or timed out while queued: nobody waits for it
        try:
            if time.monotonic() > request.deadline:
                outcome = PlanOutcome(self._path(()), code='timeout',
                                      error='the request waited past its timeout')
            else:
                plan, _, _, elapsed = self._compute(request)
                if plan.ok:
                    outcome = PlanOutcome(self._path(plan.points, request.goal[2]), plan,
                                          planning_time=elapsed)
                else:
                    outcome = PlanOutcome(self._path(()), plan, plan.error, plan.code,
                                          elapsed)
            if not outcome.ok:
                self.get_logger().error(f'{request.source}: {outcome.error}; answering an '
                                        f'empty plan')
        except Exception as exc:  # the worker must survive anything
            outcome = PlanOutcome(self._path(()), code='unknown',
                                  error=f'planning failed: {type(exc).__name__}: {exc}')
            self.get_logger().error(outcome.error)
        request.future.set_result(outcome)
        self._answered.trigger()

    def _plan_goal(self, goal: _Goal, fresh: bool):
        """Plan to the current goal and publish; ``fresh``: a new goal, always answered."""
        log = self.get_logger()
        self._goal_waiting = False
        if goal.error:
            if fresh:
                self._drop('goal_pose', f'{goal.error}; publishing an empty plan')
                self._publish(np.zeros((0, 2)), None, force=True)
            return
        if self.planner.grid is None:
            # A restarted planner can hear a goal before the latched map: keep the goal and
            # plan when the map arrives, rather than reject it.
            log.info('goal received before the map: planning when the map arrives')
            self._goal_waiting = True
            return
        wait = START_GRACE - (time.monotonic() - self._started)
        if self.robot_pose() is None and self._initial is None and wait > 0.0:
            log.info('goal received before the robot pose: waiting for it')
            self._wait(wait)
            return
        wait = self._latched_until(goal.received) - time.monotonic()
        if wait > 0.0:
            self._wait(wait)
            return
        plan, start, settings, elapsed = self._compute(PlanRequest(goal.xy_yaw))
        gx, gy, gyaw = goal.xy_yaw
        if not plan.ok:
            log.error(f'no plan from ({start[0]:.3f}, {start[1]:.3f}) to ({gx:.3f}, '
                      f'{gy:.3f}): {plan.error}; publishing an empty plan')
            self._publish(np.zeros((0, 2)), None, plan, force=fresh)
            return
        if self._publish(plan.points, gyaw, plan, force=fresh):
            log.info(f'plan: {len(plan.points)} poses, {plan.length:.2f} m on the {plan.graph} '
                     f'({settings.algorithm}, smoothing {settings.smoothing}) in '
                     f'{elapsed * 1e3:.1f} ms')

    def _awaited_inputs(self):
        """(name, wait [s]) of the latched inputs a plan should not go without.

        The keepout mask, and the roadmap where ``graph`` is roadmap, while a publisher of
        it is there but nothing has come from it: in a stack of processes the planner can
        match map_node's map before its other topics.
        """
        if not self._keepout_seen and self.count_publishers(self._keepout_topic) > 0:
            yield 'keepout mask', KEEPOUT_WAIT
        if (self.params['graph'] == 'roadmap' and not self._roadmap_seen
                and self.count_publishers(self._roadmap_topic) > 0):
            yield 'roadmap', ROADMAP_WAIT

    def _latched_until(self, received: float, what: str = 'goal') -> float:
        """[s wall] Until when a goal (or request) received at ``received`` waits for inputs.

        -inf when it waits for none. Each input is waited for once: a publisher that never
        sends costs one wait.
        """
        until = -math.inf
        for name, limit in self._awaited_inputs():
            if name not in self._latched_deadlines:
                self._latched_deadlines[name] = received + limit
                self.get_logger().info(f'{what} received before the {name}: waiting for it')
            until = max(until, self._latched_deadlines[name])
        return until

    def _wait(self, seconds: float):
        """Hold the current goal; replan when something arrives or ``seconds`` [s] pass."""
        self._goal_waiting = True
        if self._grace is not None:
            self._grace.cancel()
        self._grace = threading.Timer(seconds, self._post, kwargs={'_replan': True})
        self._grace.daemon = True
        self._grace.start()

    def _path(self, points, final_yaw=None) -> Path:
        return path_to_msg(np.asarray(points, dtype=np.float64).reshape(-1, 2),
                           self.params['frame_id'], self.now().to_msg(),
                           final_yaw=final_yaw)

    def _publish(self, points, final_yaw, plan=None, force=False) -> bool:
        """Publish unless identical to the last plan and not ``force``; True when published.

        A new goal always gets an answer (``force``); a replan that changes nothing does
        not repeat itself.
        """
        if not self.is_active:
            return False  # activate publishes the current goal's plan
        frame = self.params['frame_id']
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        key = (frame, pts.tobytes(), None if final_yaw is None else float(final_yaw))
        if key == self._last_key and not force:
            return False
        self.plan_pub.publish(self._path(pts, final_yaw))
        self._last_key = key
        self.last_plan = plan
        self.plans_published += 1
        return True


def main(args=None):
    """Run planner_node until interrupted."""
    spin_node(PlannerNode, args)


if __name__ == '__main__':
    main()
