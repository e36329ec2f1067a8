"""Run one node until Ctrl-C or an external shutdown: the nodes' mains."""

from typing import Callable, List, Optional

import rclpy
from rclpy.logging import get_logger
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from lie_registration.ros.parameters import StartupError

# Exit status of a node that refused its start-up parameters.
EXIT_BAD_PARAMETERS = 2


def spin_node(make_node: Callable[[], Node],
              args: Optional[List[str]] = None, name: str = "node") -> int:
    """
    Initialise rclpy, spin the node ``make_node()`` builds, shut down.

    Ctrl-C and external shutdowns (launch's SIGINT, ``rclpy.shutdown``)
    end it quietly; the node is destroyed and the context shut down
    whatever happens.  A start-up parameter the node refuses
    (StartupError) is logged as one line under ``name`` and gives exit
    status 2.  Returns the exit status (0 otherwise).
    """
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except StartupError as err:
        get_logger(name).error(str(err))
        return EXIT_BAD_PARAMETERS
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
