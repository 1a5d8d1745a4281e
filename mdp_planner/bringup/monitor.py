"""The stack's monitor: sends the goal, drops blockers, and records a run of the whole stack.

It is the tester/user side of the stack: it waits until the map, the roadmap and the
robot's map-frame pose are there and the planner has the map (it answers a ``get_plan``
for the goal, what nav2_simple_commander's waitUntilNav2Active is for), publishes
``goal_pose``, optionally places blockers on the first plan (``blockers``,
geometry_msgs/PoseArray, read by sim_node), and records every plan, route and pose (sim
time), and the walkers' poses (``walker_poses``), into a
:class:`~mdp_planner.tools.record.RunRecord`. The poses are map-frame, as every node gets
them (:class:`~mdp_planner.nodes.localization.MapPose`: TF or ``amcl_pose``, moved on with
each ``odom``); speeds come from ``odom``.

An empty plan after the goal means the planner rejected it: the run ends at once, with the
reason the planner logged (its last error on ``/rosout``, which is global like ``/clock``).
"""

from __future__ import annotations

import math
import threading
import time

from geometry_msgs.msg import Pose, PoseArray, PoseStamped
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.msg import Odometry, Path
from nav_msgs.srv import GetPlan
from rcl_interfaces.msg import Log
from rclpy.action import ActionClient
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_msgs.msg import UInt32
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from mdp_planner.core.polyline import nearest_segment, path_length, point_along
from mdp_planner.nodes import localization
from mdp_planner.nodes.conversions import (markers_to_graph, msg_to_points, pose_xy_yaw,
                                           roadmap_from_cdr, yaw_to_quaternion)
from mdp_planner.nodes.localization import MapPose
from mdp_planner.nodes.parameters import Param, ParameterSet
from mdp_planner.nodes.validation import DropLog, check_frame
from mdp_planner.nodes.qos import LATCHED, RELIABLE
from mdp_planner.tools.record import RunRecord

try:
    from nav2_msgs.action import ComputePathToPose
except ImportError:  # a pip-only set-up whose interface build failed: get_plan instead
    ComputePathToPose = None

STOPPED_SPEED = 0.02  # [m/s, rad/s] below this the robot counts as at rest
ETA_WINDOW = 5.0  # [s] sim time over which the progress line averages the speed
REASON_WAIT = 2.0  # [s wall] after an empty plan, how long the planner's logged reason may lag
# [s wall] the readiness probe's longest wait: planner_node's map_wait (5 s) and some slack
PROBE_WAIT = 10.0
# Lines logged from now on only: an error from an earlier run is no reason for this one.
ROSOUT_NEW = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def logger_name(namespace: str, node_name: str) -> str:
    """The rcl logger name (``name`` on /rosout) of node ``node_name`` in ``namespace``.

    ``/robot1`` and ``planner_node`` give ``robot1.planner_node``; the root gives the node name.
    """
    return '.'.join([part for part in namespace.split('/') if part] + [node_name])


#: (topic, publisher, subscriber): the links the first goal's way through the stack takes.
#: The goal goes out once the monitor sees both ends of each link between nodes the stack
#: runs (:meth:`StackMonitor.links_ready`).
GOAL_LINKS = (('plan', 'planner_node', 'decision_node'),
              ('route', 'decision_node', 'controller_node'),
              ('cmd_vel', 'controller_node', 'sim_node'),
              ('odom', 'sim_node', 'controller_node'),
              ('scan', 'sim_node', 'controller_node'),
              ('odom', 'sim_node', 'decision_node'),
              ('scan', 'sim_node', 'decision_node'))


class StackMonitor(Node):
    """Drive one goal through the stack and keep the record."""

    def __init__(self, record: RunRecord, blockers=(), demo_blocker=False, recorder='',
                 planner_name='planner_node', controller_name='controller_node',
                 stack_nodes=(), **kwargs):
        """Record into ``record``; send the goal once ``planner_name`` (and ``recorder``) hear it.

        ``recorder`` names a node that must subscribe ``goal_pose`` before the goal goes out
        (the stack's tap, :data:`~mdp_planner.tools.topics.TAP_NAME`, so that a bag holds
        the goal). ``controller_name`` must publish ``cmd_vel`` first (see
        :meth:`controller_ready`), and the :data:`GOAL_LINKS` between ``stack_nodes`` (the
        names of the nodes the stack runs) must be there (:meth:`links_ready`).
        """
        super().__init__('stack_monitor', **kwargs)
        self.params = ParameterSet(self, [
            Param('goal_tolerance', 0.3, 'Distance to the goal [m] that counts as arrived',
                  low=0.01, high=5.0),
            Param('blocker_distance', 1.6, 'Demo blocker: arc length [m] along the first '
                  'plan where it is dropped', low=0.3, high=100.0),
            Param('frame_id', 'map', 'The map frame: goal, blockers and recorded poses',
                  check=check_frame),
            *localization.PARAMS,
        ])
        self.drops = DropLog(self.get_logger())
        self.localization = MapPose(self, self.params, self.drops.drop)
        record.goal_tolerance = self.params['goal_tolerance']
        self.record = record
        self.lock = threading.Lock()
        self.blockers = [list(b) for b in blockers]
        self.demo_blocker = demo_blocker
        # Named, not counted: other nodes (navigator_node) subscribe goal_pose too.
        self.goal_listeners = {planner_name} | ({recorder} if recorder else set())
        self.controller_name = controller_name
        nodes = set(stack_nodes)
        self.goal_links = [link for link in GOAL_LINKS if {link[1], link[2]} <= nodes]
        # The stack's own controller says when its topics have matched (~/is_ready).
        self.ready_client = (self.create_client(Trigger, f'{controller_name}/is_ready')
                             if controller_name in nodes else None)
        self._ready_call = None     # the is_ready call in flight
        self._controller_said = 'no answer yet'
        self._controller_ok = False
        # The recorder must also have odom before the robot moves: with a process per node
        # it found the sim's topics seconds after the planner's, and bags lost the start.
        self.recorder = recorder
        self.have_map = False
        self.pose = None
        self.goal_sent = False
        self._probe = None          # the get_plan Future of the readiness probe
        self._waits = {}            # what the goal waits for -> [s wall] since; -inf: gave up
        self.done = threading.Event()
        self.failure = ''           # why the run ended without success, once it has
        self.planner_logger = logger_name(self.get_namespace(), planner_name)
        self._planner_error = ''    # the planner's last error since the goal
        self._rejected_at = None    # [s wall] when an empty plan answered the goal
        self.last_progress = ''
        self.goal_pub = self.create_publisher(PoseStamped, 'goal_pose', RELIABLE)
        self.blocker_pub = self.create_publisher(PoseArray, 'blockers', RELIABLE)
        self.plan_client = self.create_client(GetPlan, 'get_plan')
        self.path_client = None if ComputePathToPose is None else ActionClient(
            self, ComputePathToPose, 'compute_path_to_pose')
        self.create_subscription(OccupancyGridMsg, 'map', self.map_callback, LATCHED)
        self.create_subscription(MarkerArray, 'roadmap', self.roadmap_callback, LATCHED,
                                 raw=True)
        self.create_subscription(Odometry, 'odom', self.odom_callback, RELIABLE)
        self.create_subscription(Path, 'plan', self.plan_callback, LATCHED)
        self.create_subscription(Path, 'route', self.route_callback, LATCHED)
        self.create_subscription(UInt32, 'collisions', self.collisions_callback, RELIABLE)
        self.create_subscription(PoseArray, 'walker_poses', self.walkers_callback, RELIABLE)
        self.create_subscription(Log, '/rosout', self.rosout_callback, ROSOUT_NEW)
        self.create_timer(0.2, self.timer_callback)

    def now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    # ------------------------------------------------------------------ inputs
    def map_callback(self, msg):
        self.have_map = True

    def roadmap_callback(self, data):
        try:
            nodes, edges = markers_to_graph(roadmap_from_cdr(data))
        except ValueError:
            return
        with self.lock:
            self.record.roadmap = {'nodes': nodes.round(4).tolist(), 'edges': edges.tolist()}

    def odom_callback(self, msg):
        reason = self.localization.odometry(msg)
        if reason is not None:
            self.drops.drop('odom', reason)
            return
        pose = self.localization.pose()
        if pose is None:
            return
        x, y, yaw = pose[:3]
        v = math.hypot(msg.twist.twist.linear.x, msg.twist.twist.linear.y)
        t = self.now_s()
        with self.lock:
            self.pose = (x, y, yaw)
            self.record.add_pose(t, x, y, yaw, v)
            self.record.sim_time = t
            gx, gy = self.record.goal[:2]
            # Arrived means at rest at the goal, not passing through its circle.
            at_rest = v < STOPPED_SPEED and abs(msg.twist.twist.angular.z) < STOPPED_SPEED
            if (self.goal_sent and at_rest
                    and math.hypot(x - gx, y - gy) <= self.record.goal_tolerance):
                if not self.record.success:
                    self.record.events.append(f'{t:.2f}: reached the goal')
                    self.record.arrival_time = t
                self.record.success = True
                self.done.set()

    def plan_callback(self, msg):
        points = msg_to_points(msg)
        with self.lock:
            first = not self.record.plans
            if self.record.add_path('plan', self.now_s(), points):
                self.record.events.append(f'{self.now_s():.2f}: plan with {len(points)} poses')
            if first and len(points) >= 2 and self.demo_blocker:
                self.blockers.append(self._demo_blocker_pose(points))
                self._publish_blockers()
        # A latched empty plan from before the goal is no answer to it.
        if self.goal_sent and len(points) == 0 and self._rejected_at is None:
            self._rejected_at = time.monotonic()
            self._check_rejection()

    def rosout_callback(self, msg):
        if self.goal_sent and msg.name == self.planner_logger and msg.level >= Log.ERROR:
            self._planner_error = msg.msg
            self._check_rejection()

    def route_callback(self, msg):
        with self.lock:
            self.record.add_path('route', self.now_s(), msg_to_points(msg))

    def collisions_callback(self, msg):
        with self.lock:
            if int(msg.data) > self.record.collisions and self.pose is not None:
                # Where and when, not only how many: the record then says what went wrong.
                x, y, yaw = self.pose
                self.record.events.append(f'{self.now_s():.2f}: contact {int(msg.data)} at '
                                          f'({x:.2f}, {y:.2f}), heading {yaw:.2f} rad')
            self.record.collisions = int(msg.data)

    def walkers_callback(self, msg):
        t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec  # sim time of the poses
        with self.lock:
            self.record.add_walker_poses(t, [pose_xy_yaw(p) for p in msg.poses])

    # ------------------------------------------------------------------ actions
    def _demo_blocker_pose(self, points):
        """A blocker on the first plan, far enough from both ends that the lidar sees it."""
        length = path_length(points)
        s = min(self.params['blocker_distance'], max(0.5 * length, length - 1.0))
        x, y = point_along(points, s)
        return [float(x), float(y)]

    def _publish_blockers(self):
        msg = PoseArray()
        msg.header.frame_id = self.params['frame_id']
        msg.header.stamp = self.get_clock().now().to_msg()
        for x, y in self.blockers:
            pose = Pose()
            pose.position.x, pose.position.y = float(x), float(y)
            pose.orientation.w = 1.0
            msg.poses.append(pose)
        self.blocker_pub.publish(msg)
        self.record.blockers.append({'t': self.now_s(), 'poses': [list(b) for b in
                                                                  self.blockers]})
        self.record.events.append(f'{self.now_s():.2f}: {len(self.blockers)} blocker(s) placed')

    def _check_rejection(self):
        """End the run once an empty plan answered the goal and its reason is in (or late)."""
        if self._rejected_at is None or self.done.is_set():
            return
        if not self._planner_error and time.monotonic() - self._rejected_at < REASON_WAIT:
            return
        reason = self._planner_error or 'it published an empty plan (no error on /rosout)'
        with self.lock:
            self.failure = f'goal rejected by the planner: {reason}'
            self.record.events.append(f'{self.now_s():.2f}: {self.failure}')
        self.done.set()

    def timer_callback(self):
        if not self.goal_sent:
            ready = (self.have_map and self.pose is not None and self.record.roadmap is not None
                     and not self.missing_goal_listeners())
            if (ready and self.planner_ready() and self.controller_ready()
                    and self.links_ready()):
                self.send_goal()
            return
        self._check_rejection()
        self.last_progress = self.progress_line()

    def planner_ready(self) -> bool:
        """True once planner_node answered a plan for the goal (or PROBE_WAIT passed).

        With a process per node the planner can match map_node's latched map, or the
        robot's pose, seconds after every other node is up (DDS discovery); a goal sent
        before then waits, and drive times would count that start-up. The probe is
        ``compute_path_to_pose`` from the robot's pose (``get_plan`` from ours where
        nav2_msgs is missing), which planner_node holds until it has both. Whatever the
        answer is, the goal goes out next: one the planner rejects is rejected with its
        reason.
        """
        if self._gave_up('planner', f'the planner gave no plan in {PROBE_WAIT:.0f} s'):
            return True
        if self._probe is None:
            self._probe = self._send_probe()
            return False
        return self._probe.done()

    def controller_ready(self) -> bool:
        """True once ``controller_name`` publishes ``cmd_vel`` and says it is ready.

        controller_node creates its publisher after loading its controller: the TD3 model
        (with torch) takes seconds while the other node processes start too, and the sim
        runs meanwhile. A goal sent before then had the robot stand still for 5-15 s of sim
        time, counted as drive time (benchmarks/td3_replay.py: no such gap without ROS).
        The stack's own controller must then also answer ``~/is_ready``: its route, plan,
        odom, scan and cmd_vel matched. Seen from here, both ends of ``route`` were in the
        graph 0.9 s before the controller had matched it. After PROBE_WAIT the goal goes
        anyway, with a warning.
        """
        if self.controller_name in self._nodes_on('cmd_vel', publishers=True):
            if self.ready_client is None or self._controller_answered_ready():
                return True
        return self._gave_up('controller', f'{self.controller_name} not ready after '
                             f'{PROBE_WAIT:.0f} s ({self._controller_said})')

    def _controller_answered_ready(self) -> bool:
        """Ask ``~/is_ready`` (one call in flight); True once it answered success."""
        call = self._ready_call
        if call is not None and call.done():
            self._ready_call = None
            result = call.result()
            self._controller_ok = bool(result and result.success)
            self._controller_said = result.message if result else 'no answer'
        if not self._controller_ok and self._ready_call is None \
                and self.ready_client.service_is_ready():
            self._ready_call = self.ready_client.call_async(Trigger.Request())
        return self._controller_ok

    def missing_links(self) -> list:
        """``topic: publisher -> subscriber`` of the goal links not both in the graph yet."""
        missing = []
        for topic, publisher, subscriber in self.goal_links:
            if (publisher not in self._nodes_on(topic, publishers=True)
                    or subscriber not in self._nodes_on(topic)):
                missing.append(f'{topic}: {publisher} -> {subscriber}')
        return missing

    def links_ready(self) -> bool:
        """True once this node sees both ends of every goal link (or PROBE_WAIT passed).

        With a process per node, a node can be up and another not match it for a second or
        more (DDS discovery); a goal sent then waits in a node that has not matched the next
        one, and drive time counts it. What this node sees is a proxy for what the nodes
        see of each other: the same discovery traffic reaches all of them.
        """
        missing = self.missing_links()
        if not missing:
            return True
        return self._gave_up('links', f'not in the graph after {PROBE_WAIT:.0f} s: '
                             + ', '.join(missing))

    def _gave_up(self, what: str, why: str) -> bool:
        """True once PROBE_WAIT [s wall] passed since the goal first waited for ``what``.

        Says ``why`` once: the readiness checks run every timer tick until the goal goes.
        """
        now = time.monotonic()
        since = self._waits.setdefault(what, now)
        if now - since <= PROBE_WAIT:
            return False
        if since != -math.inf:
            self.get_logger().warning(f'{why}: sending the goal anyway')
            self._waits[what] = -math.inf
        return True

    def _send_probe(self):
        """Ask for a plan to the goal; the Future of the answer (None: server not up yet)."""
        goal = PoseStamped()
        goal.header.frame_id = self.params['frame_id']
        gx, gy, _ = self.record.goal
        goal.pose.position.x, goal.pose.position.y = float(gx), float(gy)
        if self.path_client is not None:
            if not self.path_client.server_is_ready():
                return None
            future = self.path_client.send_goal_async(ComputePathToPose.Goal(goal=goal))
            result = Future()

            def accepted(done):
                handle = done.result()
                if handle is None or not handle.accepted:
                    result.set_result(None)
                else:
                    handle.get_result_async().add_done_callback(
                        lambda r: result.set_result(r.result()))
            future.add_done_callback(accepted)
            return result
        if not self.plan_client.service_is_ready():
            return None
        request = GetPlan.Request(goal=goal)
        request.start.header.frame_id = goal.header.frame_id
        with self.lock:
            request.start.pose.position.x, request.start.pose.position.y = self.pose[:2]
        return self.plan_client.call_async(request)

    def _nodes_on(self, topic: str, publishers: bool = False) -> set:
        """Names of the nodes subscribed to (or publishing) ``topic``.

        A relative ``topic`` is in this node's namespace; an absolute one is taken as is.
        """
        name = (topic if topic.startswith('/')
                else self.get_namespace().rstrip('/') + '/' + topic)
        infos = (self.get_publishers_info_by_topic(name) if publishers
                 else self.get_subscriptions_info_by_topic(name))
        return {info.node_name for info in infos}

    def missing_goal_listeners(self) -> set:
        """Names of the nodes that must hear the goal but do not listen yet.

        planner_node (and the recorder) on ``goal_pose``; sim_node on ``blockers`` when
        blockers are to be placed.
        """
        missing = self.goal_listeners - self._nodes_on(self.goal_pub.topic_name)
        if (self.blockers or self.demo_blocker) and 'sim_node' not in self._nodes_on(
                self.blocker_pub.topic_name):
            # blockers is volatile: published before sim_node matched it, a blocker was lost
            # and the robot drove through where it should have been (seen in a test drive).
            missing.add('sim_node')
        if self.recorder and self.recorder not in self._nodes_on('odom'):
            missing.add(self.recorder)
        return missing

    def send_goal(self):
        """Publish the goal (and any blockers given up front)."""
        gx, gy, gyaw = self.record.goal
        msg = PoseStamped()
        msg.header.frame_id = self.params['frame_id']
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.pose.position.x, msg.pose.position.y = float(gx), float(gy)
        msg.pose.orientation = yaw_to_quaternion(float(gyaw))
        self.goal_pub.publish(msg)
        self.goal_sent = True
        with self.lock:
            self.record.goal_time = self.now_s()
            self.record.events.append(f'{self.now_s():.2f}: goal sent')
            if self.blockers:
                self._publish_blockers()

    def distance_to_go(self) -> float:
        """Path length [m] left: along the latest route (or plan) from the robot's pose.

        Call with the lock held. The straight line when nothing was planned yet.
        """
        x, y = self.pose[:2]
        paths = self.record.routes or self.record.plans
        pts = paths[-1]['points'] if paths else []
        if len(pts) < 2:
            gx, gy = self.record.goal[:2]
            return math.hypot(x - gx, y - gy)
        i = nearest_segment((x, y), pts)
        (ax, ay), (bx, by) = pts[i], pts[i + 1]
        dx, dy = bx - ax, by - ay
        u = min(1.0, max(0.0, ((x - ax) * dx + (y - ay) * dy) / max(dx * dx + dy * dy, 1e-12)))
        px, py = ax + u * dx, ay + u * dy
        return (math.hypot(x - px, y - py) + math.hypot(bx - px, by - py)
                + path_length(pts[i + 1:]))

    def recent_speed(self, window: float = ETA_WINDOW) -> float:
        """Mean speed [m/s] over the last ``window`` sim seconds of the trajectory (lock held)."""
        traj = self.record.trajectory
        if len(traj) < 2:
            return 0.0
        t_end = traj[-1][0]
        recent = [r for r in traj[-400:] if r[0] >= t_end - window]
        if len(recent) < 2 or recent[-1][0] <= recent[0][0]:
            return 0.0
        return path_length([r[1:3] for r in recent]) / (recent[-1][0] - recent[0][0])

    def progress_line(self) -> str:
        """One status line: sim time, distance to go, ETA (sim s), route changes, collisions."""
        with self.lock:
            if self.pose is None:
                return 'waiting for the map-frame pose'
            if not self.goal_sent:
                return (f't={self.record.sim_time:7.2f} s  waiting for the map, roadmap, planner '
                        'and controller')
            to_go = self.distance_to_go()
            speed = self.recent_speed()
            if self.record.success:
                eta = 'arrived'
            elif speed > STOPPED_SPEED:
                eta = f'ETA {to_go / speed:5.1f} s'
            else:
                eta = 'ETA    ? s'
            return (f't={self.record.sim_time:7.2f} s  to go {to_go:6.2f} m  {eta}  '
                    f'route changes {self.record.route_changes()}  '
                    f'collisions {self.record.collisions}')
