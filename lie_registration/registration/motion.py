"""
Motions between and within frames: constant velocity on SE(3), Sim(3).

A motion ``M = X_prev^-1 X_cur`` over ``dt`` seconds is read as a constant
body velocity, the twist ``(w, v)`` with ``R = exp(w)`` and ``t = V(w) v``
(V the left Jacobian of SO(3)); ``over(M, tau, dt)`` is the motion in
``tau`` seconds at that velocity, ``exp((tau / dt) (w, v))``, so that
``over(M, dt, dt) == M`` and ``over(M, 0, dt)`` is the identity.  The
scale of a similarity grows as ``s^(tau / dt)``.

``scaled_motion`` is the cheaper decoupled form the prediction uses
(rotation and translation scaled apart): the same motion for factor 1,
and for factors near 1 the same to first order.
"""

from typing import Optional

import numpy as np

from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate

# Below this rotation (rad) the Taylor branch of V is used.
SMALL_ANGLE = 1e-6


def left_jacobian(w: np.ndarray) -> np.ndarray:
    """Return V(w) = sum_k [w]x^k / (k + 1)!, the left Jacobian of SO(3)."""
    theta = float(np.linalg.norm(w))
    k = so3.hat(w)
    if theta < SMALL_ANGLE:
        return np.eye(3) + 0.5 * k + k @ k / 6.0
    return (np.eye(3) + (1.0 - np.cos(theta)) / theta ** 2 * k
            + (theta - np.sin(theta)) / theta ** 3 * k @ k)


def twist(motion: SimilarityEstimate):
    """Return (w, v) of a motion's rigid part: R = exp(w), t = V(w) v."""
    w = so3.log(motion.rotation)
    return w, np.linalg.solve(left_jacobian(w), motion.translation)


def over(motion: SimilarityEstimate, tau: float,
         dt: float) -> SimilarityEstimate:
    """Return the motion in ``tau`` s at the velocity of ``motion`` over dt."""
    a = float(tau) / float(dt)
    w, v = twist(motion)
    return SimilarityEstimate(rotation=so3.exp(a * w),
                              translation=left_jacobian(a * w) @ (a * v),
                              scale=float(motion.scale ** a),
                              model=motion.model)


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
        scale=float(motion.scale ** factor), model=motion.model)


def bare(est: SimilarityEstimate, model: Optional[str] = None
         ) -> SimilarityEstimate:
    """Return the motion of ``est`` alone (rotation re-orthogonalized)."""
    return SimilarityEstimate(rotation=so3.project(est.rotation),
                              translation=np.array(est.translation, float),
                              scale=float(est.scale),
                              model=model or est.model)


def as_estimate(value, name: str) -> Optional[SimilarityEstimate]:
    """Return a SimilarityEstimate from one or a 4x4 matrix (None stays)."""
    if value is None or isinstance(value, SimilarityEstimate):
        return value
    try:
        return SimilarityEstimate.from_matrix(value, model="rigid")
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None
