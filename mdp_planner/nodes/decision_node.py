"""decision_node: ROS glue around :class:`mdp_planner.core.decider.Decider`.

Subscribes ``roadmap``, ``map`` and ``plan`` (latched), ``odom`` and ``scan`` (sensor-data);
publishes ``route`` (nav_msgs/Path), ``decision_status`` (std_msgs/String, JSON) and
``edge_beliefs`` (MarkerArray, red = believed blocked to green = open). The decider runs in
a worker thread. The lidar's map-frame pose is the robot's (TF or ``amcl_pose`` moved on
with each ``odom``: :mod:`~mdp_planner.nodes.localization`; the TurtleBot3 lidar sits
within 3 cm of the base centre); an odometry pose is never taken for it.
A malformed message is dropped with one throttled line per topic and cause.
"""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from mdp_planner.core.decider import PRIORS, SOLVERS, Decider, DeciderSettings, Scan
from mdp_planner.nodes import localization
from mdp_planner.nodes.conversions import (edge_belief_markers, markers_to_graph, msg_to_grid,
                                           msg_to_points, path_to_msg, roadmap_from_cdr)
from mdp_planner.nodes.lifecycle import ManagedNode
from mdp_planner.nodes.localization import MapPose
from mdp_planner.nodes.parameters import Param, ParameterSet
from mdp_planner.nodes.polled import Gate
from mdp_planner.nodes.qos import LATCHED, ODOM_QUEUE, RELIABLE, SENSOR
from mdp_planner.nodes.spin import spin_node
from mdp_planner.nodes.validation import (DropLog, check_laser_scan, check_occupancy_grid,
                                          check_path, check_roadmap_markers)

MAX_PENDING_SCANS = 50
SCAN_POSE_WAIT = 0.5       # [s] a scan waits this long for odometry to reach its stamp
WORKER_PERIOD = 0.5        # [s wall] the worker wakes at least this often (belief relaxation)
SCAN_RETRY = 0.02          # [s wall] and this soon while a scan waits for its odometry
MARKER_PERIOD = 1.0        # [s wall] edge_beliefs is published at most this often
MARKER_TOLERANCE = 0.005   # edge_beliefs is not sent again for belief changes below this
STATUS_PERIOD = 1.0        # [s wall] an unchanged decision_status is repeated this often


def _parameters():
    d = DeciderSettings()
    return [
        Param('frame_id', 'map', 'Frame of plan, route and the roadmap',
              check=lambda v: None if v.strip() else 'must not be empty'),
        Param('robot_radius', d.robot_radius, 'Robot radius [m] the map is inflated by for the '
              'visibility test when snapping points to roadmap nodes', low=0.0, high=5.0),
        Param('allow_unknown', d.allow_unknown, 'Visibility test lets segments cross unknown '
              'cells'),
        Param('prior_model', d.prior_model, 'Prior belief per edge: constant prior_success, or '
              'the seed\'s logistic model 1 / (1 + exp(length - mean length))',
              choices=PRIORS),
        Param('prior_success', d.prior_success, 'Prior probability that an edge is open '
              '(constant prior)', low=0.01, high=0.999),
        Param('prior_strength', d.prior_strength, 'Weight of the prior in pseudo-observations',
              low=0.1, high=1000.0),
        Param('belief_half_life', d.belief_half_life, 'Time [s] for the evidence on an edge to '
              'decay half way back to the prior', low=0.1, high=1e7),
        Param('sighting_half_life', d.sighting_half_life, 'Time [s] for the scans of a '
              'blockage in view to lose half their weight once no scan shows it (a blocker '
              'that went away while the robot stayed near)', low=0.1, high=1e7),
        Param('scan_evidence', d.scan_evidence, 'Blocked pseudo-observations per sighting of '
              'an obstacle across an edge (one failed approach, however many scans see it), '
              'and per scan of the sighting for the belief that it opens while in view',
              low=0.0, high=100.0),
        Param('traverse_evidence', d.traverse_evidence, 'Open pseudo-observations added per '
              'traversal of an edge', low=0.0, high=100.0),
        Param('max_evidence', d.max_evidence, 'Cap on the evidence per edge beyond the prior '
              '(pseudo-observations). It sets the lowest belief p_min, so a robot in front '
              'of a blocker waits at most until (1 - p_min) / p_min * blocked_cost exceeds '
              'the detour', low=0.0, high=1e6),
        Param('blocked_belief', d.blocked_belief, 'An edge whose open-belief is below this is '
              'reported as believed blocked (decision_status, red in edge_beliefs)', low=0.0,
              high=1.0),
        Param('scan_block_distance', d.scan_block_distance, 'A scan return this close [m] to '
              'an edge counts as an obstacle across it (edges keep robot_radius from the '
              'map\'s walls)', low=0.005, high=2.0),
        Param('scan_min_hits', d.scan_min_hits, 'Scan returns needed near an edge to call it '
              'blocked', low=1, high=10000),
        Param('node_reached_distance', d.node_reached_distance, 'The robot is at a roadmap '
              'node when this close [m]; reaching node v from node u counts as traversing '
              'edge u-v', low=0.01, high=10.0),
        Param('switch_margin', d.switch_margin, 'Hysteresis: leave the current route only for '
              'one whose expected time is lower by more than this fraction', low=0.0,
              high=10.0),
        Param('solver', d.solver, 'Route MDP solver', choices=SOLVERS),
        Param('gamma', d.gamma, 'Discount of the route MDP; 1.0 = minimise expected time',
              low=0.5, high=1.0),
        Param('tolerance', d.tolerance, 'Value iteration stops at this accuracy [s]',
              low=1e-12, high=10.0),
        Param('max_iterations', d.max_iterations, 'Value / policy iteration sweep limit',
              low=1, high=10_000_000),
        Param('nominal_speed', d.nominal_speed, 'Speed [m/s] that turns edge lengths into '
              'times', low=0.01, high=10.0),
        Param('blocked_cost', d.blocked_cost, 'Time [s] lost when an edge turns out blocked '
              '(the MDP\'s failure cost)', low=0.0, high=1e5),
        Param('resolve_belief_change', d.resolve_belief_change, 'Re-solve when an edge belief '
              'has moved this much since the last solve', low=0.0, high=1.0),
        Param('q_learning_steps', d.q_learning_steps, 'Q-learning env steps per re-solve '
              '(solver q_learning)', low=1, high=10_000_000),
        Param('q_learning_rate', d.q_learning_rate, 'Q-learning step size alpha of a '
              'state-action\'s first update in a re-solve; its n-th is alpha / (1 + alpha '
              '(n - 1)), a running mean in which the table learned so far weighs 1 / alpha - '
              '1 samples (solver q_learning)', low=1e-6, high=1.0),
        Param('q_exploration_initial_eps', d.q_exploration_initial_eps, 'Q-learning '
              'epsilon-greedy exploration rate at the start of each re-solve', low=0.0,
              high=1.0),
        Param('q_exploration_final_eps', d.q_exploration_final_eps, 'Q-learning exploration '
              'rate once it has decayed', low=0.0, high=1.0),
        Param('q_exploration_fraction', d.q_exploration_fraction, 'Share of a re-solve\'s '
              'q_learning_steps over which the exploration rate decays linearly from the '
              'initial to the final epsilon', low=0.0, high=1.0),
        Param('q_learning_envs', d.q_learning_envs, 'Q-learning robots learning side by '
              'side; q_learning_steps counts the transitions of all of them', low=1,
              high=65536),
        Param('seed', d.seed, 'Seed of the Q-learning agent', low=0, high=2**31 - 1),
        *localization.PARAMS,
    ]


class DecisionNode(ManagedNode):
    """Keep edge beliefs from scans and odometry; publish the best-expected-time route."""

    LAZY_CLOCK = True  # sim time read when asked (ManagedNode.now)

    def __init__(self, **kwargs):
        super().__init__('decision_node', **kwargs)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._worker = None
        self.params = ParameterSet(self, _parameters(),
                                   on_change=self.when_configured(self._on_params))
        self.drops = DropLog(self.get_logger())
        self.autostart()

    def configure(self):
        """A fresh decider, the pose source, topics and the worker thread."""
        # Inputs, written by callbacks under the lock and taken by the worker.
        self._in_roadmap = None
        self._in_grid = None
        self._in_plan = None
        self._in_pose = None
        self._in_scans = []
        self._dropped_scans = 0
        self._params_changed = False
        self._route = None         # the last route decided, published again on activate
        self.last_status = {}
        self._last_marker = -math.inf
        self._marker_beliefs = None     # the beliefs edge_beliefs last showed
        self._marker_subscribers = 0
        self._last_status = -math.inf
        # Odometry and the pose topic queue; the worker takes them before each step.
        self._pose_inputs = Gate(self, is_open=False)
        self.localization = MapPose(self, self.params, self.drops.drop,
                                    gate=self._pose_inputs)
        self.decider = Decider(DeciderSettings.from_dict(self.params.values))
        # Latched: a controller matched late (a busy machine, a restart) still gets the route
        # that is in force; decision_node sends one only when it changes.
        self.route_pub = self.create_lifecycle_publisher(Path, 'route', LATCHED)
        self.status_pub = self.create_lifecycle_publisher(String, 'decision_status', RELIABLE)
        self.beliefs_pub = self.create_lifecycle_publisher(MarkerArray, 'edge_beliefs', LATCHED)
        # Raw: cdr reads it in ~1 ms where rclpy's deserializer takes ~0.2 s on warehouse.
        self.create_subscription(MarkerArray, 'roadmap', self.roadmap_callback, LATCHED,
                                 raw=True)
        self.create_subscription(OccupancyGridMsg, 'map', self.map_callback, LATCHED)
        self.create_subscription(Path, 'plan', self.plan_callback, LATCHED)
        self._pose_inputs.subscribe(Odometry, 'odom', self.odom_callback, ODOM_QUEUE)
        # Scans matter only on the way to a goal: without a plan they do not wake the node.
        self._scans = Gate(self, is_open=False)
        self._scan_sub = self._scans.subscribe(LaserScan, 'scan', self.scan_callback, SENSOR)
        self._stop.clear()
        self._worker = threading.Thread(target=self._run, name='decision', daemon=True)
        self._worker.start()

    def activate(self):
        """Publish the route decided while inactive (the next one may be long in coming)."""
        with self._lock:
            route = self._route
        if route is not None:
            self._publish_route(route)

    def cleanup(self):
        """Stop the worker thread."""
        self._stop.set()
        self._wake.set()
        if self._worker is not None and self._worker.is_alive():
            self._worker.join(timeout=2.0)
        self._worker = None

    # ------------------------------------------------------------------ callbacks (quick)
    def _on_params(self, names):
        with self._lock:
            self._params_changed = True
        self._wake.set()

    def roadmap_callback(self, data):
        msg = roadmap_from_cdr(data)
        reason = check_roadmap_markers(msg, self.params['frame_id'])
        if reason is not None:
            self.drops.drop('roadmap', reason)
            return
        nodes, edges = markers_to_graph(msg)
        with self._lock:
            self._in_roadmap = (nodes, edges)
        self._wake.set()

    def map_callback(self, msg):
        with self._lock:
            self._in_grid = msg
        self._wake.set()

    def plan_callback(self, msg):
        reason = check_path(msg, self.params['frame_id'])
        if reason is not None:
            self.drops.drop('plan', reason)
            return
        with self._lock:
            self._in_plan = msg_to_points(msg)
        self._wake.set()
        if msg.poses and not self._scans.is_open:
            self._scans.poll([self._scan_sub], max_age=0.0)  # from before the goal: stale
            self._scans.open()
        elif not msg.poses:
            self._scans.close()

    def odom_callback(self, msg):
        reason = self.localization.odometry(msg)
        if reason is not None:
            self.drops.drop('odom', f'{reason}; keeping the last good pose')
            return
        pose = self.localization.pose()
        if pose is None:
            return  # no map-frame pose yet
        with self._lock:
            self._in_pose = np.array(pose[:3])

    def scan_callback(self, msg):
        reason = check_laser_scan(msg)
        if reason is not None:
            self.drops.drop('scan', reason)
            with self._lock:
                self._dropped_scans += 1
            return
        # Placed later, at the pose at its stamp (the worker asks once odometry has got
        # there): the latest pose misplaced a turning robot's walls by decimetres at 3 m.
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        with self._lock:
            self._in_scans.append((stamp, Scan(None, np.asarray(msg.ranges, dtype=np.float64),
                                               float(msg.angle_min), float(msg.angle_increment),
                                               float(msg.range_min), float(msg.range_max),
                                               float(msg.angle_max))))
            del self._in_scans[:-MAX_PENDING_SCANS]
        self._wake.set()

    def _placed_scans(self, pending, now):
        """Scans with their map-frame pose; those whose pose may still come stay pending."""
        placed, waiting = [], []
        for stamp, scan in pending:
            pose = self.localization.pose(stamp)
            if pose is None and now - stamp >= SCAN_POSE_WAIT:
                # No odometry since the scan: the robot has not reported moving.
                latest = self.localization.pose()
                pose = latest if latest is not None and latest.stamp <= stamp else None
            if pose is not None:
                placed.append(scan._replace(pose=np.array(pose[:3])))
            elif now - stamp < SCAN_POSE_WAIT:
                waiting.append((stamp, scan))
            else:
                self.drops.drop('scan', 'no map-frame pose at its stamp; not used')
        with self._lock:
            self._in_scans[:0] = waiting
            del self._in_scans[:-MAX_PENDING_SCANS]
        return placed

    # ------------------------------------------------------------------ worker
    def _run(self):
        while not self._stop.is_set():
            # A scan waiting for odometry to reach its stamp is tried again soon.
            with self._lock:
                waiting = bool(self._in_scans)
            self._wake.wait(SCAN_RETRY if waiting else WORKER_PERIOD)
            self._wake.clear()
            if self._stop.is_set():
                break
            try:
                self._step()
            except Exception as exc:  # a bad input must never kill the worker
                if not self.context.ok():
                    break           # shut down mid-step (SIGTERM): publishing failed
                self.get_logger().error(f'decision step failed: {exc!r}',
                                        throttle_duration_sec=5.0)

    def _step(self):
        if self._scans.is_open:  # on the way to a goal (else the last 2 s queue)
            self._pose_inputs.poll()
        with self._lock:
            roadmap, self._in_roadmap = self._in_roadmap, None
            grid_msg, self._in_grid = self._in_grid, None
            plan, self._in_plan = self._in_plan, None
            pose = self._in_pose
            scans, self._in_scans = self._in_scans, []
            changed, self._params_changed = self._params_changed, False
            dropped_scans = self._dropped_scans
        grid = None
        if grid_msg is not None:
            # Checked here, off the executor: a large map takes a while.
            reason = check_occupancy_grid(grid_msg, self.params['frame_id'])
            try:
                grid = msg_to_grid(grid_msg) if reason is None else None
            except ValueError as exc:
                reason = f'malformed map: {exc}'
            if reason is not None:
                self.drops.drop('map', reason)
        now = self.now().nanoseconds * 1e-9
        scans = self._placed_scans(scans, now)
        settings = DeciderSettings.from_dict(self.params.values) if changed else None
        decision = self.decider.step(now,
                                     settings=settings, roadmap=roadmap, grid=grid,
                                     plan=plan, pose=pose, scans=scans)
        self._log(decision)
        frame = self.params['frame_id']
        if decision.route is not None:
            with self._lock:
                self._route = decision.route
            self._publish_route(decision.route)
        status = decision.status
        if status is not None and 'rejected_scans' in status:
            status['rejected_scans'] += dropped_scans      # and those dropped here
        # odom comes at 50 Hz: publish what changed, and a heartbeat.
        if status is not None and (decision.stopped or status != self.last_status
                                   or time.monotonic() - self._last_status > STATUS_PERIOD):
            self.last_status = status
            self._last_status = time.monotonic()
            self.status_pub.publish(String(data=json.dumps(status)))
        if status is not None and not decision.stopped:
            self._publish_beliefs(frame)

    def _log(self, decision):
        logger = self.get_logger()
        for level, text in decision.notes:
            # rclpy fixes a call site's severity at its first call: one line per level.
            if level == 'info':
                logger.info(text)
            else:
                logger.warning(text)
        for problem in decision.rejected:
            self.drops.drop('scan', problem)
        for what, problem in decision.ignored:
            self.drops.drop(what, problem)

    def _publish_route(self, route):
        self.route_pub.publish(path_to_msg(route, self.params['frame_id'],
                                           self.now().to_msg()))

    def _publish_beliefs(self, frame):
        """Send edge_beliefs when someone listens and it changed (or they are new).

        On warehouse the message is 80k points and colours: built every second for nobody,
        it cost the node CPU and grew its heap. Latched, so a listener has the last one.
        """
        wall = time.monotonic()
        if wall - self._last_marker < MARKER_PERIOD:
            return
        self._last_marker = wall
        subscribers = self.beliefs_pub.get_subscription_count()
        newcomer = subscribers > self._marker_subscribers
        self._marker_subscribers = subscribers
        mean = self.decider.beliefs.mean
        shown = self._marker_beliefs
        if subscribers == 0 or not newcomer and shown is not None and shown.shape == mean.shape \
                and np.allclose(mean, shown, rtol=0.0, atol=MARKER_TOLERANCE):
            return
        self._marker_beliefs = mean.copy()
        rm = self.decider.roadmap
        self.beliefs_pub.publish(edge_belief_markers(
            rm.nodes, rm.edges, mean, frame, self.now().to_msg()))


def main(args=None):
    """Run decision_node until interrupted."""
    spin_node(DecisionNode, args)


if __name__ == '__main__':
    main()
