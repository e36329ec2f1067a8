"""
The registration node's behaviour without ROS: pairing, registration, outputs.

``RegistrationSession`` is what ros/registration_node.py runs inside its
callbacks and worker, and what bag.py runs over a recorded bag, so that
the same bag through the node and through ``lie-registration bag`` gives
the same numbers:

* pair mode: source and target clouds are paired by header stamp with the
  approximate-time rules of ros/sync.py (queue_size, slop); each pair is
  registered source -> target; outputs have the target frame as parent,
  the source frame as child and the source stamp.
* sequential mode: one stream; each cloud (source) is registered to the
  previous one (target), starting from the previous motion (constant
  velocity, as KISS-ICP does) with KISS-ICP's adaptive threshold carried
  along; the outputs are the accumulated pose ``odom_frame <- sensor``
  at the current stamp, with its covariance propagated through the
  compositions (and the scale accumulated, for sensors that drift in
  scale).

``process(pair)`` returns an ``Outcome``: the result or the error, and the
output messages of the given MessageTypes (rclpy or rosbags).
"""

import time
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

from lie_registration.cloud import Cloud, CloudError
from lie_registration.config import RegistrationConfig
from lie_registration.pipeline import register, RegistrationError
from lie_registration.pointcloud2 import from_pointcloud2, to_pointcloud2
from lie_registration.ros import messages
from lie_registration.ros.sync import (ApproximateTimePairer,
                                       SequentialPairer, stamp_to_ns)
from lie_registration.similarity import SimilarityEstimate

DIAGNOSTIC_NAME = "registration_node: registration"


@dataclass
class Outcome:
    """What one pair produced: messages to publish, or why it failed."""

    stamp_ns: int
    messages: Dict[str, Any] = field(default_factory=dict)
    result: Any = None                  # RegistrationResult on success
    error: Optional[str] = None
    relative: Optional[SimilarityEstimate] = None   # sequential: S_prev_cur

    @property
    def ok(self) -> bool:
        """Whether the pair produced an estimate."""
        return self.error is None


class RegistrationSession:
    """Pair clouds and register them as the node does (see module doc)."""

    def __init__(self, config: RegistrationConfig,
                 types: messages.MessageTypes, node_name: str =
                 "registration_node"):
        """Set up the pairing for ``config.node.mode``."""
        config.validate()
        self.config = config
        self.types = types
        self.node_name = node_name
        n = config.node
        self.pairer = (ApproximateTimePairer(2, n.queue_size, n.slop)
                       if n.mode == "pair" else SequentialPairer())
        self.front_end = None           # sequential: KISS-ICP state
        self.odometry: Optional[SimilarityEstimate] = None
        self.motion = SimilarityEstimate()
        self.processed = 0
        self.failed = 0

    # -- pairing ---------------------------------------------------------
    def add(self, index: int, msg) -> Optional[Tuple[Any, Any]]:
        """
        Add a cloud message; return a (source, target) pair when complete.

        Pair mode: index 0 is the source topic, 1 the target topic.
        Sequential mode: index is ignored; the pair is (current,
        previous).  Raises ValueError for a message without a usable
        stamp.
        """
        stamp = stamp_to_ns(msg.header.stamp)
        if self.config.node.mode == "pair":
            return self.pairer.add(index, stamp, msg)
        got = self.pairer.add(stamp, msg)
        return None if got is None else (got[1], got[0])

    # -- registration ------------------------------------------------------
    def process(self, pair: Tuple[Any, Any],
                received: Optional[float] = None) -> Outcome:
        """
        Register one (source msg, target msg) pair and build the outputs.

        Never raises for bad data: a malformed cloud or a failed
        registration comes back as ``Outcome.error`` with an ERROR
        diagnostic, and the session goes on with the next pair.
        """
        source_msg, target_msg = pair
        stamp = stamp_to_ns(source_msg.header.stamp)
        received = time.perf_counter() if received is None else received
        cfg = self.config
        try:
            source = self._cloud(source_msg, "source")
            target = self._cloud(target_msg, "target")
            sequential = cfg.node.mode == "sequential"
            if sequential and self.front_end is None:
                from lie_registration.correspondence import KissFrontEnd
                self.front_end = KissFrontEnd(cfg)
            result = register(source, target, cfg,
                              initial=self.motion if sequential else None,
                              front_end=self.front_end)
        except (CloudError, RegistrationError, ValueError) as err:
            self.failed += 1
            return self._failure(stamp, str(err))
        self.processed += 1
        out = Outcome(stamp, result=result)
        est = result.estimate
        if cfg.node.mode == "sequential":
            self.front_end.update(self.motion, est)
            self.motion = est
            out.relative = est
            self.odometry = est if self.odometry is None \
                else self.odometry @ est
            est, parent = self.odometry, cfg.node.odom_frame
        else:
            parent = target.frame_id
        child = source.frame_id
        t = self.types
        out.messages["transform"] = messages.transform_stamped(
            t, est, stamp, parent, child)
        out.messages["pose"] = messages.pose_with_covariance(
            t, est, stamp, parent)
        out.messages["scale"] = messages.scale_stamped(t, est, stamp, parent)
        if cfg.node.publish_aligned:
            aligned = source.transformed(result.estimate,
                                         frame_id=target.frame_id)
            out.messages["aligned"] = to_pointcloud2(
                aligned, t.PointCloud2, typestore=t.typestore)
        values = messages.estimate_values(result)
        values["source_stamp_ns"] = str(stamp)
        values["latency_ms"] = f"{1e3 * (time.perf_counter() - received):.1f}"
        values.update(self.counters())
        level = messages.OK if result.converged and not est.degenerate \
            else messages.WARN
        text = "registered" if level == messages.OK else (
            "registered, not converged" if not result.converged
            else f"registered, degenerate: {est.degeneracy}")
        out.messages["diagnostics"] = messages.diagnostic_array(
            t, stamp, DIAGNOSTIC_NAME, level, text, values, self.node_name)
        return out

    def _cloud(self, msg, which: str) -> Cloud:
        try:
            return from_pointcloud2(msg,
                                    covariance_kind=self.config.covariance.kind)
        except CloudError as err:
            raise CloudError(f"{which} cloud: {err}") from None

    def _failure(self, stamp: int, reason: str) -> Outcome:
        values = {"error": reason, "source_stamp_ns": str(stamp)}
        values.update(self.counters())
        msg = messages.diagnostic_array(self.types, stamp, DIAGNOSTIC_NAME,
                                        messages.ERROR, reason, values,
                                        self.node_name)
        return Outcome(stamp, {"diagnostics": msg}, error=reason)

    def counters(self) -> Dict[str, str]:
        """Return the pairing and processing counters for diagnostics."""
        dropped = self.pairer.dropped
        if isinstance(dropped, tuple):
            dropped = sum(dropped)
        return {"pairs_registered": str(self.processed),
                "pairs_failed": str(self.failed),
                "clouds_unpaired_dropped": str(dropped)}

    def reset(self) -> None:
        """Forget queued clouds and sequential state (e.g. a time jump)."""
        self.pairer.reset()
        self.front_end = None
        self.odometry = None
        self.motion = SimilarityEstimate()
