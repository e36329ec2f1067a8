"""
Our poses and covariances to GTSAM's Pose3 / Similarity3 and back.

Ours (estimation/so3.py, estimation/similarity.py): a similarity
``x -> s R x + t`` with the covariance of ``(w, t, s)`` under the left
rotation perturbation and additive translation and scale::

    R' = exp([w]x) R,   t' = t + dt,   s' = s + ds

GTSAM's charts are right (body-frame) perturbations, ``X' = X Exp(xi)``:

* Pose3, ``xi = (omega, v)``: ``R' = R Exp(omega)``, ``t' = t + R v`` to
  first order (``V(omega) v = v + O(|omega| |v|)``);
* Similarity3, ``xi = (omega, u, lambda)``.  GTSAM's Similarity3 acts as
  ``x -> s (R x + t_g)`` (its ``translation()`` is ``t_g = t / s``) and
  ``X Exp(xi)`` gives ``R' = R Exp(omega)``, ``t_g' = t_g + R u`` (with
  ``t_g'`` taken at the old scale: ``t' = t + s R u``) and
  ``s' = s exp(lambda)``.

Since ``R Exp(omega) = exp([R omega]x) R``, the first-order map from GTSAM's
tangent to ours at X is the block diagonal Jacobian::

    Pose3:        (w, t)    = diag(R, R)         (omega, v)
    Similarity3:  (w, t, s) = diag(R, s R, s)    (omega, u, lambda)

(``jacobian``).  A covariance moves as ``C_ours = J C_gtsam J^T``
(``covariance_from_gtsam``) and back with ``J^-1`` (``covariance_to_gtsam``).
The same J serves a BetweenFactor's measurement Z, whose error
``Log(Z^-1 X_i^-1 X_j)`` is the right perturbation of Z: a registration's
covariance at its estimate Z becomes the factor's noise model.
test/mapping/test_tangent.py checks J against central differences of the
exact maps and the conversion against a Monte Carlo.
"""

from typing import Optional

import numpy as np

from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.errors import LieRegistrationError

MODELS = ("rigid", "similarity")


class GraphInputError(LieRegistrationError, ValueError):
    """A pose, covariance or edge of a pose graph is unusable."""


def dof(model: str) -> int:
    """Return the tangent size: 6 (rigid, Pose3) or 7 (Sim(3))."""
    if model not in MODELS:
        raise GraphInputError(f"model must be one of {MODELS}, got "
                              f"{model!r}")
    return 6 if model == "rigid" else 7


def to_gtsam(est: SimilarityEstimate, model: str):
    """Return a gtsam.Pose3 (rigid) or gtsam.Similarity3 of an estimate."""
    import gtsam
    rot = gtsam.Rot3(np.asarray(est.rotation, dtype=float))
    t = np.asarray(est.translation, dtype=float)
    if dof(model) == 6:
        return gtsam.Pose3(rot, t)
    s = float(est.scale)
    return gtsam.Similarity3(rot, t / s, s)


def from_gtsam(value, covariance: Optional[np.ndarray] = None
               ) -> SimilarityEstimate:
    """
    Return a SimilarityEstimate of a gtsam.Pose3 or gtsam.Similarity3.

    ``covariance``: GTSAM's marginal in the value's tangent; it is mapped
    into ours (7x7 of (w, t, s), zero scale row for a Pose3).
    """
    import gtsam
    if isinstance(value, gtsam.Similarity3):
        s = float(value.scale())
        est = SimilarityEstimate(rotation=value.rotation().matrix(),
                                 translation=s * np.asarray(
                                     value.translation(), dtype=float),
                                 scale=s, model="similarity")
    else:
        est = SimilarityEstimate(rotation=value.rotation().matrix(),
                                 translation=np.asarray(value.translation(),
                                                        dtype=float),
                                 model="rigid")
    if covariance is not None:
        est.covariance = covariance_from_gtsam(est, covariance)
    return est


def jacobian(est: SimilarityEstimate, model: str) -> np.ndarray:
    """Return d(ours)/d(GTSAM's tangent) at ``est`` (module docstring)."""
    n = dof(model)
    r = np.asarray(est.rotation, dtype=float)
    j = np.zeros((n, n))
    j[:3, :3] = r
    if n == 6:
        j[3:, 3:] = r
    else:
        s = float(est.scale)
        j[3:6, 3:6] = s * r
        j[6, 6] = s
    return j


def covariance_to_gtsam(est: SimilarityEstimate,
                        covariance: Optional[np.ndarray] = None,
                        model: str = "rigid") -> np.ndarray:
    """
    Return the covariance of ``est`` in GTSAM's tangent at ``est``.

    ``covariance`` (default ``est.covariance``): 7x7 of (w, t, s); for a
    rigid model its leading 6x6 is used.
    """
    n = dof(model)
    c = np.asarray(est.covariance if covariance is None else covariance,
                   dtype=float)
    if c.shape not in ((7, 7), (n, n)):
        raise GraphInputError(f"covariance must be 7x7 (or {n}x{n}), got "
                              f"{c.shape}")
    c = c[:n, :n]
    if not np.all(np.isfinite(c)):
        raise GraphInputError("covariance has non-finite values")
    ji = np.linalg.inv(jacobian(est, model))
    return symmetric(ji @ c @ ji.T)


def covariance_from_gtsam(est: SimilarityEstimate,
                          covariance: np.ndarray) -> np.ndarray:
    """Return GTSAM's 6x6 / 7x7 tangent covariance at ``est`` as our 7x7."""
    c = np.asarray(covariance, dtype=float)
    n = c.shape[0]
    j = jacobian(est, "rigid" if n == 6 else "similarity")
    out = np.zeros((7, 7))
    out[:n, :n] = symmetric(j @ c @ j.T)
    return out


def symmetric(c: np.ndarray) -> np.ndarray:
    """Return ``(C + C^T) / 2``."""
    return 0.5 * (c + c.T)
