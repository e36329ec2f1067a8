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
* sequential mode: one stream; each cloud (source) is registered to the
  last cloud processed (target), starting from the previous motion
  stretched to the time gap (constant velocity, as KISS-ICP does) with
  KISS-ICP's adaptive threshold carried along; clouds older than the last
  one are dropped and counted; the outputs are the accumulated pose ``odom_frame <- sensor``
  at the current stamp, with its covariance propagated through the
  compositions (and the scale accumulated, for sensors that drift in
  scale).

``add(index, msg)`` returns jobs; ``process(job)`` returns an ``Outcome``:
the result or the error, and the output messages of the given
MessageTypes (rclpy or rosbags).  Its ``level`` and ``reasons`` are what
the pair's diagnostics say (OK, WARN with the reasons, ERROR: nothing
else published); ``messages["tf"]``, when present, is the transform to
broadcast on /tf (pair mode: target <- source when ``node.publish_tf``;
sequential mode: ``odom_frame <- base_frame`` when
``node.publish_odom_tf``).

Sequential mode also gives ``messages["odom"]`` (nav_msgs/Odometry of
``base_frame``, the cloud's frame when empty, through the extrinsic
``node.sensor_to_base``: ``odom <- base = E S E^-1``, so the odom frame is
the base's pose at the first cloud) and, with
``node.publish_extrinsic_tf``, ``static_tf`` (base <- sensor) once the
sensor frame is known.

Rough input is counted, not silent (``counters()``): NaN/Inf points
dropped, clouds with an empty ``frame_id`` (their frame is named
``unnamed_source`` / ``unnamed_target`` / ``unnamed_sensor`` and the pair
is WARN: tf has no empty frame), clouds evicted unpaired, by the
approximate-time rules or by the byte bound ``node.queue_megabytes``.
"""

import time
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

from lie_registration.estimation import so3
from lie_registration.clouds.cloud import Cloud, CloudError
from lie_registration.registration import defaults
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.registration.pipeline import register, RegistrationError
from lie_registration.rosmsg.pointcloud2 import from_pointcloud2
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg import messages
from lie_registration.rosmsg.map_session import map_session_for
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
    result: Any = None                  # RegistrationResult on success
    error: Optional[str] = None
    relative: Optional[SimilarityEstimate] = None   # sequential: S_prev_cur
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
                 "registration_node"):
        """Set up the pairing for ``config.node.mode``."""
        config.validate()
        self.config = config
        self.types = types
        self.node_name = node_name
        n = config.node
        self.pairer = ApproximateTimePairer(
            2, n.queue_size, n.slop, max_bytes=int(n.queue_megabytes * 1e6),
            size_of=message_bytes)
        self.front_end = None           # sequential: KISS-ICP state
        self.odometry: Optional[SimilarityEstimate] = None
        self.motion = SimilarityEstimate()
        self._previous: Optional[Tuple[int, Cloud]] = None
        self._last_dt = 0
        self.processed = 0
        self.failed = 0
        self.out_of_order = 0
        # Settings derived from the clouds (registration/defaults.py): the
        # node logs them when they first appear or change by over 10 %.
        self.derived_changed: Optional[Dict[str, float]] = None
        self._last_derived: Optional[Dict[str, float]] = None
        self._derived_for: Optional[NodeConfig] = None
        self._derived_config: Optional[NodeConfig] = None
        self.received = [0, 0]
        self.last_stamp: list = [None, None]
        self.nonfinite_dropped = 0
        self.unnamed_frames = 0
        self.worker_dropped = 0         # the node's worker queue
        self.static_tf = None           # sequential: base <- sensor, once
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

        Returns None when a sequential job only starts the chain (the
        first cloud) or is older than the last one (dropped and counted).
        Never raises for bad data: a malformed cloud or a failed
        registration comes back as ``Outcome.error`` with an ERROR
        diagnostic, and the session goes on with the next job.
        """
        received = time.perf_counter() if received is None else received
        with single_blas_thread():      # see estimation/threads.py
            return self._process(job, received)

    def _process(self, job, received) -> Optional[Outcome]:
        self._warnings = []
        if len(job) == 1:
            return self._process_sequential(job[0], received)
        source_msg, target_msg = job
        stamp = stamp_to_ns(source_msg.header.stamp)
        try:
            source = self._cloud(source_msg, "source")
            target = self._cloud(target_msg, "target")
            result = register(source, target, self.config)
        except (CloudError, RegistrationError, ValueError) as err:
            self.failed += 1
            return self._failure(stamp, str(err))
        if result.status == "failed":
            return self._rejected(stamp, result)
        return self._outcome(stamp, result, result.estimate, target.frame_id,
                             source, target, received)

    def _process_sequential(self, msg, received) -> Optional[Outcome]:
        stamp = stamp_to_ns(msg.header.stamp)
        if self._previous is not None and stamp < self._previous[0]:
            self.out_of_order += 1
            return None
        try:
            cloud = self._cloud(msg, "sensor")
        except CloudError as err:
            self.failed += 1
            return self._failure(stamp, str(err))
        if self._previous is None:
            self._previous = (stamp, cloud)
            if self.map_session is not None:    # the map's first node
                self.map_session.first(cloud, stamp, self.extrinsic())
            if self.config.node.publish_extrinsic_tf:
                self.static_tf = messages.transform_stamped(
                    self.types, self.extrinsic(), stamp,
                    self._base_frame(cloud), cloud.frame_id)
            return None
        from lie_registration.registration.correspondence import KissFrontEnd

        config = self._sequence_config(cloud)
        if self.front_end is None:
            self.front_end = KissFrontEnd(config)
        prev_stamp, target = self._previous
        guess = scaled_motion(self.motion, (stamp - prev_stamp)
                              / self._last_dt if self._last_dt else 1.0)
        try:
            result = register(cloud, target, config, initial=guess,
                              front_end=self.front_end)
        except (RegistrationError, ValueError) as err:
            self.failed += 1
            return self._failure(stamp, str(err))
        if result.status == "failed":
            # Not chained: the next cloud registers to the last good one.
            return self._rejected(stamp, result)
        est = result.estimate
        self.front_end.update(guess, est)
        self.motion = est
        self._last_dt = stamp - prev_stamp
        self._previous = (stamp, cloud)
        self.odometry = est if self.odometry is None else self.odometry @ est
        n = self.config.node
        out = self._outcome(stamp, result, self.odometry, n.odom_frame, cloud,
                            target, received)
        out.relative = est
        e = self.extrinsic()
        base = self._base_frame(cloud)
        pose = e @ self.odometry @ e.inverse()
        out.messages["odom"] = messages.odometry(
            self.types, pose, stamp, n.odom_frame, base,
            step=e @ est @ e.inverse(), dt_s=(stamp - prev_stamp) * 1e-9)
        out.messages.pop("tf", None)
        if n.publish_odom_tf:
            out.messages["tf"] = messages.transform_stamped(
                self.types, pose, stamp, n.odom_frame, base)
        if self.map_session is not None:
            out.messages.update(self.map_session.step(
                cloud, self.odometry, est, result.status, stamp, e,
                n.odom_frame, base))
        return out

    def _sequence_config(self, cloud: Cloud) -> NodeConfig:
        """
        Return the configuration of a sequence, lengths derived once.

        The voxel left at auto and KISS-ICP's lengths are derived from the
        first cloud registered (one sensor, one voxel for the whole
        odometry, and one KISS-ICP map voxel for the adaptive threshold it
        keeps), again after a reset or a parameter change.
        """
        if self._derived_for is not self.config:
            self._derived_config, chosen = defaults.derive(self.config,
                                                           cloud)
            self._derived_for = self.config
            self.derived_changed = chosen or None
        return self._derived_config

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

    def extrinsic(self) -> SimilarityEstimate:
        """Return node.sensor_to_base as the rigid motion base <- sensor."""
        v = self.config.node.sensor_to_base
        return SimilarityEstimate(rotation=so3.from_quaternion(v[3:]),
                                  translation=list(v[:3]), model="rigid")

    def _base_frame(self, cloud: Cloud) -> str:
        return self.config.node.base_frame or cloud.frame_id

    def _outcome(self, stamp, result, published, parent, source, target,
                 received) -> Outcome:
        """Build the output messages of a successful registration."""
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
        if cfg.node.publish_tf:
            out.messages["tf"] = out.messages["transform"]
        if cfg.node.publish_aligned:
            aligned = source.transformed(result.estimate,
                                         frame_id=target.frame_id)
            out.messages["aligned"] = to_pointcloud2(
                aligned, t.PointCloud2, typestore=t.typestore)
        values = messages.estimate_values(result)
        values["source_stamp_ns"] = str(stamp)
        values["latency_ms"] = f"{1e3 * (time.perf_counter() - received):.1f}"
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

        t0 = time.perf_counter()
        kernels.warm_up()
        cloud_kernels.warm_up()
        src, tgt, _ = simulate.lidar_pair(0, beams=8, azimuth_steps=180,
                                          outlier_fraction=0.0)
        try:
            register(src, tgt, self.config)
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
                "pairs_dropped_by_worker": str(self.worker_dropped)}

    def reset(self) -> None:
        """Forget queued clouds and sequential state (e.g. a time jump)."""
        self.pairer.reset()
        self.front_end = None
        self.odometry = None
        self.motion = SimilarityEstimate()
        self._previous = None
        self._last_dt = 0
        self._derived_for = None
        if self.map_session is not None:
            self.map_session.reset()


def scaled_motion(motion: SimilarityEstimate,
                  factor: float) -> SimilarityEstimate:
    """
    Return the constant-velocity prediction of a motion over factor x time.

    ``exp(factor log R)``, ``factor t``, ``s^factor``: the previous motion
    stretched to the new time gap (a busy worker may skip clouds).
    """
    if factor == 1.0:
        return motion
    return SimilarityEstimate(
        rotation=so3.exp(factor * so3.log(motion.rotation)),
        translation=factor * motion.translation,
        scale=float(motion.scale ** factor))
