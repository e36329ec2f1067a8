"""
The registration node's behaviour without ROS: pairing, registration, outputs.

``RegistrationSession`` is what ros/registration_node.py runs inside its
callbacks and worker, and what apps/bag.py runs over a recorded bag, so
the same bag through the node and through ``lie-registration bag`` gives
the same numbers:

* pair mode: source and target clouds are paired by header stamp with the
  approximate-time rules of rosmsg/sync.py (queue_size, slop); each pair is
  registered source -> target; outputs have the target frame as parent,
  the source frame as child and the source stamp.
* sequential mode: one stream through lie_registration.Odometry (each
  cloud registered to a local map, deskewed, rosmsg/sequential.py); every
  output is the pose of ``node.base_frame`` in ``node.odom_frame`` (REP
  105) at the cloud's stamp, the first cloud's included (the origin);
  a stamp older than the last resets the odometry (counted, WARN).

``add(index, msg)`` returns jobs; ``process(job)`` returns an ``Outcome``:
the result or the error, and the output messages of the given
MessageTypes (rclpy or rosbags).  Its ``level`` and ``reasons`` are what
the pair's diagnostics say (OK, WARN with the reasons, ERROR: nothing
else published); ``messages["tf"]``, when present, is the transform to
broadcast on /tf (pair mode: target <- source when ``node.publish_tf``;
sequential mode: see rosmsg/sequential.py).  Sequential mode also gives
``messages["odom"]`` (nav_msgs/Odometry) and, with
``node.publish_extrinsic_tf``, ``static_tf`` (base <- sensor) once.

Rough input is counted, not silent (``counters()``): NaN/Inf points
dropped, clouds with an empty ``frame_id`` (their frame is named
``unnamed_source`` / ``unnamed_target`` / ``unnamed_sensor`` and the pair
is WARN: tf has no empty frame), clouds evicted unpaired, by the
approximate-time rules or by the byte bound ``node.queue_megabytes``.
"""

import time
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

from lie_registration.clouds.cloud import Cloud, CloudError
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.registration.pipeline import register, RegistrationError
from lie_registration.rosmsg.pointcloud2 import from_pointcloud2
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg import messages
from lie_registration.rosmsg.map_session import map_session_for
from lie_registration.rosmsg.sequential import Sequence
from lie_registration.rosmsg.sync import ApproximateTimePairer, stamp_to_ns
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.threads import single_blas_thread

DIAGNOSTIC_NAME = "registration_node: registration"
UNNAMED = {"source": "unnamed_source", "target": "unnamed_target",
           "sensor": "unnamed_sensor"}


def message_bytes(msg) -> int:
    """Return the size of a PointCloud2's data (what a queue holds)."""
    data = getattr(msg, "data", b"")
    return len(data) * getattr(data, "itemsize", 1)


@dataclass
class Outcome:
    """What one pair produced: messages to publish, or why it failed."""

    stamp_ns: int
    messages: Dict[str, Any] = field(default_factory=dict)
    result: Any = None      # RegistrationResult, or OdometryStep
    error: Optional[str] = None
    relative: Optional[SimilarityEstimate] = None   # sequential: the step
    # What transform/pose/scale carry: the pair's estimate, or in
    # sequential mode the accumulated pose.
    published: Optional[SimilarityEstimate] = None
    level: int = 0                      # messages.OK, WARN or ERROR
    reasons: Tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """Whether the pair produced an estimate."""
        return self.error is None


class RegistrationSession:
    """Pair clouds and register them as the node does (see module doc)."""

    def __init__(self, config: NodeConfig,
                 types: messages.MessageTypes, node_name: str =
                 "registration_node", mount_lookup=None, prior_lookup=None):
        """
        Set up the pairing for ``config.node.mode``.

        ``mount_lookup`` and ``prior_lookup``: sequential mode's tf look-ups
        (rosmsg/sequential.py), None without tf.  Raises ConfigError when
        sequential mode has a base frame and no way to the sensor's mount.
        """
        config.validate()
        self.config = config
        self.types = types
        self.node_name = node_name
        n = config.node
        self.pairer = ApproximateTimePairer(
            2, n.queue_size, n.slop, max_bytes=int(n.queue_megabytes * 1e6),
            size_of=message_bytes)
        self.sequence = Sequence(config, types, mount_lookup, prior_lookup) \
            if n.mode == "sequential" else None
        self.processed = 0
        self.failed = 0
        self.out_of_order = 0
        # Settings derived from the clouds (registration/defaults.py): the
        # node logs them when they first appear or change by over 10 %.
        self.derived_changed: Optional[Dict[str, float]] = None
        self._last_derived: Optional[Dict[str, float]] = None
        self.received = [0, 0]
        self.last_stamp: list = [None, None]
        self.nonfinite_dropped = 0
        self.unnamed_frames = 0
        self.worker_dropped = 0         # the node's worker queue
        # The node's time to publish the last outcome; this job's stages.
        self.publish_seconds = 0.0
        self._stages: Dict[str, float] = {}
        self._warnings: list = []
        self.map_session = map_session_for(config, types)   # or None

    # -- pairing ---------------------------------------------------------
    def add(self, index: int, msg) -> Optional[Tuple[Any, ...]]:
        """
        Add a cloud message; return a job for ``process`` when one is ready.

        Pair mode: index 0 is the source topic, 1 the target topic, and the
        job is the (source, target) pair once the approximate-time rules
        match one.  Sequential mode: every cloud is a job ``(msg,)``; it is
        paired with the last cloud processed when it is processed, so that
        clouds skipped by a busy worker never break the odometry chain.
        Raises ValueError for a message without a usable stamp.
        """
        stamp = stamp_to_ns(msg.header.stamp)
        self.received[index] += 1
        self.last_stamp[index] = stamp
        if self.config.node.mode == "pair":
            return self.pairer.add(index, stamp, msg)
        return (msg,)

    # -- registration ------------------------------------------------------
    def process(self, job: Tuple[Any, ...],
                received: Optional[float] = None) -> Optional[Outcome]:
        """
        Register one job from ``add`` and build the outputs.

        Never raises for bad data: a malformed cloud or a failed
        registration comes back as ``Outcome.error`` with an ERROR
        diagnostic, and the session goes on with the next job.
        """
        received = time.perf_counter() if received is None else received
        self._stages = {"queue": time.perf_counter() - received}
        with single_blas_thread():      # see estimation/threads.py
            return self._process(job, received)

    def _stage(self, name: str, since: float) -> float:
        """Add the time since ``since`` to stage ``name``; return now."""
        now = time.perf_counter()
        self._stages[name] = self._stages.get(name, 0.0) + now - since
        return now

    def stage_text(self, result=None) -> str:
        """Return the job's stages and ``result.timing`` as ``name=ms``."""
        stages = dict(self._stages, publish_previous=self.publish_seconds)
        stages.update(getattr(result, "timing", None) or {})
        stages.pop("total", None)
        return " ".join(f"{k}={1e3 * v:.1f}" for k, v in stages.items())

    def _process(self, job, received) -> Optional[Outcome]:
        self._warnings = []
        if len(job) == 1:
            return self._process_sequential(job[0], received)
        source_msg, target_msg = job
        stamp = stamp_to_ns(source_msg.header.stamp)
        try:
            t0 = time.perf_counter()
            source = self._cloud(source_msg, "source")
            target = self._cloud(target_msg, "target")
            t0 = self._stage("decode", t0)
            result = register(source, target, self.config)
            self._stage("register", t0)
        except (CloudError, RegistrationError, ValueError) as err:
            self.failed += 1
            return self._failure(stamp, str(err))
        if result.status == "failed":
            return self._rejected(stamp, result)
        return self._outcome(stamp, result, result.estimate, target.frame_id,
                             source, target, received)

    @property
    def odometry(self):
        """Return sequential mode's Odometry (None before the first cloud)."""
        return None if self.sequence is None else self.sequence.odometry

    @property
    def static_tf(self):
        """Return the mount base -> sensor to put on /tf_static, once."""
        return None if self.sequence is None else self.sequence.static_tf

    @static_tf.setter
    def static_tf(self, value) -> None:
        if self.sequence is not None:
            self.sequence.static_tf = value

    def _process_sequential(self, msg, received) -> Optional[Outcome]:
        stamp = stamp_to_ns(msg.header.stamp)
        last = self.sequence.odometry
        if last is not None and last._last_stamp is not None and \
                stamp < last._last_stamp:
            self.out_of_order += 1
        t0 = time.perf_counter()
        try:
            cloud = self._cloud(msg, "sensor")
        except CloudError as err:
            self.failed += 1
            return self._failure(stamp, str(err))
        t0 = self._stage("decode", t0)
        step, why = self.sequence.register(cloud, stamp)
        t0 = self._stage("register", t0)
        if step is None:
            self.failed += 1
            return self._failure(stamp, why)
        if step.status == "failed":
            return self._rejected(stamp, step)
        extra = self.sequence.messages(step, cloud, stamp)
        if self.map_session is not None:
            extra.update(self._map_messages(cloud, step, stamp))
        self._stage("outputs", t0)
        out = self._outcome(stamp, step, step.pose,
                            self.config.node.odom_frame, cloud, cloud,
                            received)
        out.messages.update(extra)
        out.relative = step.motion
        return out

    def _map_messages(self, cloud: Cloud, step, stamp: int) -> dict:
        """Return the map side's messages for a frame (map_session.py)."""
        if step.reset:
            self.map_session.reset()
        e = self.sequence.odometry.extrinsic
        return self.map_session.step(
            cloud, e.inverse() @ step.pose @ e,
            e.inverse() @ step.motion @ e, step.status, stamp, e,
            self.config.node.odom_frame, self.sequence.base_frame(cloud))

    def _note_derived(self, result) -> None:
        """Remember what register() derived; flag it when it changed."""
        if not result.derived:
            return
        old = self._last_derived
        if old is None or any(abs(result.derived[k] - old.get(k, 0.0))
                              > 0.1 * abs(result.derived[k])
                              for k in result.derived):
            self.derived_changed = dict(result.derived)
        self._last_derived = dict(result.derived)

    def _outcome(self, stamp, result, published, parent, source, target,
                 received) -> Outcome:
        """Build the output messages of a successful registration."""
        t0 = time.perf_counter()
        self.processed += 1
        self._note_derived(result)
        cfg = self.config
        out = Outcome(stamp, result=result, published=published)
        child = source.frame_id
        t = self.types
        out.messages["transform"] = messages.transform_stamped(
            t, published, stamp, parent, child)
        out.messages["pose"] = messages.pose_with_covariance(
            t, published, stamp, parent)
        out.messages["scale"] = messages.scale_stamped(t, published, stamp,
                                                       parent)
        pair = cfg.node.mode == "pair"      # sequential: sequential.py
        if pair and cfg.node.publish_tf:
            out.messages["tf"] = out.messages["transform"]
        if pair and cfg.node.publish_aligned:
            aligned = source.transformed(result.estimate,
                                         frame_id=target.frame_id)
            out.messages["aligned"] = to_pointcloud2(
                aligned, t.PointCloud2, typestore=t.typestore)
        values = messages.estimate_values(result)
        values["source_stamp_ns"] = str(stamp)
        values["latency_ms"] = f"{1e3 * (time.perf_counter() - received):.1f}"
        self._stage("outputs", t0)
        values["stages_ms"] = self.stage_text(result)
        values.update(self.counters())
        # The verdict's level and reasons, and what the messages showed
        # (NaN points dropped, empty frame ids) as warnings beside it.
        reasons = list(result.reasons) + list(self._warnings)
        out.level = max(messages.VERDICT_LEVEL[result.status],
                        messages.WARN if self._warnings else messages.OK)
        out.reasons = tuple(reasons)
        text = "registered" if not reasons else (
            f"registered, {result.status}: " + "; ".join(reasons))
        values["reasons"] = "; ".join(reasons) or "none"
        out.messages["diagnostics"] = messages.diagnostic_array(
            t, stamp, DIAGNOSTIC_NAME, out.level, text, values,
            self.node_name)
        return out

    def warm_up(self) -> float:
        """
        Load the compiled kernels, register two small scans, forget them.

        The first registration of a process pays for imports and start-up
        (Open3D, KISS-ICP) and for loading the compiled kernels from
        numba's disk cache (compiling them, when the cache is empty: a
        fresh install that skipped ``make venv``'s
        compile step); a node calls this before its first real pair.
        Nothing of the session's state changes.  Returns the seconds taken.
        """
        from lie_registration.clouds import kernels as cloud_kernels
        from lie_registration.clouds import simulate
        from lie_registration.estimation import kernels
        from lie_registration.registration import map_kernels
        from lie_registration.registration.odometry import Odometry

        t0 = time.perf_counter()
        kernels.warm_up()
        cloud_kernels.warm_up()
        map_kernels.warm_up()
        src, tgt, _ = simulate.lidar_pair(0, beams=8, azimuth_steps=180,
                                          outlier_fraction=0.0)
        try:
            if self.sequence is None:
                register(src, tgt, self.config)
            else:
                odometry = Odometry(self.config)
                for stamp, cloud in enumerate((tgt, src)):
                    cloud.stamp = stamp * 100_000_000
                    odometry.register_frame(cloud)
        except (RegistrationError, ValueError):
            pass
        return time.perf_counter() - t0

    def _cloud(self, msg, which: str) -> Cloud:
        try:
            cloud, dropped = from_pointcloud2(
                msg, covariance_kind=self.config.covariance.kind,
                return_dropped=True)
        except CloudError as err:
            raise CloudError(f"{which} cloud: {err}") from None
        if dropped:
            self.nonfinite_dropped += dropped
            self._warnings.append(f"{which} cloud: {dropped} NaN/Inf points "
                                  f"dropped")
        if not cloud.frame_id:
            self.unnamed_frames += 1
            cloud.frame_id = UNNAMED[which]
            self._warnings.append(f"{which} cloud has an empty "
                                  f"header.frame_id (named {cloud.frame_id})")
        return cloud

    def _rejected(self, stamp: int, result) -> Outcome:
        """Report a registration the verdict failed: diagnostics, no pose."""
        self.failed += 1
        reason = "registration failed the verdict: " + "; ".join(
            result.reasons)
        out = self._failure(stamp, reason, messages.estimate_values(result))
        out.result = result
        out.reasons = tuple(result.reasons)
        return out

    def _failure(self, stamp: int, reason: str,
                 values: Optional[Dict[str, str]] = None) -> Outcome:
        values = dict(values or {}, error=reason, source_stamp_ns=str(stamp))
        values.update(self.counters())
        msg = messages.diagnostic_array(self.types, stamp, DIAGNOSTIC_NAME,
                                        messages.ERROR, reason, values,
                                        self.node_name)
        return Outcome(stamp, {"diagnostics": msg}, error=reason,
                       level=messages.ERROR, reasons=(reason,))

    def counters(self) -> Dict[str, str]:
        """Return the pairing and processing counters for diagnostics."""
        return {"pairs_registered": str(self.processed),
                "pairs_failed": str(self.failed),
                "clouds_received": str(sum(self.received)),
                "clouds_unpaired_dropped": str(sum(self.pairer.dropped)),
                "clouds_dropped_for_memory": str(
                    self.pairer.dropped_for_memory),
                "clouds_out_of_order": str(self.out_of_order),
                "clouds_without_frame_id": str(self.unnamed_frames),
                "points_dropped_nonfinite": str(self.nonfinite_dropped),
                "pairs_dropped_by_worker": str(self.worker_dropped),
                "odometry_resets": str(0 if self.sequence is None
                                       else self.sequence.resets)}

    def reset(self) -> None:
        """Forget queued clouds; sequential mode starts again (counted)."""
        self.pairer.reset()
        if self.sequence is not None:
            self.sequence.reset()
        if self.map_session is not None:
            self.map_session.reset()
