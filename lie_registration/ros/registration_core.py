"""
What both registration nodes do: parameters, wiring, callbacks, worker.

``RegistrationCore`` is mixed into the plain node (ros/registration_node.py,
which configures and activates itself at start) and the lifecycle node
(ros/lifecycle_node.py, driven by configure/activate/deactivate/cleanup
transitions), so the two run one implementation in five steps:

* ``_declare_parameters``: every NodeConfig field (rosmsg/node_config.py)
  as a parameter ``<section>.<field>`` with its description, unit and
  range (ros/parameters.py); a start-up value of the wrong type or out of
  range, or a retired parameter name, is a StartupError, one line.
* ``configure``: validates the configuration (StartupError with the
  reason), creates the ROS-free session (rosmsg/session.py), the
  publishers, the /tf broadcasters, the steady status timer and the
  worker thread, which warms up first (loads the compiled kernels,
  registers two small scans, then freezes what exists out of the garbage
  collector's passes) so the first real pair does not pay for it.
* ``activate``: subscribes to the inputs; ``deactivate`` unsubscribes and
  forgets the jobs and clouds waiting; ``cleanup`` stops the worker and
  destroys what ``configure`` created.

Callbacks stay thin: a subscription callback only feeds the session's
pairer; a matched job goes into a bounded queue (newest jobs win, drops
are counted) that the worker drains oldest first, so a slow registration
never starves the executor.  Subscriptions and publishers get QoS
overrides by parameter and count incompatible-QoS events (ros/qos.py),
which the status on /diagnostics names.
"""

import collections
import copy
import gc
import threading
import time
from typing import Callable, Optional

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import (PoseWithCovarianceStamped, TransformStamped,
                               Vector3Stamped)
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import PointCloud2

from lie_registration.registration import kernel_cache
from lie_registration.registration.config import ConfigError
from lie_registration.registration.parameter_files import value_text
from lie_registration.ros import odometry_ros, qos
from lie_registration.ros.parameters import (declare, plain, refuse_retired,
                                             StartupError)
from lie_registration.ros.tf import tf_broadcaster
from lie_registration.rosmsg import messages
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.rosmsg.qos_events import QosEvents
from lie_registration.rosmsg.session import (DIAGNOSTIC_NAME,
                                             RegistrationSession)
from lie_registration.rosmsg.status import StatusReport

# Parameters that shape subscriptions, publishers, queues and frames: read
# only after start (plain node), or while configured (lifecycle node).
WIRING = {name for name in NodeConfig().flat() if name.startswith("node.")}
INPUTS = {"pair": ("source/points", "target/points"),
          "sequential": ("points",)}


def _malloc_trim():
    """Return glibc's malloc_trim (gives freed heap back), or None."""
    try:
        import ctypes
        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None


MALLOC_TRIM = _malloc_trim()


class RegistrationCore:
    """The registration nodes' implementation (module doc); a mixin."""

    def _core_init(self, tf_broadcaster_factory: Optional[Callable],
                   read_only_wiring: bool) -> None:
        """Declare the parameters and set up the state (called once)."""
        self._tf_factory = tf_broadcaster_factory or tf_broadcaster
        self._config = self._declare_parameters(read_only_wiring)
        self._lock = threading.Lock()
        self._session: Optional[RegistrationSession] = None
        self._subs, self._pub, self._timer = [], {}, None
        self._tf = self._static_tf = self._status = None
        self.qos_events = QosEvents()
        self._endpoints = qos.Endpoints(self, self.qos_events)
        self.pairs_dropped = 0
        self._queue = collections.deque()
        self._cond = threading.Condition()
        # Per worker: set to stop it; set once it has warmed up.
        self._stop, self._warm = threading.Event(), threading.Event()
        self._worker: Optional[threading.Thread] = None
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _declare_parameters(self, read_only_wiring) -> NodeConfig:
        config = NodeConfig()
        refuse_retired(self, NodeConfig.RETIRED)
        for name, value, meta in config.parameters():
            value = declare(self, name, value, meta,
                            read_only_wiring and name in WIRING)
            try:
                config.set(name, plain(value))
            except ConfigError as err:
                raise StartupError(f"parameter {err}") from None
        return config

    # -- transitions -------------------------------------------------------
    def configure(self) -> None:
        """Create the session, publishers, status and worker (module doc)."""
        try:
            self._config.validate()
        except ConfigError as err:
            raise StartupError(f"parameters: {err}") from None
        cfg = self._config
        sequential = cfg.node.mode == "sequential"
        try:
            mount, prior, _ = odometry_ros.lookups(self, cfg) \
                if sequential else (None, None, "")
            self._session = RegistrationSession(
                cfg, messages.rclpy_types(), self.get_fully_qualified_name(),
                mount_lookup=mount, prior_lookup=prior)
        except ConfigError as err:
            raise StartupError(f"parameters: {err}") from None
        out = qos.output_qos()
        topics = {"transform": (TransformStamped, "~/transform", out),
                  "pose": (PoseWithCovarianceStamped, "~/pose", out),
                  "scale": (Vector3Stamped, "~/scale", out),
                  "diagnostics": (DiagnosticArray, "/diagnostics", out)}
        if cfg.node.publish_aligned:
            topics["aligned"] = (PointCloud2, "~/aligned",
                                 qos.output_qos(qos.CLOUD_OUTPUT_DEPTH))
        if sequential:
            topics["odom"] = (Odometry, "~/odom", out)
        mapped = self._session.map_session is not None
        if mapped:                          # rosmsg/map_session.py
            topics["path"] = (Path, "~/path", out)
            topics["map_pose"] = (PoseWithCovarianceStamped, "~/map_pose",
                                  out)
        self._pub = {key: self._endpoints.publisher(
            *spec, create=self._publisher_factory())
            for key, spec in topics.items()}
        if sequential:
            self._odometry_io = odometry_ros.attach(
                self, lambda: self._session, self._lock)
        self._tf = self._static_tf = None
        if mapped or (cfg.node.publish_odom_tf if sequential
                      else cfg.node.publish_tf):
            self._tf = self._tf_factory(self)
            if self._tf is None:
                self.get_logger().warning(
                    "neither tf2_ros nor tf2_msgs is importable: /tf is not "
                    "published (~/transform is)")
        if sequential and cfg.node.publish_extrinsic_tf:
            self._static_tf = tf_broadcaster(self, static=True)
        self._status = StatusReport(
            self._session, [self.resolve_topic_name(t)
                            for t in INPUTS[cfg.node.mode]], self.qos_events)
        self._timer = self.create_timer(cfg.node.diagnostics_period,
                                        self._publish_status)
        self._stop, self._warm = threading.Event(), threading.Event()
        self._worker = threading.Thread(
            target=self._work, args=(self._session, self._stop, self._warm),
            name="registration_worker", daemon=True)
        self._worker.start()

    def activate(self) -> None:
        """Subscribe to the inputs of ``node.mode``."""
        cfg = self._config
        profile = qos.input_qos()
        model = cfg.odometry.model if cfg.node.mode == "sequential" else \
            cfg.estimation.model
        self._subs = [self._endpoints.subscription(
            PointCloud2, topic, lambda msg, i=index: self._on_cloud(i, msg),
            profile) for index, topic in enumerate(INPUTS[cfg.node.mode])]
        self.get_logger().info(
            f"ready: mode={cfg.node.mode}, model={model}, "
            + (f"voxel={cfg.preprocess.voxel_size} m"
               if cfg.preprocess.voxel_size is not None else
               "voxel derived from each cloud"))

    def deactivate(self) -> None:
        """Unsubscribe; forget the waiting jobs and unpaired clouds."""
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        with self._cond:
            self._queue.clear()
        with self._lock:
            if self._session is not None:
                self._session.pairer.reset()

    def cleanup(self) -> None:
        """
        Stop the worker (finishing the pair in hand), destroy the outputs.

        A worker still warming up (compiling kernels into an empty cache
        takes long) is not waited for: it is a daemon thread with
        nothing to finish, and Ctrl-C must stop the node at once.
        """
        self.deactivate()
        with self._cond:
            self._stop.set()
            self._cond.notify_all()
        if self._worker is not None and self._worker.is_alive():
            self._worker.join(None if self._warm.is_set() else 1.0)
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None
        for pub in self._pub.values():
            self._destroy_publisher(pub)
        self._pub = {}
        odometry_ros.detach(self, getattr(self, "_odometry_io", ()))
        self._odometry_io = ()
        self._session = None

    def _publisher_factory(self) -> Callable:
        """Return the function that creates publishers (create_publisher)."""
        return self.create_publisher

    def _destroy_publisher(self, publisher) -> None:
        self.destroy_publisher(publisher)

    def _wiring_changeable(self) -> bool:
        """Whether node.* parameters may change now (lifecycle: unconfigured)."""
        return False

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
        staged = copy.deepcopy(self._config)   # may be invalid unconfigured
        flat = staged.flat()
        changes = []
        for p in params:
            if p.name not in flat:      # use_sim_time, qos_overrides.*
                continue
            if p.name in WIRING and not self._wiring_changeable():
                reason = (f"{p.name} shapes the node's topics and queues: "
                          f"it changes only while the node is unconfigured")
                return SetParametersResult(successful=False, reason=reason)
            try:
                old = staged.flat()[p.name]
                staged.set(p.name, plain(p.value))
                changes.append(f"{p.name}: {value_text(old)} -> "
                               f"{value_text(staged.flat()[p.name])}")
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
            if self._session is not None:
                self._session.config = staged
        for text in changes:
            self.get_logger().info(f"parameter {text} (from the next pair)")
        return SetParametersResult(successful=True)

    # -- worker ------------------------------------------------------------
    def _work(self, session, stop: threading.Event,
              warm: threading.Event) -> None:
        t0 = time.perf_counter()
        kernel_cache.warm_up()
        loaded, compiled = kernel_cache.cache_counts()
        session.warm_up()
        # What start-up made (modules, kernels, message classes) stays for
        # good: out of the collector's generations, so that its passes
        # during a frame walk only the frame's objects.
        gc.freeze()
        warm.set()
        if not stop.is_set():
            self.get_logger().info(
                f"warmed up in {time.perf_counter() - t0:.2f} s (compiled "
                f"kernels: {loaded} loaded from the disk cache, {compiled} "
                f"compiled now; one registration)")
        while True:
            with self._cond:
                while not self._queue and not stop.is_set():
                    self._cond.wait(timeout=0.5)
                if stop.is_set():
                    return
                job, received = self._queue.popleft()
            try:
                out = session.process(job, received)
                self._publish(session, out)
                if session.sequence is not None:
                    session.sequence.finish()   # the frame's deferred work
            except Exception as err:    # the node must not die on a pair
                self._report_error(f"unexpected failure: {err!r}")

    def _publish(self, session, out) -> None:
        odometry_ros.log_notices(self.get_logger(), session)
        derived = session.derived_changed
        if derived:
            session.derived_changed = None
            self.get_logger().info("derived from the cloud: " + ", ".join(
                f"{k} = {v:.4g} m" for k, v in derived.items()))
        if out is None:
            with self._lock:
                static = session.static_tf
                session.static_tf = None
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
            static = session.static_tf
            session.static_tf = None
        t0 = time.perf_counter()
        diag = out.messages.pop("diagnostics")
        diag.header.stamp = self.get_clock().now().to_msg()
        tfs = [t for t in (out.messages.pop("tf", None),
                           out.messages.pop("map_tf", None)) if t is not None]
        for key, msg in out.messages.items():
            self._pub[key].publish(msg)
        if self._tf is not None and tfs:
            # one TFMessage; a lone transform as before the map side
            self._tf.sendTransform(tfs if len(tfs) > 1 else tfs[0])
        if self._static_tf is not None and static is not None:
            self._static_tf.sendTransform(static)
        self._pub["diagnostics"].publish(diag)
        session.publish_seconds = time.perf_counter() - t0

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
        session, pub = self._session, self._pub.get("diagnostics")
        if session is None or pub is None or not rclpy.ok(
                context=self.context):
            return
        values = dict(session.counters(), error=reason)
        msg = messages.diagnostic_array(
            session.types, self.get_clock().now().nanoseconds,
            DIAGNOSTIC_NAME, messages.ERROR, reason, values,
            self.get_fully_qualified_name())
        pub.publish(msg)

    def wait_ready(self, timeout: Optional[float] = None) -> bool:
        """Wait until the worker has warmed up; return whether it has."""
        return self._warm.wait(timeout)
