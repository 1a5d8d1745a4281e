"""REP 105 frames: drifting odometry, TF on the wire, and the map pose every node takes.

sim_node publishes odometry in ``odom`` (drifting when asked), ``/tf`` (odom -> base_link,
map -> odom) and ``/tf_static`` (base_link -> base_scan), and ``amcl_pose`` as AMCL would;
map -> odom -> base_link must be the true pose. Nodes take the map pose from amcl_pose (TF
needs tf2_ros) and reject a pose in any other frame.
"""

import math

import numpy as np
import pytest
from conftest import DEFAULT_MAP, spin_until, wait_for_subscribers
from test_stack import check_arrival, drive

from mdp_planner.nodes.conversions import pose_xy_yaw, yaw_to_quaternion
from mdp_planner.nodes.localization import Pose2D, compose, inverse, wrap
from mdp_planner.nodes.sim_node import DriftingOdometry

START = [-2.0, -0.5, 0.3]  # free space on the TurtleBot3 sandbox


def pose_message(cls, frame, x, y, yaw, stamp):
    """An Odometry or PoseWithCovarianceStamped (``cls``) at (x, y, yaw) in ``frame``.

    ``stamp`` is a builtin_interfaces/Time or seconds. Other node tests put the robot
    somewhere with it: odometry in ``odom`` and the same pose on ``amcl_pose`` in ``map``.
    """
    from rclpy.time import Time
    msg = cls()
    msg.header.frame_id = frame
    msg.header.stamp = Time(seconds=stamp).to_msg() if isinstance(stamp, (int, float)) \
        else stamp
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
    msg.pose.pose.orientation = yaw_to_quaternion(yaw)
    return msg


def stamp_ns(stamp):
    return stamp.sec * 10**9 + stamp.nanosec


def tf_xyyaw(tf):
    from mdp_planner.nodes.conversions import quaternion_to_yaw
    t = tf.transform.translation
    return t.x, t.y, quaternion_to_yaw(tf.transform.rotation)


# ---------------------------------------------------------------------- pure
def test_compose_and_inverse():
    rng = np.random.default_rng(0)
    for _ in range(100):
        a, b = rng.uniform(-5, 5, 3), rng.uniform(-5, 5, 3)
        assert compose(a, inverse(a)) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
        back = compose(inverse(a), compose(a, b))
        assert back[:2] == pytest.approx(b[:2], abs=1e-12)
        assert wrap(back[2] - b[2]) == pytest.approx(0.0, abs=1e-12)
    # A quarter turn, then 1 m ahead: 1 m along +y.
    assert compose((1.0, 2.0, math.pi / 2), (1.0, 0.0, 0.0)) == pytest.approx(
        (1.0, 3.0, math.pi / 2))


def test_drifting_odometry_scales_the_true_motion():
    exact = DriftingOdometry()
    drift = DriftingOdometry(0.05, 0.1, seed=3)
    assert abs(drift.k_linear) == 0.05 and abs(drift.k_angular) == 0.1
    start = truth = (1.0, -2.0, 0.4)
    # A straight metre, then a full turn on the spot, in small steps.
    for _ in range(100):
        step = compose(truth, (0.01, 0.0, 0.0))
        exact.step(truth, step)
        drift.step(truth, step)
        truth = step
    assert exact.pose == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)  # odom starts at zero
    assert math.hypot(*drift.pose[:2]) == pytest.approx(1.0 + drift.k_linear, abs=1e-9)
    for _ in range(400):
        step = (truth[0], truth[1], truth[2] + 2 * math.pi / 400)
        exact.step(truth, step)
        drift.step(truth, step)
        truth = step
    assert wrap(drift.pose[2] - 2 * math.pi * drift.k_angular) == pytest.approx(0.0, abs=1e-9)
    # Without drift the odometry is the true motion since start-up: map -> odom = start.
    assert compose(truth, inverse(exact.pose)) == pytest.approx(start, abs=1e-9)
    assert drift.twist(0.2, 1.0) == pytest.approx((0.2 * (1 + drift.k_linear),
                                                   1.0 + drift.k_angular))


# ---------------------------------------------------------------------- sim_node
class Listener:
    """odom, amcl_pose, /tf and /tf_static as a tf2 listener would take them."""

    def __init__(self, executor, name='frames_listener'):
        import rclpy
        from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
        from nav_msgs.msg import Odometry
        from tf2_msgs.msg import TFMessage

        from mdp_planner.nodes.qos import LATCHED, RELIABLE
        from mdp_planner.nodes.sim_node import TF_QOS, TF_STATIC_QOS
        self.node = rclpy.create_node(name)
        executor.add_node(self.node)
        self.odom, self.poses, self.tf, self.static = [], [], [], []
        self.node.create_subscription(Odometry, 'odom', self.odom.append, RELIABLE)
        self.node.create_subscription(PoseWithCovarianceStamped, 'amcl_pose', self.poses.append,
                                      LATCHED)
        self.node.create_subscription(TFMessage, '/tf', self.tf.append, TF_QOS)
        self.node.create_subscription(TFMessage, '/tf_static', self.static.append,
                                      TF_STATIC_QOS)
        self.cmd_pub = self.node.create_publisher(Twist, 'cmd_vel', RELIABLE)
        self._twist = Twist

    def send(self, v, omega):
        msg = self._twist()
        msg.linear.x, msg.angular.z = float(v), float(omega)
        self.cmd_pub.publish(msg)

    def transforms(self, parent, child):
        """{stamp [ns]: (x, y, yaw)} of every ``parent -> child`` on /tf."""
        return {stamp_ns(t.header.stamp): tf_xyyaw(t) for m in self.tf for t in m.transforms
                if t.header.frame_id == parent and t.child_frame_id == child}


def make_sim(executor, **params):
    from rclpy.parameter import Parameter

    from mdp_planner.nodes.sim_node import SimNode
    values = dict(yaml_filename=str(DEFAULT_MAP), start_pose=START, real_time_factor=0.0,
                  max_real_time_factor=5.0, cmd_timeout=0.5)
    values.update(params)
    node = SimNode(parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
    executor.add_node(node)
    return node


def test_tf_frames_drift_and_the_localisation_stand_in(ros, executor):
    tolerance = 0.3
    sim = make_sim(executor, odom_drift_linear=0.05, odom_drift_angular=0.05, seed=1,
                   transform_tolerance=tolerance, pose_rate=5.0)
    spin_until(executor, lambda: sim.world is not None and sim.sim_time > 0.5)
    # Subscribed after sim_node published /tf_static: the latched transform still comes.
    ears = Listener(executor)
    assert wait_for_subscribers(executor, ears.cmd_pub)
    assert spin_until(executor, lambda: ears.static and ears.poses and ears.tf)
    (static,) = ears.static[-1].transforms
    assert (static.header.frame_id, static.child_frame_id) == ('base_link', 'base_scan')
    assert tf_xyyaw(static) == (0.0, 0.0, 0.0)
    # An arc for a few sim seconds.
    t0 = sim.sim_time
    assert spin_until(executor, lambda: ears.send(0.2, 0.6) or sim.sim_time > t0 + 4.0,
                      timeout=30.0)
    ears.send(0.0, 0.0)
    spin_until(executor, lambda: False, timeout=0.5)
    odom = ears.odom[-1]
    assert (odom.header.frame_id, odom.child_frame_id) == ('odom', 'base_link')
    odom_tf = ears.transforms('odom', 'base_link')
    map_odom = ears.transforms('map', 'odom')
    # With each odom one odom -> base_link; with each fix (5 Hz) one map -> odom.
    assert len(odom_tf) >= 150 and len(map_odom) >= 15
    # odom -> base_link is the odometry of the same stamp.
    common = [m for m in ears.odom if stamp_ns(m.header.stamp) in odom_tf]
    assert len(common) >= 50  # odom is 10 deep: a busy listener misses some
    for msg in common:
        assert odom_tf[stamp_ns(msg.header.stamp)] == pytest.approx(pose_xy_yaw(msg.pose.pose))
    # map -> odom (post-dated by transform_tolerance) ∘ odom -> base_link = amcl_pose = truth.
    checked = 0
    for fix in ears.poses:
        t = stamp_ns(fix.header.stamp)
        assert fix.header.frame_id == 'map'
        assert fix.pose.covariance[0] > 0.0 and fix.pose.covariance[35] > 0.0
        future = t + int(round(tolerance * 1e9))
        if t not in odom_tf or future not in map_odom:
            continue
        truth = pose_xy_yaw(fix.pose.pose)
        chain = compose(map_odom[future], odom_tf[t])
        assert chain[:2] == pytest.approx(truth[:2], abs=1e-6)
        assert wrap(chain[2] - truth[2]) == pytest.approx(0.0, abs=1e-6)
        checked += 1
    assert checked >= 10, checked
    # At rest, the last fix is where the simulated robot is; odometry has drifted.
    spin_until(executor, lambda: False, timeout=0.5)
    truth = sim.world.pose
    assert pose_xy_yaw(ears.poses[-1].pose.pose)[:2] == pytest.approx(truth[:2], abs=1e-6)
    undrifted = compose(inverse(START), truth)
    odom_xy = pose_xy_yaw(ears.odom[-1].pose.pose)[:2]
    assert math.dist(odom_xy, undrifted[:2]) > 0.01, 'no drift'


def test_without_tf2_msgs_it_says_so_once_and_runs_without_tf(ros, executor, capfd,
                                                              monkeypatch):
    from mdp_planner.nodes import sim_node
    monkeypatch.setattr(sim_node, 'TFMessage', None)
    monkeypatch.setattr(sim_node, 'TF2_MSGS_ERROR', 'No module named tf2_msgs', raising=False)
    sim = make_sim(executor)
    ears = Listener(executor, 'frames_listener_no_tf')
    assert spin_until(executor, lambda: ears.odom and ears.poses)
    assert sim.tf_pub is None and sim.tf_static_pub is None
    assert not sim.get_publishers_info_by_topic('/tf')
    err = capfd.readouterr().err
    assert err.count('tf2_msgs cannot be imported') == 1, err
    assert 'running without /tf and /tf_static' in err


# ---------------------------------------------------------------------- the map pose
def test_map_pose_moves_a_fix_on_with_odometry_and_rejects_foreign_frames(ros, executor):
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter

    from mdp_planner.nodes import localization
    from mdp_planner.nodes.parameters import Param, ParameterSet
    node = ros.create_node('map_pose_user', parameter_overrides=[
        Parameter('pose_source', value='topic')])
    params = ParameterSet(node, [Param('frame_id', 'map', 'map frame'), *localization.PARAMS])
    drops = []
    pose = localization.MapPose(node, params, lambda topic, why: drops.append((topic, why)))
    assert pose.source == 'topic' and pose.pose() is None

    def fix(x, y, yaw, t, frame='map'):
        return pose_message(PoseWithCovarianceStamped, frame, x, y, yaw, t)

    def odom(x, y, yaw, t, frame='odom'):
        return pose_message(Odometry, frame, x, y, yaw, t)

    # map -> odom is (2, 1, pi/2): odom (1, 0, 0) is map (2, 2, pi/2).
    map_odom = (2.0, 1.0, math.pi / 2)
    assert pose.odometry(odom(0.0, 0.0, 0.0, 9.9)) is None
    assert pose.odometry(odom(1.0, 0.0, 0.0, 10.1)) is None
    pose.pose_callback(fix(*compose(map_odom, (0.5, 0.0, 0.0)), 10.0))  # between the two
    assert pose.pose() == pytest.approx(Pose2D(2.0, 2.0, math.pi / 2, 10.1))
    # Odometry moves it on: 1 m further along odom's x is 1 m further along map's y.
    assert pose.odometry(odom(2.0, 0.0, 0.0, 10.3)) is None
    assert pose.pose() == pytest.approx(Pose2D(2.0, 3.0, math.pi / 2, 10.3))
    # At a stamp (a scan's): where the robot was then, odometry interpolated; nothing for
    # a stamp the odometry has not reached yet or has left behind.
    assert pose.pose(10.2) == pytest.approx(Pose2D(2.0, 2.5, math.pi / 2, 10.2))
    assert pose.pose(10.35) is None and pose.pose(9.0) is None
    # An odometry pose in the map frame, and a fix in the odom frame: rejected, not used.
    assert 'foreign frame' in pose.odometry(odom(7.0, 7.0, 0.0, 10.4, frame='map'))
    pose.pose_callback(fix(7.0, 7.0, 0.0, 10.4, frame='odom'))
    assert drops and drops[-1][0] == 'amcl_pose' and 'foreign frame' in drops[-1][1]
    assert pose.pose() == pytest.approx(Pose2D(2.0, 3.0, math.pi / 2, 10.3))
    # A fix far from any odometry is used as it is.
    pose.pose_callback(fix(1.0, 1.0, 0.0, 30.0))
    assert pose.pose() == pytest.approx(Pose2D(1.0, 1.0, 0.0, 30.0))
    node.destroy_node()


def test_tf_source_without_tf2_ros_stops_the_node(ros):
    from rclpy.parameter import Parameter

    from mdp_planner.nodes import localization
    from mdp_planner.nodes.controller_node import ControllerNode
    from mdp_planner.nodes.parameters import ParameterError
    if localization.tf2_ros is not None:
        assert localization.resolve_source('auto') == 'tf'
        return
    assert localization.resolve_source('auto') == 'topic'
    with pytest.raises(ParameterError, match='tf2_ros'):
        ControllerNode(parameter_overrides=[Parameter('pose_source', value='tf'),
                                            Parameter('controller_type', value='pure_pursuit')])


# ---------------------------------------------------------------------- the stack
def test_the_stack_arrives_with_drifting_odometry(executor, tmp_path):
    """Drift well beyond the stack's own setting: the nodes steer on the map pose."""
    import rclpy
    from nav_msgs.msg import Odometry

    from mdp_planner.nodes.qos import RELIABLE
    ears = rclpy.create_node('drift_watcher')
    executor.add_node(ears)
    odom = []
    ears.create_subscription(Odometry, 'odom', odom.append, RELIABLE)
    start, goal = (-2.0, -0.5, 0.0), (1.9, 0.5, 0.0)
    record, plans, code, out = drive(executor, tmp_path, DEFAULT_MAP, start, goal,
                                     '-p', 'sim_node:odom_drift_linear:=0.08',
                                     '-p', 'sim_node:odom_drift_angular:=0.08')
    check_arrival(record, code, out)
    assert odom and all(m.header.frame_id == 'odom' for m in odom)
    # Where odometry alone says the robot is, against where it is (the monitor's map pose).
    dead_reckoned = compose(start, pose_xy_yaw(odom[-1].pose.pose))
    assert math.dist(dead_reckoned[:2], record.trajectory[-1][1:3]) > 0.1, dead_reckoned
