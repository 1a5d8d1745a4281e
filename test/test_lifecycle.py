"""Managed nodes: driven through lifecycle_msgs GetState / ChangeState, as Nav2's manager does.

Each node starts with ``autostart`` false; a separate client node asks for transitions on
``<node>/change_state`` and reads ``<node>/get_state``. Inactive, a node publishes nothing;
active, it publishes and serves; deactivated, it stops; cleaned up, its topics are gone.
"""

import importlib
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, Twist
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg
from nav_msgs.msg import Path
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter

from conftest import DEFAULT_MAP, spin_until, wait_for_subscribers
from test_controller_node import Probe, feed
from test_frames import pose_message
from test_map_node import Rosout
from mdp_planner.core.occupancy import OccupancyGrid
from mdp_planner.nodes.conversions import grid_to_msg
from mdp_planner.nodes.qos import LATCHED, RELIABLE

QUIET = 1.0  # [s wall] listened to for messages that must not come


class Manager:
    """Stands in for nav2_lifecycle_manager: one node's lifecycle services, called."""

    def __init__(self, ros, executor, target):
        self.executor = executor
        self.node = ros.create_node(f'manager_of_{target}')
        executor.add_node(self.node)
        self.get = self.node.create_client(GetState, f'{target}/get_state')
        self.change = self.node.create_client(ChangeState, f'{target}/change_state')
        assert spin_until(executor, lambda: self.get.service_is_ready()
                          and self.change.service_is_ready())

    def _call(self, client, request):
        future = client.call_async(request)
        assert spin_until(self.executor, future.done, timeout=30.0)
        return future.result()

    def state(self) -> str:
        """The node's current state label (unconfigured, inactive, active, ...)."""
        return self._call(self.get, GetState.Request()).current_state.label

    def transition(self, transition_id: int) -> bool:
        """Ask for a transition (lifecycle_msgs/Transition id); True when it succeeded."""
        return self._call(self.change, ChangeState.Request(
            transition=Transition(id=transition_id))).success


def make(executor, cls, **params):
    node = cls(parameter_overrides=[Parameter('autostart', value=False)]
               + [Parameter(k, value=v) for k, v in params.items()])
    executor.add_node(node)
    return node


def quiet(executor, messages, seconds=QUIET, feed_once=None):
    """Spin ``seconds`` (calling ``feed_once`` each step); True when ``messages`` stayed empty."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if feed_once is not None:
            feed_once()
        executor.spin_once(timeout_sec=0.02)
    return not messages


def test_planner_publishes_plans_only_while_active(ros, executor):
    from mdp_planner.nodes.planner_node import PlannerNode
    planner = make(executor, PlannerNode, pose_source='topic')
    manager = Manager(ros, executor, 'planner_node')
    assert manager.state() == 'unconfigured'
    io = ros.create_node('planner_io')
    executor.add_node(io)
    plans = []
    io.create_subscription(Path, 'plan', plans.append, LATCHED)
    map_pub = io.create_publisher(OccupancyGridMsg, 'map', LATCHED)
    start_pub = io.create_publisher(PoseWithCovarianceStamped, 'initialpose', RELIABLE)
    goal_pub = io.create_publisher(PoseStamped, 'goal_pose', RELIABLE)
    data = np.zeros((40, 40), np.int8)
    data[[0, -1], :] = data[:, [0, -1]] = 100
    map_pub.publish(grid_to_msg(OccupancyGrid(data, 0.05), 'map', io.get_clock().now().to_msg()))

    def goal(x, y):
        msg = PoseStamped()
        msg.header.frame_id = 'map'
        msg.pose.position.x, msg.pose.position.y = x, y
        msg.pose.orientation.w = 1.0
        goal_pub.publish(msg)

    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == 'inactive'
    assert wait_for_subscribers(executor, goal_pub) and wait_for_subscribers(executor, start_pub)
    start_pub.publish(pose_message(PoseWithCovarianceStamped, 'map', 0.5, 0.5, 0.0,
                                   io.get_clock().now().to_msg()))
    spin_until(executor, lambda: planner._initial is not None)
    goal(1.5, 1.5)
    assert spin_until(executor, lambda: planner._goal is not None)
    assert quiet(executor, plans), 'an inactive planner published a plan'

    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    assert manager.state() == 'active'
    # The goal held while inactive is planned now.
    assert spin_until(executor, lambda: plans and len(plans[-1].poses) > 1)
    end = plans[-1].poses[-1].pose.position
    assert (end.x, end.y) == pytest.approx((1.5, 1.5), abs=0.05)

    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    assert manager.state() == 'inactive'
    n = len(plans)
    goal(1.0, 0.5)
    assert spin_until(executor, lambda: planner._goal.xy_yaw[:2] == (1.0, 0.5))
    assert quiet(executor, plans[n:]), 'a deactivated planner published a plan'

    assert manager.transition(Transition.TRANSITION_CLEANUP)
    assert manager.state() == 'unconfigured'
    assert planner._worker is None
    assert spin_until(executor, lambda: io.count_publishers('plan') == 0)


def test_controller_drives_only_while_active_and_stops_on_deactivate(ros, executor):
    from mdp_planner.nodes.controller_node import ControllerNode
    make(executor, ControllerNode, pose_source='topic', controller_type='pure_pursuit')
    manager = Manager(ros, executor, 'controller_node')
    assert manager.state() == 'unconfigured'
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == 'inactive'
    probe = Probe(executor)
    probe.send_route([(0.0, 0.0), (3.0, 0.0)])
    robot = (0.0, 0.0, 0.0)
    assert feed(probe, robot, lambda: False, timeout=QUIET) is False
    assert probe.cmds == [], 'an inactive controller published cmd_vel'

    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    assert manager.state() == 'active'
    assert feed(probe, robot, lambda: len(probe.cmds) >= 3)
    assert probe.cmds[-1].linear.x > 0.0  # driving along the route

    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    assert manager.state() == 'inactive'
    assert spin_until(executor, lambda: probe.cmds[-1] == Twist())  # one zero Twist
    n = len(probe.cmds)
    feed(probe, robot, lambda: False, timeout=QUIET)
    assert len(probe.cmds) == n, 'a deactivated controller kept publishing'

    assert manager.transition(Transition.TRANSITION_CLEANUP)
    assert manager.state() == 'unconfigured'
    assert spin_until(executor, lambda: probe.node.count_publishers('cmd_vel') == 0)


def test_map_node_fails_configure_on_an_unloadable_map(ros, executor, tmp_path):
    from mdp_planner.nodes.map_node import MapNode
    ears = ros.create_node('map_rosout')
    executor.add_node(ears)
    log = Rosout(ears)
    missing = str(tmp_path / 'missing.yaml')
    node = make(executor, MapNode, yaml_filename=missing, n_samples_by_area=False,
                n_samples=200)
    manager = Manager(ros, executor, 'map_node')
    assert manager.state() == 'unconfigured'
    assert not manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == 'unconfigured'
    assert spin_until(executor, lambda: log.find(Log.ERROR, 'yaml_filename', missing,
                                                 'not found'))
    assert node.map_pub is None and node.served is None

    # A good file then configures; the map goes out at activation, not before.
    maps = []
    listener = ros.create_node('map_listener')
    executor.add_node(listener)
    listener.create_subscription(OccupancyGridMsg, 'map', maps.append, LATCHED)
    assert node.set_parameters([Parameter('yaml_filename', value='')])[0].successful
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == 'inactive'
    assert spin_until(executor, lambda: listener.count_publishers('map') == 1)
    assert quiet(executor, maps), 'an inactive map_node published the map'
    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    assert spin_until(executor, lambda: maps)
    assert maps[0].info.width == node.grid.width


NODES = [('map_node', 'MapNode', {}), ('planner_node', 'PlannerNode', {}),
         ('decision_node', 'DecisionNode', {}),
         ('controller_node', 'ControllerNode', {'controller_type': 'pure_pursuit'}),
         ('sim_node', 'SimNode', {'yaml_filename': str(DEFAULT_MAP)}),
         ('navigator_node', 'NavigatorNode', {})]


@pytest.mark.parametrize('module, name, params', NODES)
def test_every_node_walks_the_lifecycle_and_back(ros, executor, module, name, params):
    from rclpy.lifecycle import TransitionCallbackReturn
    cls = getattr(importlib.import_module(f'mdp_planner.nodes.{module}'), name)
    node = make(executor, cls, pose_source='topic', **params)

    def entities():
        return [len(list(getattr(node, kind))) for kind in
                ('publishers', 'subscriptions', 'services', 'timers', 'guards')]
    bare = entities()
    steps = [(node.trigger_configure, 'inactive'), (node.trigger_activate, 'active'),
             (node.trigger_deactivate, 'inactive'), (node.trigger_cleanup, 'unconfigured'),
             (node.trigger_configure, 'inactive'), (node.trigger_activate, 'active'),
             (node.trigger_shutdown, 'finalized')]
    for trigger, state in steps:
        assert trigger() == TransitionCallbackReturn.SUCCESS, trigger.__name__
        assert node.lifecycle_state == state
        assert node.is_active == (state == 'active')
        if state == 'inactive':
            assert entities()[0] > bare[0]  # configure made its publishers
        if state in ('unconfigured', 'finalized'):
            assert entities() == bare  # ... and cleanup destroyed what configure made


def test_autostart_is_the_default_and_described(ros, executor):
    from mdp_planner.nodes.planner_node import PlannerNode
    node = PlannerNode()
    executor.add_node(node)
    assert node.lifecycle_state == 'active' and node.get_parameter('autostart').value
    assert 'lifecycle manager' in node.describe_parameter('autostart').description
