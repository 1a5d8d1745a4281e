"""Spinning nodes: the ``main`` every node executable shares, and nodes side by side.

Several nodes in one process each get a single-threaded executor on a thread of their
own, as ``component_container_isolated`` does (:class:`IsolatedExecutors` says why).
"""

from __future__ import annotations

import sys
import threading

import rclpy
from rclpy.executors import (ExternalShutdownException, ShutdownException,
                             SingleThreadedExecutor)

from mdp_planner.core.occupancy import MapLoadError
from mdp_planner.nodes.parameters import ParameterError


def spin_node(node_class, args=None):
    """Initialise rclpy, spin ``node_class()`` until Ctrl-C or shutdown, clean up.

    A node that cannot start (a bad parameter value, a map that does not load) has logged
    why; the process then exits with status 1 and that reason, never with the defaults.
    """
    rclpy.init(args=args)
    try:
        node = node_class()
    except (MapLoadError, ParameterError) as exc:
        rclpy.try_shutdown()
        sys.exit(f'{node_class.__name__}: {exc}')
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # Ctrl-C shuts the context down under a running take or callback: what that
        # raises is the shutdown, not an error; anything else is.
        if node.context.ok():
            raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


class IsolatedExecutors:
    """One SingleThreadedExecutor per node, each spinning on its own daemon thread.

    rclpy's MultiThreadedExecutor is the obvious choice but a poor one here: its
    dispatching thread stays busy in Python and starves the other threads of the
    interpreter (sim_node's stepping thread fell to a tenth of its pace on 2 cores). An
    idle SingleThreadedExecutor waits in rcl with the interpreter released, and a slow
    callback (a plan, a value iteration) delays only its own node.
    """

    def __init__(self, nodes=()):
        self._stop = threading.Event()
        self._started = False
        self._spinners = []
        for node in nodes:
            self.add(node)

    def add(self, node):
        """Spin ``node`` too: at once once started (a node built after the others are up)."""
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        # Wakes a waiting executor at shutdown without waiting out its timeout.
        wake = node.create_guard_condition(lambda: None)
        thread = threading.Thread(target=self._spin, args=(executor,),
                                  name=f'spin-{node.get_name()}', daemon=True)
        self._spinners.append((node, executor, thread, wake))
        if self._started:
            thread.start()

    def _spin(self, executor):
        # Not executor.spin(): rclpy's Executor.shutdown destroys its guard condition
        # without waiting for a callback in progress, and the spinning thread then dies
        # on it (AttributeError in the handler). The threads stop first, then the
        # executors shut down with nothing running.
        try:
            while not self._stop.is_set():
                executor.spin_once(timeout_sec=1.0)
        except (ExternalShutdownException, ShutdownException):
            pass

    def start(self):
        """Start spinning every node."""
        self._started = True
        for _, _, thread, _ in self._spinners:
            thread.start()

    def shutdown(self, timeout: float = 2.0):
        """Stop the spinning threads (waiting [s each] at most), then the executors and nodes."""
        self._stop.set()
        for _, _, _, wake in self._spinners:
            wake.trigger()
        for node, executor, thread, _ in self._spinners:
            if thread.is_alive():
                thread.join(timeout=timeout)
            executor.shutdown(timeout_sec=0)
            executor.remove_node(node)
            node.destroy_node()
