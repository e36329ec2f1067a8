"""
Graduated non-convexity with a truncated cost in the Mahalanobis metric.

Truncated least squares (TLS) over correspondences::

    min  sum_a min(r_a^2, c^2),   r_a^2 = e_a^T W_a e_a,
    e_a = r'_a - s R r_a - t,     W_a = (s^2 R V_a R^T + V'_a)^-1

(N&K Eq. (9) with each term capped), so an outlier is a pair whose
residual is large *in its own covariance's metric*: along the long axis of
an elongated covariance a pair may be far off and still count, across it
not.  GNC (Yang, Antonante, Tzoumas and Carlone 2020) minimises the
surrogate ``rho_mu``, which is convex for small mu and tends to TLS as mu
grows, by alternating a weighted ML estimate (estimate_similarity with
``V / w``: the weights scale W) and the closed-form weight update::

    w = 1                                 if r^2 <= mu / (mu + 1) c^2
    w = c / r sqrt(mu (mu + 1)) - mu      between
    w = 0                                 if r^2 >= (mu + 1) / mu c^2

with ``mu_0 = c^2 / (2 max r^2 - c^2)`` and ``mu <- 1.4 mu``, until the
weights are binary.  ``tls_refine`` then alternates "inliers = r^2 <= c^2"
and ML on the inliers, which lowers the TLS cost at every step, over all
correspondences.
"""

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.similarity import estimate_similarity
from lie_registration.estimation.sym3 import Covs, mahalanobis2, Points

GNC_FACTOR = 1.4          # mu <- 1.4 mu (the GNC paper's choice)
_MIN_WEIGHT = 1e-6        # a weight below this drops the pair from the LS


@dataclass
class Residuals:
    """The data and metric of a TLS problem (covariances never None)."""

    source: Points
    target: Points
    source_cov: Covs
    target_cov: Covs
    model: str
    c2: float

    def squared(self, est: SimilarityEstimate,
                idx: Optional[np.ndarray] = None) -> np.ndarray:
        """Return ``r_a^2 = e_a^T W_a e_a`` under ``est`` (all or ``idx``)."""
        if idx is None:
            src, tgt = self.source, self.target
            vs, vt = self.source_cov, self.target_cov
        else:
            src, tgt = self.source[idx], self.target[idx]
            vs, vt = self.source_cov[idx], self.target_cov[idx]
        e = tgt - est.apply(src)
        return mahalanobis2(e, est.apply_covariances(vs) + vt)

    def fit(self, idx: np.ndarray, start: SimilarityEstimate,
            weights: Optional[np.ndarray] = None, iterations: int = 100,
            statistics: bool = False, absolute: bool = False
            ) -> SimilarityEstimate:
        """Return the (weighted) ML estimate on the pairs ``idx``."""
        vs, vt = self.source_cov[idx], self.target_cov[idx]
        if weights is not None:
            inv = (1.0 / weights)[:, None, None]
            vs, vt = vs * inv, vt * inv
        return estimate_similarity(
            self.source[idx], self.target[idx], vs, vt, model=self.model,
            initial=start, max_iterations=iterations, validate=False,
            statistics=statistics, absolute_covariance=absolute)


def tls_weights(r2: np.ndarray, mu: float, c2: float) -> np.ndarray:
    """Return the GNC-TLS weights for squared residuals at this mu."""
    w = np.sqrt(c2 * mu * (mu + 1.0) / np.maximum(r2, 1e-300)) - mu
    w = np.where(r2 <= mu / (mu + 1.0) * c2, 1.0, w)
    w = np.where(r2 >= (mu + 1.0) / mu * c2, 0.0, w)
    return np.clip(w, 0.0, 1.0)


def gnc_tls(res: Residuals, idx: np.ndarray, start: SimilarityEstimate,
            max_iterations: int = 100, inner_iterations: int = 5,
            ) -> Tuple[SimilarityEstimate, np.ndarray]:
    """
    Run GNC-TLS on the pairs ``idx`` from ``start``.

    Returns (estimate, bool mask over ``idx`` of the pairs with weight 1 at
    the end).  Each weighted ML solve is warm-started at
    the previous estimate and limited to ``inner_iterations`` LM steps.
    """
    est = start
    r2 = res.squared(est, idx)
    c2 = res.c2
    big = float(r2.max()) if len(r2) else 0.0
    if 2.0 * big <= c2:           # every pair already inside: nothing to do
        return est, r2 <= c2
    mu = c2 / (2.0 * big - c2)
    w = tls_weights(r2, mu, c2)
    for _ in range(max_iterations):
        use = w > _MIN_WEIGHT
        if use.sum() < 3:
            break
        est = res.fit(idx[use], est, w[use], inner_iterations)
        r2 = res.squared(est, idx)
        mu *= GNC_FACTOR
        w_new = tls_weights(r2, mu, c2)
        binary = float(np.sum(w_new * (1.0 - w_new)))
        w = w_new
        if binary < 1e-6 and np.array_equal(w > 0.5, r2 <= c2):
            break
    return est, r2 <= c2


def tls_refine(res: Residuals, start: SimilarityEstimate,
               inliers: np.ndarray, max_rounds: int = 10,
               ) -> Tuple[SimilarityEstimate, np.ndarray]:
    """
    Alternate "inliers = r^2 <= c^2 over all pairs" and ML on the inliers.

    ``inliers`` (bool (N,)) is where ``start`` was fitted.  Every round
    lowers the TLS cost; stops when the inlier set repeats.  Returns
    (estimate, inliers).
    """
    est = start
    seen = {inliers.tobytes()}
    for _ in range(max_rounds):
        new = res.squared(est) <= res.c2
        if new.sum() < 3 or np.array_equal(new, inliers):
            break
        inliers = new
        est = res.fit(np.flatnonzero(inliers), est)
        key = inliers.tobytes()
        if key in seen:
            break
        seen.add(key)
    return est, inliers
