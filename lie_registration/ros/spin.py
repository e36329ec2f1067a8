"""Run one node until Ctrl-C or an external shutdown: the nodes' mains."""

from typing import Callable, List, Optional

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


def spin_node(make_node: Callable[[], Node],
              args: Optional[List[str]] = None) -> int:
    """
    Initialise rclpy, spin the node ``make_node()`` builds, shut down.

    Ctrl-C and ``ros2 lifecycle``/launch shutdowns end it quietly; the
    node is destroyed and the context shut down whatever happens.
    Returns the exit status (0).
    """
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
