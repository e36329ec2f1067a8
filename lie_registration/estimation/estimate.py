"""
The result type: a similarity ``r' = s R r + t`` with its uncertainty.

``SimilarityEstimate`` is what every estimator returns and what the
pipeline, the ROS outputs and the JSON results carry: R, t, s, J, the 7x7
covariance of ``(w, t, s)`` (conventions in estimation/similarity.py), the
Gauss-Newton Hessian and how the solver ended.  It composes (``a @ b``),
inverts with its covariance propagated, maps points and covariances, and
round-trips through dicts (the field names of docs/architecture.md) and
4x4 matrices.
``as_initial`` turns the accepted forms of a starting guess into (R, t, s).
"""

from dataclasses import dataclass, field
from typing import Optional, Tuple, Union

import numpy as np

from lie_registration.estimation import so3
from lie_registration.estimation.checks import (check_transform,
                                                EstimationInputError)
from lie_registration.estimation.sym3 import Covs, Mat3, Points, Vec3


@dataclass
class SimilarityEstimate:
    """
    A similarity ``r' = s R r + t`` with its uncertainty (S_target_source).

    ``covariance`` is the 7x7 covariance of ``(w, t, s)``, where ``w`` is the
    left rotation error (``R_true = exp([w]x) R``), in the conventions at the
    top of this module.
    """

    rotation: Mat3 = field(default_factory=lambda: np.eye(3))
    translation: Vec3 = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    cost: float = 0.0
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((7, 7)))
    noise_level: float = 0.0
    iterations: int = 0
    converged: bool = True
    stop_reason: str = ""
    model: str = "similarity"
    num_points: int = 0
    hessian: np.ndarray = field(default_factory=lambda: np.zeros((7, 7)))
    degenerate: bool = False
    degeneracy: str = ""
    covariance_absolute: Optional[np.ndarray] = None
    inliers: Optional[np.ndarray] = None    # (N,) bool: robust estimates

    def matrix(self) -> np.ndarray:
        """Return the 4x4 homogeneous matrix [[s R, t], [0, 1]]."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points: Points) -> Points:
        """Map (N, 3) source points into the target frame: s R r + t."""
        points = np.asarray(points, dtype=float)
        return self.scale * points @ self.rotation.T + self.translation

    def apply_covariances(self, covs: Covs) -> Covs:
        """Propagate (N, 3, 3) point covariances: s^2 R V R^T."""
        covs = np.asarray(covs, dtype=float)
        k = (self.scale ** 2) * np.kron(self.rotation, self.rotation)
        # vec(R V R^T) = (R kron R) vec(V): one (N, 9) x (9, 9) product.
        return (covs.reshape(-1, 9) @ k.T).reshape(covs.shape)

    @property
    def standard_deviations(self) -> np.ndarray:
        """Return the 7 standard deviations of (w, t, s): sqrt(diag cov)."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    def axis_angle(self) -> Tuple[Vec3, float]:
        """Return (unit axis, angle in rad) of the rotation."""
        return so3.axis_angle(self.rotation)

    def inverse(self) -> "SimilarityEstimate":
        """
        Return S^-1 (r = R^T (r' - t) / s) with its covariance propagated.

        J is invariant under swapping source and target, so the inverse of an
        ML estimate is the ML estimate of the swapped problem.
        """
        r, t, s = self.rotation, self.translation, self.scale
        rt = r.T
        # Jacobian of (w, t, s) of the inverse w.r.t. those of self (left
        # perturbations): w' = -R^T w, t' = -R^T (t_d - [t]x w)/s + R^T t
        # ds/s^2, s' = -ds/s^2.
        g = np.zeros((7, 7))
        g[:3, :3] = -rt
        g[3:6, :3] = -rt @ so3.hat(t) / s
        g[3:6, 3:6] = -rt / s
        g[3:6, 6] = rt @ t / s ** 2
        g[6, 6] = -1.0 / s ** 2
        out = _replace(self, rotation=rt, translation=-rt @ t / s,
                       scale=1.0 / s, covariance=g @ self.covariance @ g.T,
                       hessian=pull_back_hessian(self.hessian, g))
        if self.covariance_absolute is not None:
            out.covariance_absolute = g @ self.covariance_absolute @ g.T
        return out

    def compose(self, other: "SimilarityEstimate") -> "SimilarityEstimate":
        """
        Return self o other (apply other first), covariances propagated.

        The two estimates are taken as independent (as consecutive scan
        pairs are); the result keeps self's diagnostics.
        """
        r1, t1, s1 = self.rotation, self.translation, self.scale
        r2, t2, s2 = other.rotation, other.translation, other.scale
        a = r1 @ t2
        g1 = np.eye(7)
        g1[3:6, :3] = -s1 * so3.hat(a)
        g1[3:6, 6] = a
        g1[6, 6] = s2
        g2 = np.zeros((7, 7))
        g2[:3, :3] = r1
        g2[3:6, 3:6] = s1 * r1
        g2[6, 6] = s1
        cov = g1 @ self.covariance @ g1.T + g2 @ other.covariance @ g2.T
        return _replace(self, rotation=r1 @ r2, translation=s1 * a + t1,
                        scale=s1 * s2, covariance=cov,
                        hessian=np.zeros((7, 7)), covariance_absolute=None)

    def __matmul__(self, other: "SimilarityEstimate") -> "SimilarityEstimate":
        """Compose: ``(a @ b).apply(x) == a.apply(b.apply(x))``."""
        return self.compose(other)

    @classmethod
    def from_matrix(cls, m, model: str = "similarity") -> "SimilarityEstimate":
        """
        Build an estimate from a 4x4 matrix [[s R, t], [0, 1]].

        The scale is ``det(A)^(1/3)`` of the upper-left block A, and R is the
        rotation nearest to A / s (the matrix may carry rounding).
        """
        try:
            m = np.asarray(m, dtype=float)
        except (TypeError, ValueError):
            raise EstimationInputError(
                f"a transform must be a finite 4x4 matrix, got "
                f"{type(m).__name__} {m!r:.60}") from None
        if m.shape != (4, 4):
            raise EstimationInputError(
                f"a transform must be a finite 4x4 matrix, got shape "
                f"{m.shape}")
        if not np.all(np.isfinite(m)):
            raise EstimationInputError(
                f"a transform must be a finite 4x4 matrix, got "
                f"{int(np.size(m) - np.isfinite(m).sum())} NaN/Inf entries")
        a = m[:3, :3]
        det = np.linalg.det(a)
        if det <= 0:
            raise EstimationInputError(
                f"the 3x3 block of the transform has determinant {det:.6g}: "
                "not a rotation times a positive scale")
        s = float(np.cbrt(det))
        r = so3.project(a / s)
        if not np.allclose(r * s, a, atol=1e-6 * s):
            raise EstimationInputError(
                "the 3x3 block of the transform is not s R (a scaled "
                "rotation)")
        return cls(rotation=r, translation=m[:3, 3].copy(), scale=s,
                   model=model)

    def to_dict(self) -> dict:
        """Return a JSON-ready dict with the documented field names."""
        d = {
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "scale": float(self.scale),
            "cost": float(self.cost),
            "covariance": self.covariance.tolist(),
            "noise_level": float(self.noise_level),
            "iterations": int(self.iterations),
            "converged": bool(self.converged),
            "stop_reason": self.stop_reason,
            "model": self.model,
            "num_points": int(self.num_points),
            "degenerate": bool(self.degenerate),
            "degeneracy": self.degeneracy,
            "matrix": self.matrix().tolist(),
        }
        if self.covariance_absolute is not None:
            d["covariance_absolute"] = self.covariance_absolute.tolist()
        if self.inliers is not None:
            # Indices (compact) and the number of pairs they index into.
            d["inliers"] = np.flatnonzero(self.inliers).tolist()
            d["num_correspondences"] = int(len(self.inliers))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SimilarityEstimate":
        """Inverse of to_dict (also accepts a dict with only ``matrix``)."""
        if "rotation" not in d and "matrix" in d:
            return cls.from_matrix(d["matrix"])
        try:
            est = cls(rotation=np.asarray(d["rotation"], dtype=float),
                      translation=np.asarray(d["translation"], dtype=float),
                      scale=float(d.get("scale", 1.0)))
        except KeyError as err:
            raise EstimationInputError(
                f"a transform needs 'rotation' and 'translation' (or "
                f"'matrix'); missing {err}") from None
        if "covariance" in d:
            est.covariance = np.asarray(d["covariance"], dtype=float)
        if "inliers" in d and "num_correspondences" in d:
            mask = np.zeros(int(d["num_correspondences"]), bool)
            mask[np.asarray(d["inliers"], dtype=int)] = True
            est.inliers = mask
        check_transform(est.rotation, est.translation, est.scale)
        return est


def _replace(est: SimilarityEstimate, **kw) -> SimilarityEstimate:
    values = dict(est.__dict__)
    values.update(kw)
    return SimilarityEstimate(**values)


def pull_back_hessian(h: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Hessian in new parameters theta' = g theta: g^-T H g^-1."""
    gi = np.linalg.inv(g)
    return gi.T @ h @ gi


InitialGuess = Union[None, SimilarityEstimate, np.ndarray,
                     Tuple[Mat3, Vec3, float]]


def as_initial(initial: InitialGuess) -> Optional[Tuple[Mat3, Vec3, float]]:
    if initial is None:
        return None
    if isinstance(initial, SimilarityEstimate):
        r, t, s = initial.rotation, initial.translation, initial.scale
    elif isinstance(initial, tuple) and len(initial) == 3:
        r, t, s = initial
        r = np.asarray(r, dtype=float)
        t = np.asarray(t, dtype=float)
        s = float(s)
    else:
        e = SimilarityEstimate.from_matrix(initial)
        r, t, s = e.rotation, e.translation, e.scale
    check_transform(r, t, s)
    return so3.project(r), np.array(t, dtype=float), float(s)
