"""
The ROS 2 node: pairs of clouds in, similarity with uncertainty out.

``ros2 run lie_registration registration_node`` (node name
``registration_node``) configures and activates itself at start; the
managed variant with lifecycle transitions is ros/lifecycle_node.py.  Both
run ros/registration_core.py (parameters, wiring, callbacks, worker) on
the ROS-free session of rosmsg/session.py.

Topics (remappable):

* in, ``node.mode:=pair``: ``source/points``, ``target/points``
  (sensor_msgs/PointCloud2), paired by header.stamp (approximate time);
* in, ``node.mode:=sequential``: ``points``, each cloud registered to the
  previous one;
* out: ``~/transform`` (geometry_msgs/TransformStamped), ``~/pose``
  (PoseWithCovarianceStamped, 6x6 in ROS order), ``~/scale``
  (Vector3Stamped (s, s, s)), ``~/aligned`` (PointCloud2, when
  ``node.publish_aligned``), in sequential mode ``~/odom``
  (nav_msgs/Odometry of ``node.base_frame``), ``/diagnostics`` (per pair,
  and every ``node.diagnostics_period`` the steady status with counters,
  rosmsg/status.py), ``/tf`` (pair mode: target <- source with
  ``node.publish_tf``; sequential: odom <- base with
  ``node.publish_odom_tf``, map <- odom with ``node.mapping`` or
  ``node.map_file``) and ``/tf_static`` (``node.sensor_to_base`` with
  ``node.publish_extrinsic_tf``), through tf2_ros or tf2_msgs
  (ros/tf.py); ``~/path`` (nav_msgs/Path, ``node.mapping``) and
  ``~/map_pose`` (PoseWithCovarianceStamped in ``map``,
  ``node.map_file``): rosmsg/map_session.py.  QoS defaults and
  ``qos_overrides.*``: ros/qos.py.

Parameters: every NodeConfig field (rosmsg/node_config.py: the
registration's sections and ``node.*``), named ``<section>.<field>``,
declared with its description and range; the ``node.*`` ones shape the
node's wiring and are read-only after start; every accepted change is
logged.  ``registration_node --help`` prints them and exits before rclpy
starts (no DDS).  A start-up value the node refuses is one logged line
and exit status 2.
"""

import sys
from typing import Callable, List, Optional

from rclpy.node import Node

from lie_registration.ros.parameters import StartupError
from lie_registration.ros.registration_core import RegistrationCore, WIRING
from lie_registration.ros.spin import spin_node
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.rosmsg.usage import node_usage, wants_help

NAME = "registration_node"


class RegistrationNode(RegistrationCore, Node):
    """Register pairs (or a sequence) of PointCloud2 and publish S, cov."""

    def __init__(self, *, tf_broadcaster_factory: Optional[Callable] = None,
                 **kwargs):
        """
        Create, configure and activate the node; ``kwargs`` go to Node.

        ``tf_broadcaster_factory(node)`` returns an object with
        ``sendTransform``; by default tf2_ros's TransformBroadcaster when
        importable, else a TFMessage publisher (ros/tf.py).  Raises
        StartupError (one line) for parameters the node cannot start with.
        """
        Node.__init__(self, NAME, **kwargs)
        try:
            self._core_init(tf_broadcaster_factory, read_only_wiring=True)
            self.configure()
            self.activate()
        except StartupError:
            self.destroy_node()         # no half-made node left in the graph
            raise

    def destroy_node(self) -> None:
        """Stop the worker (finishing the pair in hand), then the node."""
        if hasattr(self, "_cond"):      # set up by _core_init
            self.cleanup()
        Node.destroy_node(self)


USAGE = ("Register pairs (or a sequence) of sensor_msgs/PointCloud2 whose "
         "points may carry covariances; publish the similarity with its "
         "uncertainty.")
TOPICS = """topics (remap with -r NAME:=TOPIC):
  in  source/points, target/points  (node.mode:=pair)
  in  points                        (node.mode:=sequential)
  out ~/transform ~/pose ~/scale ~/aligned ~/odom /diagnostics /tf /tf_static
  out ~/path (node.mapping), ~/map_pose (node.map_file)
QoS: inputs best effort (sensor data), outputs reliable; override per topic
  with -p qos_overrides.<topic>.<subscription|publisher>.<reliability|
  durability|history|depth>:=VALUE (topic fully resolved, e.g. /points)"""


def usage(executable: str = NAME, description: str = USAGE,
          read_only=WIRING) -> str:
    """Return the ``--help`` text of a registration node."""
    return node_usage(executable, description, NodeConfig(),
                      read_only, TOPICS)


def main(args: Optional[List[str]] = None) -> int:
    """Entry point of ``ros2 run lie_registration registration_node``."""
    argv = sys.argv if args is None else args
    if wants_help(argv[1:]):
        print(usage())
        return 0
    return spin_node(RegistrationNode, args, NAME)


if __name__ == "__main__":
    sys.exit(main())
