"""Running one node as a process: the ``main`` every node executable shares."""

import rclpy
from rclpy.executors import ExternalShutdownException


def spin_node(node_class, args=None):
    """Initialise rclpy, spin ``node_class()`` until Ctrl-C or shutdown, clean up."""
    rclpy.init(args=args)
    node = node_class()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
