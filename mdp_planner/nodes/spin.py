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

    def __init__(self, nodes):
        self._spinners = []
        for node in nodes:
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            thread = threading.Thread(target=self._spin, args=(executor,),
                                      name=f'spin-{node.get_name()}', daemon=True)
            self._spinners.append((node, executor, thread))

    @staticmethod
    def _spin(executor):
        try:
            executor.spin()
        except (ExternalShutdownException, ShutdownException):
            pass

    def start(self):
        """Start spinning every node."""
        for _, _, thread in self._spinners:
            thread.start()

    def shutdown(self, timeout: float = 2.0):
        """Stop the executors, join their threads [s each at most], destroy the nodes."""
        for _, executor, _ in self._spinners:
            executor.shutdown(timeout_sec=timeout)
        for node, executor, thread in self._spinners:
            thread.join(timeout=timeout)
            executor.remove_node(node)
            node.destroy_node()
