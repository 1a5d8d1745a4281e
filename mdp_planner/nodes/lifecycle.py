"""Managed nodes: the one lifecycle base (configure, activate, deactivate, cleanup, shutdown).

Every mdp_planner node is an ``rclpy.lifecycle`` node, as Nav2's are, so
``nav2_lifecycle_manager`` (bond disabled) or ``ros2 lifecycle set`` can drive it through
``<node>/change_state``. With ``autostart`` true (the default) the node configures and
activates itself at the end of its construction: ``ros2 run`` and the ``stack`` get a
running node as before, and a node that cannot configure raises the reason out of its
constructor (``spin_node`` then exits 1 with it).

A node declares its parameters in ``__init__``, ends it with :meth:`ManagedNode.autostart`
and fills in the hooks:

- ``configure()``: publishers (``create_lifecycle_publisher``: silent until activated),
  subscriptions, services, timers, worker threads; raise to fail (the reason is logged,
  what was made is cleaned up, the node stays unconfigured);
- ``activate()``: runs once the publishers publish (latched state, timers on);
- ``deactivate()``: runs before they stop (a last zero command, timers off);
- ``cleanup()``: stops what configure started that is not a ROS entity (threads, pools,
  worlds). The publishers, subscriptions, services, clients, timers and guard conditions
  made since configure began are destroyed here, once for every node.

Shutdown (and ``destroy_node``) deactivates and cleans up whatever state the node is in.
"""

from __future__ import annotations

from rcl_interfaces.msg import ParameterDescriptor
from rclpy._rclpy_pybind11 import RCLError
from rclpy.lifecycle import LifecycleNode, LifecyclePublisher, TransitionCallbackReturn
from rclpy.time import Time
from rclpy.time_source import CLOCK_TOPIC
from rosgraph_msgs.msg import Clock

from mdp_planner.nodes.parameters import ParameterError
from mdp_planner.nodes.polled import Gate

SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE


class ManagedNode(LifecycleNode):
    """A lifecycle node with an ``autostart`` parameter and configure/cleanup bookkeeping.

    ``configured`` is true from a successful configure to cleanup, ``is_active`` while
    active; ``failure`` holds the exception of the last failed transition.

    A node with ``LAZY_CLOCK`` reads sim time (``use_sim_time``) when it asks
    :meth:`now`, not at each ``/clock`` message: rclpy's clock subscription goes into
    :attr:`clock_gate`, closed, so an idle node is not woken 10 times a second to
    move a clock nobody reads. A node with timers on sim time opens the gate while they
    run (they fire only as the clock moves); ``get_clock().now()`` may lag meanwhile.
    """

    LAZY_CLOCK = False

    def __init__(self, node_name: str, **kwargs):
        self._clock_gate = None
        super().__init__(node_name, **kwargs)
        self.declare_parameter('autostart', True, ParameterDescriptor(
            description='Configure and activate at start-up; false: stay unconfigured until '
                        'a lifecycle manager (nav2_lifecycle_manager, ros2 lifecycle set) '
                        'configures and activates the node', read_only=True))
        self.configured = False
        self.is_active = False
        self.failure = None
        self._before = {}  # the entities there before configure: cleanup keeps them

    # ------------------------------------------------------------------ clock
    @property
    def clock_gate(self) -> Gate:
        """The gate of the ``/clock`` subscription (closed with ``LAZY_CLOCK``)."""
        if self._clock_gate is None:
            self._clock_gate = Gate(self, is_open=not self.LAZY_CLOCK)
        return self._clock_gate

    def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs):
        """``Node.create_subscription``; rclpy's TimeSource clock one goes to the gate."""
        if topic == CLOCK_TOPIC and msg_type is Clock and 'callback_group' not in kwargs:
            return self.clock_gate.subscribe(msg_type, topic, callback, qos_profile, **kwargs)
        return super().create_subscription(msg_type, topic, callback, qos_profile, **kwargs)

    def now(self) -> Time:
        """The node clock's time, the latest ``/clock`` message taken first if it waits."""
        if self._clock_gate is not None:
            self._clock_gate.poll()
        return self.get_clock().now()

    # ------------------------------------------------------------------ hooks
    def configure(self):
        """Create what the node runs on; raise to fail the transition."""

    def activate(self):
        """Start publishing (the lifecycle publishers are enabled already)."""

    def deactivate(self):
        """Stop publishing (the lifecycle publishers are still enabled)."""

    def cleanup(self):
        """Stop what configure started that is not a ROS entity."""

    # ------------------------------------------------------------------ helpers
    def autostart(self):
        """Configure and activate now when ``autostart`` is true; raise why it failed.

        Called at the end of a node's ``__init__``. A failed node is destroyed first.
        """
        if not self.get_parameter('autostart').value:
            self.get_logger().info('autostart is false: unconfigured until a lifecycle '
                                   'manager configures the node')
            return
        for transition in (self.trigger_configure, self.trigger_activate):
            if transition() != SUCCESS:
                failure = self.failure or RuntimeError(f'{transition.__name__} failed')
                self.destroy_node()
                raise failure

    def when_configured(self, callback):
        """Wrap a ParameterSet ``on_change`` callback to run only while configured.

        While unconfigured a new value is only stored: configure reads it.
        """
        return lambda names: callback(names) if self.configured else None

    @property
    def lifecycle_state(self) -> str:
        """The state's label: unconfigured, configuring, inactive, active, ..."""
        return self._state_machine.current_state[1]

    def create_lifecycle_publisher(self, *args, **kwargs):
        """A publisher that publishes while the node is active (one made while active too)."""
        publisher = super().create_lifecycle_publisher(*args, **kwargs)
        if self.is_active:
            publisher.on_activate(None)
        return publisher

    # ------------------------------------------------------------------ transitions
    def _hook(self, name: str, hook) -> bool:
        try:
            hook()
        except Exception as exc:  # rclpy would turn it into ERROR and drop the reason
            self.failure = exc
            if not isinstance(exc, ParameterError):  # ParameterSet logged its own
                self.get_logger().error(f'{name} failed: {exc}')
            return False
        return True

    def _entities(self) -> dict:
        return {'publishers': list(self.publishers), 'subscriptions': list(self.subscriptions),
                'services': list(self.services), 'clients': list(self.clients),
                'timers': list(self.timers), 'guards': list(self.guards)}

    def _teardown(self):
        """Run the cleanup hook, then destroy the entities made since configure began."""
        self.configured = self.is_active = False
        self._hook('cleanup', self.cleanup)
        destroy = {'publishers': self._destroy_publisher,
                   'subscriptions': self.destroy_subscription,
                   'services': self.destroy_service, 'clients': self.destroy_client,
                   'timers': self.destroy_timer, 'guards': self.destroy_guard_condition}
        for kind, entities in self._entities().items():
            kept = {id(e) for e in self._before.get(kind, ())}
            for entity in entities:
                if id(entity) not in kept:
                    destroy[kind](entity)

    def _destroy_publisher(self, publisher):
        if isinstance(publisher, LifecyclePublisher):
            return self.destroy_lifecycle_publisher(publisher)
        return self.destroy_publisher(publisher)

    def on_configure(self, state):
        self.failure = None
        self._before = self._entities()
        if not self._hook('configure', self.configure):
            self._teardown()
            return FAILURE
        self.configured = True
        return super().on_configure(state)

    def on_activate(self, state):
        result = super().on_activate(state)  # enables the lifecycle publishers
        self.is_active = True
        if not self._hook('activate', self.activate):
            self.is_active = False
            super().on_deactivate(state)
            return FAILURE
        return result

    def on_deactivate(self, state):
        self.is_active = False
        self._hook('deactivate', self.deactivate)  # a failure must not keep it driving
        return super().on_deactivate(state)

    def on_cleanup(self, state):
        self._teardown()
        return super().on_cleanup(state)

    def on_shutdown(self, state):
        self._shut_down(deactivate=True)
        return super().on_shutdown(state)

    def on_error(self, state):
        self._shut_down(deactivate=False)
        return super().on_error(state)

    def _shut_down(self, deactivate: bool):
        if self.is_active and deactivate:
            self.is_active = False
            self._hook('deactivate', self.deactivate)
            super().on_deactivate(None)
        if self.configured:
            self._teardown()

    def destroy_node(self):
        """Shut down (deactivate, clean up) unless unconfigured, then destroy the node."""
        if self.configured:
            try:
                if self.context.ok():
                    self.trigger_shutdown()
            except RCLError:
                if self.context.ok():
                    raise
            if self.configured:  # the context is gone (Ctrl-C): nothing can be published
                self._shut_down(deactivate=False)
        result = super().destroy_node()
        # rclpy leaves this to the garbage collector: until then the state machine holds the
        # rcl node, whose /rosout publisher a new node of the same name would then share.
        self._state_machine.destroy_when_not_in_use()
        return result
