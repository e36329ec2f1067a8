"""
/tf and /tf_static: tf2_ros's broadcasters, or the same on plain publishers.

tf2_ros has no PyPI wheel; tf2_msgs (TFMessage) is built into the virtual
environment by ``make venv`` (interfaces/tf2_msgs).  ``tf_broadcaster``
returns, in this order: tf2_ros's (Static)TransformBroadcaster when it is
importable (a real ROS install), else a ``TFPublisher`` that publishes
tf2_msgs/TFMessage with tf2_ros's QoS (``/tf``: reliable, volatile, depth
100; ``/tf_static``: reliable, transient local, depth 1, every transform
sent so far in one message, as tf2_ros's static broadcaster does), else
None when neither package is importable.
"""

from typing import Dict, Optional

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy


def tf_qos(static: bool) -> QoSProfile:
    """Return tf2_ros's QoS for /tf (dynamic) or /tf_static."""
    if static:
        return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    return QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class TFPublisher:
    """tf2_ros's broadcaster interface on a plain TFMessage publisher."""

    def __init__(self, node, message_class, static: bool = False):
        """Create the publisher on /tf or /tf_static."""
        self.static = static
        self._cls = message_class
        self._pub = node.create_publisher(
            message_class, "/tf_static" if static else "/tf", tf_qos(static))
        self._static: Dict[str, object] = {}

    def sendTransform(self, transform) -> None:   # noqa: N802 (tf2_ros's name)
        """Publish one TransformStamped or a list of them."""
        items = list(transform) if isinstance(transform, (list, tuple)) \
            else [transform]
        if self.static:
            for t in items:
                self._static[t.child_frame_id] = t
            items = list(self._static.values())
        self._pub.publish(self._cls(transforms=items))


def tf_broadcaster(node, static: bool = False) -> Optional[object]:
    """Return a (static) transform broadcaster for ``node``, or None."""
    try:
        if static:
            from tf2_ros import StaticTransformBroadcaster as Broadcaster
        else:
            from tf2_ros import TransformBroadcaster as Broadcaster
        return Broadcaster(node)
    except ImportError:
        pass
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFPublisher(node, TFMessage, static)
