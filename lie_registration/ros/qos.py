"""
The nodes' QoS: defaults that connect, overrides by parameter, events.

Defaults (REP 2003, as image_pipeline does):

* inputs (clouds, disparity images, camera_info): sensor data, i.e. best
  effort, volatile, keep last 5.  A best-effort subscription matches
  reliable and best-effort publishers alike, so it connects to
  velodyne_pointcloud (reliable, depth 10), ouster-ros (sensor data, or
  reliable with ``use_system_default_qos``), stereo_image_proc (reliable,
  depth 1) and ``ros2 bag play``.  A reliable input (which best-effort
  drivers do not offer) is an override, below.
* outputs: reliable, volatile (keep last 10; clouds keep last 5), which
  reliable and best-effort subscribers both accept.

Every subscription and publisher declares the read-only parameters
``qos_overrides.<topic>.<subscription|publisher>.<policy>`` for history,
depth, reliability and durability (rclpy's QoSOverridingOptions), with
``<topic>`` the fully resolved name after remapping, e.g.
``-p qos_overrides./velodyne_points.subscription.reliability:=reliable``.
A value rclpy cannot read ends the start-up with one line (StartupError).

Every endpoint reports incompatible-QoS events (a publisher whose offer
the node's subscription does not accept, a subscriber requesting what
the node's publisher does not offer) to a rosmsg.qos_events.QosEvents,
which the nodes' status on /diagnostics names, and logs them.
"""

from typing import Callable, Optional

from rclpy.event_handler import (PublisherEventCallbacks,
                                 SubscriptionEventCallbacks)
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSPolicyKind,
                       QoSProfile, ReliabilityPolicy, qos_policy_name_from_kind)
from rclpy.qos_overriding_options import (InvalidQosOverridesError,
                                          QoSOverridingOptions)

from lie_registration.ros.parameters import StartupError
from lie_registration.rosmsg.qos_events import QosEvents

POLICIES = (QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH,
            QoSPolicyKind.RELIABILITY, QoSPolicyKind.DURABILITY)
CHOICES = ("reliability: best_effort|reliable|system_default; durability: "
           "volatile|transient_local|system_default; history: "
           "keep_last|keep_all|system_default; depth: an integer")


def input_qos(depth: int = 5) -> QoSProfile:
    """Return the default input profile: sensor data (best effort)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=int(depth),
        reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE)


def output_qos(depth: int = 10) -> QoSProfile:
    """Return the default output profile: reliable, volatile."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


CLOUD_OUTPUT_DEPTH = 5


class Endpoints:
    """Create a node's subscriptions and publishers with overrides, events."""

    def __init__(self, node, events: Optional[QosEvents] = None):
        """Work on ``node``; record incompatible-QoS events in ``events``."""
        self.node = node
        self.events = events if events is not None else QosEvents()

    def _on_event(self, topic: str, kind: str):
        def record(info) -> None:
            text = self.events.add(
                topic, kind, qos_policy_name_from_kind(info.last_policy_kind),
                info.total_count)
            self.node.get_logger().warning(text)
        return record

    def _create(self, kind: str, topic: str, make: Callable):
        resolved = self.node.resolve_topic_name(topic)
        options = QoSOverridingOptions(POLICIES)
        handler = self._on_event(resolved, kind)
        callbacks = (SubscriptionEventCallbacks(incompatible_qos=handler)
                     if kind == "subscription" else
                     PublisherEventCallbacks(incompatible_qos=handler))
        try:
            return make(options, callbacks)
        except (KeyError, ValueError, RuntimeError,
                InvalidQosOverridesError) as err:
            raise StartupError(
                f"qos_overrides.{resolved}.{kind}: a value is not a QoS "
                f"setting ({err}; {CHOICES})") from None

    def subscription(self, msg_type, topic: str, callback,
                     qos: QoSProfile):
        """Create a subscription with QoS overrides and event counting."""
        return self._create("subscription", topic, lambda o, c:
                            self.node.create_subscription(
                                msg_type, topic, callback, qos,
                                qos_overriding_options=o,
                                event_callbacks=c))

    def publisher(self, msg_type, topic: str, qos: QoSProfile,
                  create: Optional[Callable] = None):
        """
        Create a publisher with QoS overrides and event counting.

        ``create`` is the node's factory (``create_lifecycle_publisher``
        for a lifecycle node), ``create_publisher`` by default.
        """
        create = create or self.node.create_publisher
        return self._create("publisher", topic, lambda o, c: create(
            msg_type, topic, qos, qos_overriding_options=o,
            event_callbacks=c))
