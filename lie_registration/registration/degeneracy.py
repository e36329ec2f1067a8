"""
Degenerate frames: directions the scan does not constrain, and what fills them.

In a tunnel or a corridor every surface runs along the road, so no point
pair resists a slide along it: the registration's covariance is many times
wider along that direction than along the others, and its estimate there
is noise (or the start, where the Hessian has no information at all).

``weak_directions`` finds them: the covariance of (w, t, s) is compared in
a metric where every parameter is a displacement in metres (rotation
times the scan's RMS range, scale times that range), and an eigen-direction
whose standard deviation exceeds WEAK_RATIO times the median one is weak.

``fuse`` then combines, along the weak directions only, the registration
with a prediction that carries its own covariance (the constant-velocity
guess with CONSTANT_VELOCITY's spread, or an external prior such as an IMU
or wheel odometry with the covariance its source gives), as the product of
the two Gaussians restricted to that subspace:

    f = C (C + Q)^-1 d,    C_f = (C^-1 + Q^-1)^-1

with C, Q the two covariances and d the prediction's offset from the
estimate, all in the weak subspace; the other directions keep the
registration as it is.  Along a direction the scan does not see at all
this is the prediction; where the scan sees a little, both are weighed.
"""

from dataclasses import dataclass
from typing import List

import numpy as np

from lie_registration.estimation import so3
from lie_registration.estimation.checks import MODELS
from lie_registration.estimation.estimate import SimilarityEstimate

# A direction is weak when its standard deviation exceeds this many times
# the median of the others (the street scans of the benchmarks: below 4).
WEAK_RATIO = 10.0
# Spread of the constant-velocity prediction per frame at 10 Hz (a car's
# change of speed and yaw rate within 0.1 s): m, rad.
CONSTANT_VELOCITY = (0.05, np.radians(0.5))
REFERENCE_DT = 0.1
NAMES = ("rotation", "translation", "scale")


@dataclass
class Weak:
    """The weak directions of a registration's covariance."""

    vectors: np.ndarray     # (7, k) unit eigenvectors in the metre metric
    sd: np.ndarray          # (k,) their standard deviations (m)
    median_sd: float        # of the remaining directions (m)
    metric: np.ndarray      # (7,) the scaling of (w, t, s) to metres

    def __len__(self) -> int:
        """Return the number of weak directions."""
        return self.vectors.shape[1]


def metric(radius: float) -> np.ndarray:
    """Return the scaling of (w, t, s) to metres at ``radius``."""
    return np.array([radius] * 3 + [1.0] * 3 + [radius])


def weak_directions(covariance: np.ndarray, radius: float,
                    model: str) -> Weak:
    """Return the weak eigen-directions of a (7, 7) covariance (module doc)."""
    idx = np.asarray(MODELS[model])
    d = metric(radius)
    scaled = covariance * d[:, None] * d[None, :]
    values, vectors = np.linalg.eigh(scaled[np.ix_(idx, idx)])
    sd = np.sqrt(np.maximum(values, 0.0))
    median = float(np.median(sd))
    weak = sd > WEAK_RATIO * max(median, np.finfo(float).tiny)
    full = np.zeros((7, int(weak.sum())))
    full[idx] = vectors[:, weak]
    rest = sd[~weak]
    return Weak(full, sd[weak], float(np.median(rest)) if len(rest)
                else median, d)


def constant_velocity_covariance(dt: float) -> np.ndarray:
    """Return the (7, 7) covariance of the constant-velocity prediction."""
    sd_t, sd_r = CONSTANT_VELOCITY
    factor = max(dt / REFERENCE_DT, 1e-3)
    cov = np.zeros((7, 7))
    cov[:3, :3] = np.eye(3) * (sd_r * factor) ** 2
    cov[3:6, 3:6] = np.eye(3) * (sd_t * factor) ** 2
    cov[6, 6] = 1e-6 * factor ** 2
    return cov


def offset(estimate: SimilarityEstimate,
           other: SimilarityEstimate) -> np.ndarray:
    """Return (w, t, s) of ``other`` relative to ``estimate`` (left)."""
    return np.concatenate([so3.log(other.rotation @ estimate.rotation.T),
                           other.translation - estimate.translation,
                           [other.scale - estimate.scale]])


def fuse(estimate: SimilarityEstimate, prediction: SimilarityEstimate,
         prediction_cov: np.ndarray, weak: Weak) -> SimilarityEstimate:
    """
    Return the estimate fused with the prediction along the weak directions.

    ``prediction_cov`` is the prediction's (7, 7) covariance, relative to
    the same past as the estimate's; the result's covariance is the
    fused one along the weak directions and the estimate's elsewhere.
    """
    if not len(weak):
        return estimate
    d = weak.metric
    u = weak.vectors
    c = np.diag(weak.sd ** 2)
    q = u.T @ (prediction_cov * d[:, None] * d[None, :]) @ u
    delta = u.T @ (offset(estimate, prediction) * d)
    gain = c @ np.linalg.inv(c + q)
    move = (u @ (gain @ delta)) / d
    fused_c = c - gain @ c
    scaled = estimate.covariance * d[:, None] * d[None, :]
    scaled = scaled + u @ (fused_c - c) @ u.T
    out = SimilarityEstimate(
        rotation=so3.exp(move[:3]) @ estimate.rotation,
        translation=estimate.translation + move[3:6],
        scale=estimate.scale + move[6],
        covariance=0.5 * (scaled + scaled.T) / d[:, None] / d[None, :],
        cost=estimate.cost, noise_level=estimate.noise_level,
        iterations=estimate.iterations, converged=estimate.converged,
        stop_reason=estimate.stop_reason, model=estimate.model,
        num_points=estimate.num_points, hessian=estimate.hessian,
        degenerate=True, degeneracy="weak directions fused with the "
        "prediction")
    return out


def describe(weak: Weak, rotation: np.ndarray, frame: str,
             source: str) -> List[str]:
    """Return one reason per weak direction, named in the sensor frame."""
    out = []
    for k in range(len(weak)):
        v = weak.vectors[:, k]
        parts = [np.sum(v[:3] ** 2), np.sum(v[3:6] ** 2), v[6] ** 2]
        kind = int(np.argmax(parts))
        if kind == 2:
            where = "the scale"
        else:
            axis = rotation.T @ v[3 * kind:3 * kind + 3]
            axis = axis / np.linalg.norm(axis)
            where = (f"{NAMES[kind]} {'about' if kind == 0 else 'along'} "
                     f"({axis[0]:+.2f}, {axis[1]:+.2f}, {axis[2]:+.2f}) of "
                     f"{frame or 'the sensor frame'}")
        out.append(f"degenerate geometry: {where} is barely constrained "
                   f"(standard deviation {weak.sd[k]:.3g} m against "
                   f"{weak.median_sd:.3g} m for the other directions): "
                   f"the {source} is kept along it")
    return out
