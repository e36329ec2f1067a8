"""
The ROS 2 node: pairs of clouds in, similarity with uncertainty out.

``ros2 run lie_registration registration_node`` (node name
``registration_node``).  Callbacks stay thin: a subscription callback only
feeds the pairer of lie_registration.rosmsg.session; a matched pair goes into a
bounded queue (newest pairs win, drops are counted) that one worker thread
drains oldest first, so a slow registration never starves the executor.
In sequential mode a job is a cloud, paired with the last cloud processed
when it is processed, so dropped clouds only lengthen a step of the
odometry.  The worker warms up (one small registration) before the first
job, so the first real pair does not pay the start-up cost.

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
  ``node.publish_odom_tf``) and ``/tf_static`` (``node.sensor_to_base``
  with ``node.publish_extrinsic_tf``), through tf2_ros or tf2_msgs
  (ros/tf.py).

Parameters: every RegistrationConfig field, named ``<section>.<field>``,
declared with its description and range; the ``node.*`` ones that shape
the node's wiring are read-only after start; every accepted change is
logged.  ``registration_node --help`` prints them and exits before rclpy
starts (no DDS).
"""

import collections
import sys
import threading
import time
from typing import Callable, List, Optional

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import (PoseWithCovarianceStamped, TransformStamped,
                               Vector3Stamped)
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange,
                                ParameterDescriptor, SetParametersResult)
from rclpy.node import Node
from rclpy.qos import (qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from nav_msgs.msg import Odometry
from sensor_msgs.msg import PointCloud2

from lie_registration.registration.config import (ConfigError,
                                                  RegistrationConfig)
from lie_registration.ros import odometry_ros
from lie_registration.ros.spin import spin_node
from lie_registration.ros.tf import tf_broadcaster
from lie_registration.rosmsg import messages
from lie_registration.rosmsg.session import (DIAGNOSTIC_NAME,
                                             RegistrationSession)
from lie_registration.rosmsg.status import StatusReport
from lie_registration.rosmsg.usage import node_usage, wants_help

# Parameters that shape subscriptions, publishers, queues and frames.
READ_ONLY = {"node.mode", "node.reliable", "node.queue_size", "node.slop",
             "node.worker_queue", "node.publish_aligned", "node.publish_tf",
             "node.odom_frame", "node.queue_megabytes",
             "node.diagnostics_period", "node.base_frame",
             "node.sensor_to_base", "node.publish_odom_tf",
             "node.publish_extrinsic_tf", "node.invert_odom_tf",
             "node.prior_frame"}


def _malloc_trim():
    """Return glibc's malloc_trim (gives freed heap back), or None."""
    try:
        import ctypes
        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


MALLOC_TRIM = _malloc_trim()


def default_tf_broadcaster(node: Node):
    """Return a /tf broadcaster (tf2_ros, else tf2_msgs), or None."""
    return tf_broadcaster(node)


def _plain(value):
    """Return a parameter value as the plain Python type config expects."""
    if isinstance(value, (list, tuple)) or (hasattr(value, "tolist")
                                            and not isinstance(value, str)):
        return list(value)
    return value


def _descriptor(name: str, meta: dict) -> ParameterDescriptor:
    unit = f" [{meta['unit']}]" if meta.get("unit") else ""
    choices = meta.get("choices")
    text = meta["description"] + unit
    if choices:
        text += f" (one of: {', '.join(choices)})"
    # A list whose default is empty ("not given") takes its type when set.
    desc = ParameterDescriptor(name=name, description=text,
                               read_only=name in READ_ONLY,
                               dynamic_typing=bool(meta.get("optional")))
    lo, hi = meta.get("range", (None, None))
    if lo is not None and meta["type"] is float:
        desc.floating_point_range = [FloatingPointRange(
            from_value=float(lo), to_value=float(hi), step=0.0)]
    elif lo is not None and meta["type"] is int:
        desc.integer_range = [IntegerRange(from_value=int(lo),
                                           to_value=int(hi), step=1)]
    return desc


class RegistrationNode(Node):
    """Register pairs (or a sequence) of PointCloud2 and publish S, cov."""

    def __init__(self, *, tf_broadcaster_factory: Optional[Callable] = None,
                 **kwargs):
        """
        Create the node; ``kwargs`` go to rclpy's Node (context, ...).

        ``tf_broadcaster_factory(node)`` returns an object with
        ``sendTransform``; by default tf2_ros's TransformBroadcaster when
        importable, else a TFMessage publisher (ros/tf.py).
        """
        super().__init__("registration_node", **kwargs)
        self._config = RegistrationConfig()
        for name, value, meta in self._config.parameters():
            value = self.declare_parameter(
                name, value, _descriptor(name, meta)).value
            try:
                self._config.set(name, _plain(value))
            except ConfigError as err:
                raise ValueError(f"parameter {err}") from None
        self._config.validate()
        cfg = self._config
        sequential = cfg.node.mode == "sequential"
        try:
            mount, prior, _ = odometry_ros.lookups(self, cfg) \
                if sequential else (None, None, "")
            self._session = RegistrationSession(
                cfg, messages.rclpy_types(), self.get_fully_qualified_name(),
                mount_lookup=mount, prior_lookup=prior)
        except ConfigError as err:
            raise ValueError(f"parameters: {err}") from None
        self._lock = threading.Lock()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        qos = qos_profile_sensor_data
        if cfg.node.reliable:
            qos = QoSProfile(depth=cfg.node.queue_size,
                             reliability=ReliabilityPolicy.RELIABLE)
        self._subs = []
        if cfg.node.mode == "pair":
            for index, topic in enumerate(("source/points", "target/points")):
                self._subs.append(self.create_subscription(
                    PointCloud2, topic,
                    lambda msg, i=index: self._on_cloud(i, msg), qos))
        else:
            self._subs.append(self.create_subscription(
                PointCloud2, "points", lambda msg: self._on_cloud(0, msg),
                qos))
        self._pub = {
            "transform": self.create_publisher(TransformStamped,
                                               "~/transform", 10),
            "pose": self.create_publisher(PoseWithCovarianceStamped,
                                          "~/pose", 10),
            "scale": self.create_publisher(Vector3Stamped, "~/scale", 10),
            "diagnostics": self.create_publisher(DiagnosticArray,
                                                 "/diagnostics", 10),
        }
        if cfg.node.publish_aligned:
            self._pub["aligned"] = self.create_publisher(
                PointCloud2, "~/aligned", qos_profile_sensor_data)
        if sequential:
            self._pub["odom"] = self.create_publisher(Odometry, "~/odom", 10)
            self._odometry_io = odometry_ros.attach(
                self, lambda: self._session, self._lock)
        self._tf = self._static_tf = None
        if cfg.node.publish_odom_tf if sequential else cfg.node.publish_tf:
            factory = tf_broadcaster_factory or default_tf_broadcaster
            self._tf = factory(self)
            if self._tf is None:
                self.get_logger().warning(
                    "neither tf2_ros nor tf2_msgs is importable: /tf is not "
                    "published (~/transform is)")
        if sequential and cfg.node.publish_extrinsic_tf:
            self._static_tf = tf_broadcaster(self, static=True)
        self._status = StatusReport(
            self._session, [sub.topic_name
                            for sub in self._subs])
        self._timer = self.create_timer(cfg.node.diagnostics_period,
                                        self._publish_status)
        self.pairs_dropped = 0
        self._queue = collections.deque()
        self._cond = threading.Condition()
        self._stop = False
        self._warm = threading.Event()      # set once warm_up has run
        self._worker = threading.Thread(target=self._work,
                                        name="registration_worker",
                                        daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"ready: mode={cfg.node.mode}, model="
            f"{cfg.odometry.model if sequential else cfg.estimation.model}, "
            + (f"voxel={cfg.preprocess.voxel_size} m"
               if cfg.preprocess.voxel_size else
               "voxel derived from each cloud"))

    # -- callbacks (thin) --------------------------------------------------
    def _on_cloud(self, index: int, msg: PointCloud2) -> None:
        received = time.perf_counter()
        try:
            with self._lock:
                job = self._session.add(index, msg)
        except ValueError as err:
            self._report_error(f"cloud without a usable stamp: {err}")
            return
        if job is None:
            return
        with self._cond:
            # Keep the newest jobs: the oldest waiting one makes room.
            if len(self._queue) >= self._config.node.worker_queue:
                self._queue.popleft()
                self.pairs_dropped += 1
                self._session.worker_dropped = self.pairs_dropped
            self._queue.append((job, received))
            self._cond.notify()

    def _on_set_parameters(self, params) -> SetParametersResult:
        staged = RegistrationConfig.from_dict(self._config.to_dict())
        changes = []
        for p in params:
            if p.name == "use_sim_time":
                continue
            try:
                old = staged.flat()[p.name] if p.name in staged.flat() \
                    else None
                staged.set(p.name, _plain(p.value))
                changes.append(f"{p.name}: {old!r} -> "
                               f"{staged.flat()[p.name]!r}")
            except ConfigError as err:
                self.get_logger().warning(f"parameter refused: {err}")
                return SetParametersResult(successful=False, reason=str(err))
        try:
            staged.validate()
        except ConfigError as err:
            self.get_logger().warning(f"parameters refused: {err}")
            return SetParametersResult(successful=False, reason=str(err))
        with self._lock:
            self._config = staged
            self._session.config = staged
        for text in changes:
            self.get_logger().info(f"parameter {text} (from the next pair)")
        return SetParametersResult(successful=True)

    # -- worker ------------------------------------------------------------
    def _work(self) -> None:
        seconds = self._session.warm_up()
        self._warm.set()
        if not self._stop:
            self.get_logger().info(f"warmed up in {seconds:.2f} s (imports, "
                                   f"compiled kernels, one registration)")
        while True:
            with self._cond:
                while not self._queue and not self._stop:
                    self._cond.wait(timeout=0.5)
                if self._stop:
                    return
                job, received = self._queue.popleft()
            try:
                with self._lock:
                    session = self._session
                out = session.process(job, received)
                self._publish(out)
            except Exception as err:    # the node must not die on a pair
                self._report_error(f"unexpected failure: {err!r}")

    def _publish(self, out) -> None:
        odometry_ros.log_notices(self.get_logger(), self._session)
        derived = self._session.derived_changed
        if derived:
            self._session.derived_changed = None
            self.get_logger().info("derived from the cloud: " + ", ".join(
                f"{k} = {v:.4g} m" for k, v in derived.items()))
        if out is None:
            with self._lock:
                static = self._session.static_tf
                self._session.static_tf = None
            if self._static_tf is not None and static is not None:
                self._static_tf.sendTransform(static)
            return
        if not rclpy.ok(context=self.context):
            return
        if not out.ok:
            self.get_logger().error(f"pair at {out.stamp_ns} ns: "
                                    f"{out.error}")
        elif out.result is not None and out.result.status == "suspect":
            self.get_logger().warning(
                f"pair at {out.stamp_ns} ns is suspect: "
                + "; ".join(out.result.reasons))
        with self._lock:
            self._status.pair_done(out)
            static = self._session.static_tf
            self._session.static_tf = None
        diag = out.messages.pop("diagnostics")
        diag.header.stamp = self.get_clock().now().to_msg()
        tf = out.messages.pop("tf", None)
        for key, msg in out.messages.items():
            self._pub[key].publish(msg)
        if self._tf is not None and tf is not None:
            self._tf.sendTransform(tf)
        if self._static_tf is not None and static is not None:
            self._static_tf.sendTransform(static)
        self._pub["diagnostics"].publish(diag)

    def _publish_status(self) -> None:
        """Publish the steady status (every node.diagnostics_period)."""
        if not rclpy.ok(context=self.context):
            return
        with self._lock:
            msg = self._status.message(self.get_clock().now().nanoseconds,
                                       self.get_fully_qualified_name())
        self._pub["diagnostics"].publish(msg)
        if MALLOC_TRIM is not None:
            # Freed clouds stay in glibc's arenas otherwise: after a burst
            # the RSS would stay at its peak (measured: benchmarks/
            # bench_soak.py).
            MALLOC_TRIM(0)

    def _report_error(self, reason: str) -> None:
        self.get_logger().error(reason)
        if not rclpy.ok(context=self.context):
            return
        values = dict(self._session.counters(), error=reason)
        msg = messages.diagnostic_array(
            self._session.types, self.get_clock().now().nanoseconds,
            DIAGNOSTIC_NAME, messages.ERROR, reason, values,
            self.get_fully_qualified_name())
        self._pub["diagnostics"].publish(msg)

    def wait_ready(self, timeout: Optional[float] = None) -> bool:
        """Wait until the worker has warmed up; return whether it has."""
        return self._warm.wait(timeout)

    def destroy_node(self) -> None:
        """
        Stop the worker (finishing the pair in hand), then the node.

        A worker still warming up (compiling the kernels into an empty
        cache takes 10-30 s) is not waited for: it is a daemon thread with
        nothing to finish, and Ctrl-C must stop the node at once.
        """
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._worker.is_alive():
            self._worker.join(None if self._warm.is_set() else 1.0)
        super().destroy_node()


USAGE = ("Register pairs (or a sequence) of sensor_msgs/PointCloud2 whose "
         "points may carry covariances; publish the similarity with its "
         "uncertainty.")
TOPICS = """topics (remap with -r NAME:=TOPIC):
  in  source/points, target/points  (node.mode:=pair)
  in  points                        (node.mode:=sequential)
  out ~/transform ~/pose ~/scale ~/aligned ~/odom /diagnostics /tf /tf_static"""


def main(args: Optional[List[str]] = None) -> int:
    """Entry point of ``ros2 run lie_registration registration_node``."""
    argv = sys.argv if args is None else args
    if wants_help(argv[1:]):
        print(node_usage("registration_node", USAGE, RegistrationConfig(),
                         READ_ONLY, TOPICS))
        return 0
    return spin_node(RegistrationNode, args)


if __name__ == "__main__":
    sys.exit(main())
