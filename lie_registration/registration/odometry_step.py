"""
One frame of the odometry: its pose, its step, its verdict (odometry.py).

``OdometryStep`` also answers what the node's diagnostics and the bag's
CSV read of a registration result (``estimate``, ``num_inliers``,
``inlier_ratio``, ``outer_iterations``, ``converged``, ``stop_reason``,
``timing``, ``derived``), so that sequential mode reports through the
same code as pair mode.
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.scan_to_map import MapRegistration


@dataclass
class OdometryStep:
    """One frame of the odometry (see the module docstring for frames)."""

    pose: SimilarityEstimate            # odom <- base, accumulated cov
    motion: SimilarityEstimate          # previous <- current: the step
    status: str                         # "ok" | "suspect" | "failed"
    reasons: List[str]
    stamp_ns: Optional[int]             # the instant the pose refers to
    index: int                          # frames since the (re)start
    registration: Optional[MapRegistration] = None
    timing: Dict[str, float] = field(default_factory=dict)
    deskewed: bool = False
    reset: bool = False                 # the odometry restarted here

    @property
    def ok(self) -> bool:
        """Whether the verdict is "ok"."""
        return self.status == "ok"

    @property
    def covariance(self) -> np.ndarray:
        """Return the pose's covariance: 6x6 of (w, t), 7x7 with s."""
        n = 7 if self.pose.model == "similarity" else 6
        return self.pose.covariance[:n, :n]

    # -- read as a registration result (module doc) ------------------------
    @property
    def estimate(self) -> SimilarityEstimate:
        """Return the frame's registration estimate, else the pose."""
        return self.registration.estimate if self.registration else self.pose

    @property
    def num_inliers(self) -> int:
        """Return the number of scan-to-map pairs."""
        return self.registration.num_pairs if self.registration else 0

    @property
    def inlier_ratio(self) -> float:
        """Return the fraction of the scan that the map covers."""
        if self.registration is None:
            return 0.0
        return float(self.registration.evidence.get("overlap_source", 0.0))

    @property
    def outer_iterations(self) -> int:
        """Return the associate-and-estimate iterations."""
        return self.registration.iterations if self.registration else 0

    @property
    def converged(self) -> bool:
        """Return whether the registration converged; True without one."""
        return self.registration.converged if self.registration else True

    @property
    def stop_reason(self) -> str:
        """Return why the frame ended as it did."""
        return "; ".join(self.reasons) or "registered"

    @property
    def derived(self) -> Dict[str, float]:
        """Return settings derived from the clouds (reported elsewhere)."""
        return {}
