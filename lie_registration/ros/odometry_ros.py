"""
The node's side of sequential mode: tf look-ups, /tf_static, ~/reset.

* ``lookups(node, config)``: with tf2_ros importable, a Buffer and a
  TransformListener, and from them the session's ``mount_lookup`` (``base
  <- cloud frame``, the latest, a mount being static) and, with
  ``node.prior_frame``, its ``prior_lookup`` (the base's motion between two
  stamps in that frame, e.g. an EKF's odom); without tf2_ros neither, and
  a ``node.prior_frame`` is refused (rosmsg/sequential.py refuses a base
  frame without a mount).
* ``watch_tf_static(node, note)``: every transform on /tf_static (tf2_msgs,
  transient local as tf2_ros publishes it) goes to ``note(parent,
  child)``, so that the odometry never gives a frame a second parent.
* ``reset_endpoint(node, reset)``: ``~/reset`` as a std_srvs/Trigger
  service, or where std_srvs is not importable a std_msgs/Empty topic.
* ``summary(config, session)``: the start-up log line (frames, model,
  deskew, where the mount and the prior come from); ``attach`` sets the
  last three up on a node, ``log_notices`` logs the session's one-time
  notices.
"""

from typing import Callable, Optional, Tuple

from lie_registration.registration.config import ConfigError
from lie_registration.rosmsg import messages


class TfLookups:
    """tf2_ros's buffer answering the session's two questions."""

    def __init__(self, node, config):
        """Listen to /tf and /tf_static into a buffer of the node."""
        import tf2_ros
        self._tf2 = tf2_ros
        self.buffer = tf2_ros.Buffer()
        self.listener = tf2_ros.TransformListener(self.buffer, node)
        self.base = config.node.base_frame
        self.prior_frame = config.node.prior_frame

    def _lookup(self, target: str, source: str, stamp_ns: Optional[int]):
        from rclpy.time import Time
        when = Time() if stamp_ns is None else Time(nanoseconds=stamp_ns)
        try:
            msg = self.buffer.lookup_transform(target, source, when)
        except (self._tf2.LookupException, self._tf2.ConnectivityException,
                self._tf2.ExtrapolationException):
            return None
        return messages.estimate_from_messages(msg)

    def mount(self, frame_id: str, stamp_ns: int):
        """Return base <- frame_id (the latest), or None."""
        return self._lookup(self.base, frame_id, None)

    def prior(self, previous_ns: int, stamp_ns: int):
        """Return the base's motion previous <- current in prior_frame."""
        a = self._lookup(self.prior_frame, self.base, previous_ns)
        b = self._lookup(self.prior_frame, self.base, stamp_ns)
        if a is None or b is None:
            return None
        return a.inverse() @ b


def lookups(node, config) -> Tuple[Optional[Callable], Optional[Callable],
                                   str]:
    """Return (mount_lookup, prior_lookup, where the mount comes from)."""
    try:
        import tf2_ros  # noqa: F401
    except ImportError:
        if config.node.prior_frame:
            raise ConfigError(
                f"node.prior_frame is {config.node.prior_frame!r}, but "
                f"tf2_ros is not importable: no tf to take the prior "
                f"from (leave it empty for the constant-velocity guess)")
        return None, None, "node.sensor_to_base (tf2_ros not importable)"
    tf = TfLookups(node, config)
    return tf.mount, tf.prior if config.node.prior_frame else None, "tf"


def watch_tf_static(node, note: Callable[[str, str], None]):
    """Subscribe to /tf_static; call ``note(parent, child)`` for each."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    from lie_registration.ros.tf import tf_qos

    def on_message(msg):
        for t in msg.transforms:
            note(t.header.frame_id, t.child_frame_id)

    return node.create_subscription(TFMessage, "/tf_static", on_message,
                                    tf_qos(static=True))


def reset_endpoint(node, reset: Callable[[], str]):
    """Offer ``~/reset``: std_srvs/Trigger, else a std_msgs/Empty topic."""
    try:
        from std_srvs.srv import Trigger
    except ImportError:
        from std_msgs.msg import Empty
        return node.create_subscription(Empty, "~/reset",
                                        lambda _msg: reset(), 1)

    def on_request(_request, response):
        response.success = True
        response.message = reset()
        return response

    return node.create_service(Trigger, "~/reset", on_request)


def summary(cfg, session) -> str:
    """Return the start-up line of sequential mode: frames and the mount."""
    n, seq = cfg.node, session.sequence
    base = n.base_frame or "the cloud's frame"
    mount = {"none": "none (the base is the sensor)",
             "tf": "from tf (tf2_ros)",
             "sensor_to_base": "node.sensor_to_base "
             "(tf2_ros not importable)"}[seq.source]
    return (f"sequential mode: the odometry of {base} in {n.odom_frame}, "
            f"model {cfg.odometry.model}; the sensor's mount: "
            f"{mount}; prior: {n.prior_frame or 'constant velocity'}; "
            f"~/reset restarts it")


def attach(node, session: Callable, lock) -> tuple:
    """
    Give the node ``~/reset`` and the /tf_static watch; log the summary.

    ``session()`` returns the node's RegistrationSession, used under
    ``lock`` (the worker's).  Returns the endpoints (keep them).
    """
    def reset() -> str:
        with lock:
            session().reset()
            n = session().sequence.resets
        node.get_logger().warning(f"odometry reset on request (resets: {n})")
        return f"odometry reset; it restarts at the next cloud ({n} resets)"

    def note(parent: str, child: str) -> None:
        with lock:
            session().sequence.note_parent(parent, child)

    node.get_logger().info(summary(session().config, session()))
    return reset_endpoint(node, reset), watch_tf_static(node, note)


def detach(node, endpoints) -> None:
    """Destroy what ``attach`` created (the node's cleanup)."""
    for endpoint in endpoints:
        if endpoint is None:
            continue
        if hasattr(endpoint, "srv_type"):
            node.destroy_service(endpoint)
        else:
            node.destroy_subscription(endpoint)


def log_notices(logger, session) -> None:
    """Log sequential mode's one-time notices (no times, a second parent)."""
    sequence = session.sequence
    for name in ("no_times_notice", "parent_notice"):
        text = getattr(sequence, name, None)
        if text:
            setattr(sequence, name, None)
            logger.warning(text)
