"""
The odometry edges of a sequence: each cloud registered to the previous.

``ScanToScan(config).register_frame(cloud)`` returns a step with
``pose`` (first cloud <- this cloud), ``motion`` (previous <- this, the
registration with its covariance: the odometry edge) and ``status`` /
``reasons``, the interface of registration's scan-to-map ``Odometry``,
which takes its place where it is available (mapper.make_odometry).  The
registration starts from the previous motion (constant velocity, times
the frames since the last good one) with
KISS-ICP's adaptive threshold carried along, as the node's sequential mode
does (a failed registration is tried once more with the threshold at its
start); lengths left at auto in the configuration are derived once, from the
first cloud, so the whole sequence shares one voxel.  A "failed" frame
leaves the chain as it was: the next cloud is registered to the last good
one, and its motion spans the gap.
"""

from dataclasses import dataclass, field
from typing import List, Optional

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import defaults
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.errors import RegistrationError
from lie_registration.registration.motion import scaled_motion


@dataclass
class ScanStep:
    """One frame: its pose, the motion from the last good frame, verdict."""

    pose: SimilarityEstimate            # first <- this (accumulated cov)
    motion: SimilarityEstimate          # previous <- this (edge cov)
    status: str
    reasons: List[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the verdict is "ok"."""
        return self.status == "ok"


class ScanToScan:
    """Consecutive registrations of a sequence (module docstring)."""

    def __init__(self, config: Optional[RegistrationConfig] = None):
        """Keep the configuration; nothing is derived before a cloud."""
        self.config = config or RegistrationConfig()
        self.config.validate()
        self._cfg: Optional[RegistrationConfig] = None
        self._front = None
        self._last: Optional[Cloud] = None
        self._last_good = 0
        self._pose = SimilarityEstimate(model=self.model)
        self._motion = SimilarityEstimate(model=self.model)
        self.index = 0

    @property
    def model(self) -> str:
        """Return the estimation model of the edges."""
        return self.config.estimation.model

    def derived_config(self, cloud: Cloud) -> RegistrationConfig:
        """Return the configuration with lengths derived from ``cloud``."""
        if self._cfg is None:
            self._cfg, _ = defaults.derive(self.config, cloud)
        return self._cfg

    def register_frame(self, cloud: Cloud) -> ScanStep:
        """Register the next cloud to the last good one; return the step."""
        from lie_registration.registration.correspondence import \
            KissFrontEnd
        from lie_registration.registration.pipeline import register
        self.index += 1
        if self._last is None:
            self._last, self._last_good = cloud, self.index
            return ScanStep(self._pose, SimilarityEstimate(model=self.model),
                            "ok")
        cfg = self.derived_config(self._last)
        if self._front is None:
            self._front = KissFrontEnd(cfg)
        # Constant velocity across the frames since the last good one.
        gap = self.index - self._last_good
        guess = scaled_motion(self._motion, gap)
        try:
            result = register(cloud, self._last, cfg, initial=guess,
                              front_end=self._front)
            if result.status == "failed":
                # Once more with KISS-ICP's threshold back at its start:
                # a turn after a straight is beyond the learnt threshold.
                self._front = KissFrontEnd(cfg)
                result = register(cloud, self._last, cfg, initial=guess,
                                  front_end=self._front)
        except (RegistrationError, ValueError) as err:
            return ScanStep(self._pose, SimilarityEstimate(model=self.model),
                            "failed", [str(err)])
        if result.status == "failed":
            return ScanStep(self._pose, result.estimate, "failed",
                            list(result.reasons))
        motion = result.estimate
        self._front.update(guess, motion)
        self._pose = self._pose @ motion
        self._motion = scaled_motion(motion, 1.0 / gap)
        self._last, self._last_good = cloud, self.index
        return ScanStep(self._pose, motion, result.status,
                        list(result.reasons))
