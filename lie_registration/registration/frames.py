"""
Registration in local frames: clouds far from their origin (ECEF, UTM).

Coordinates of 6e6 m leave float64 about 1e-9 m of resolution, but
everything that moves a cloud about its origin (a rotation step of the
outer loop, Anderson's chart, the finite differences of uncertainty.py)
then moves it by kilometres per microradian.  So the pipeline registers
``r - c`` to ``r' - c'`` (c, c' the clouds' centroids, once the range
filter and the covariance models have used the sensor frames) and maps the
result back: with ``r'_l = s R r_l + t_l``,

    t = t_l - s R c + c',

and the covariance of (w, t, s) through the Jacobian of that map (the left
rotation perturbation moves t by ``s [R c]x w``, the scale by ``-R c``).
"""

from dataclasses import dataclass

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.kernels import bounds, means
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import (pull_back_hessian,
                                                  SimilarityEstimate)

# Shift when the clouds lie farther from their origins than this many times
# their own extent (a scan near its sensor stays as it is).
FAR = 100.0


@dataclass
class LocalFrame:
    """Offsets of the source and target frames (m): r_local = r - offset."""

    source: np.ndarray
    target: np.ndarray

    @classmethod
    def for_clouds(cls, source: Cloud, target: Cloud) -> "LocalFrame":
        """Centroid offsets when the clouds are far from their origins."""
        offsets = []
        for cloud in (source, target):
            lo, hi = bounds(cloud.points)
            centre = means(cloud.points)
            span = float(np.linalg.norm(hi - lo))
            far = np.linalg.norm(centre) > FAR * max(span, 1e-12)
            offsets.append(centre if far else np.zeros(3))
        return cls(*offsets)

    @property
    def identity(self) -> bool:
        """Whether both offsets are zero (nothing to do)."""
        return not (np.any(self.source) or np.any(self.target))

    def cloud(self, cloud: Cloud, which: str) -> Cloud:
        """Return the cloud in its local frame (covariances unchanged)."""
        offset = self.source if which == "source" else self.target
        if not np.any(offset):
            return cloud
        return Cloud.trusted(cloud.points - offset, cloud.covariances,
                             frame_id=cloud.frame_id, stamp=cloud.stamp,
                             covariance_kind=cloud.covariance_kind,
                             attributes=cloud.attributes)

    def _jacobian(self, rotation, scale) -> np.ndarray:
        """d(w, t, s) / d(w, t_l, s): the map of covariances to the frames."""
        rc = rotation @ self.source
        g = np.eye(7)
        g[3:6, :3] = scale * so3.hat(rc)
        g[3:6, 6] = -rc
        return g

    def to_local(self, est: SimilarityEstimate) -> SimilarityEstimate:
        """Map an estimate between the original frames to the local ones."""
        if self.identity:
            return est
        t = est.translation + est.scale * est.rotation @ self.source \
            - self.target
        return SimilarityEstimate(rotation=est.rotation, translation=t,
                                  scale=est.scale, model=est.model)

    def from_local(self, est: SimilarityEstimate) -> SimilarityEstimate:
        """Map an estimate (and its covariance, Hessian) back in place."""
        if self.identity:
            return est
        g = self._jacobian(est.rotation, est.scale)
        est.translation = est.translation - est.scale * est.rotation @ \
            self.source + self.target
        est.covariance = g @ est.covariance @ g.T
        if est.covariance_absolute is not None:
            est.covariance_absolute = g @ est.covariance_absolute @ g.T
        est.hessian = pull_back_hessian(est.hessian, g)
        return est

    def covariance(self, est: SimilarityEstimate,
                   cov: np.ndarray) -> np.ndarray:
        """Map a (7, 7) covariance at the (local) estimate back."""
        if self.identity:
            return cov
        g = self._jacobian(est.rotation, est.scale)
        return g @ cov @ g.T
