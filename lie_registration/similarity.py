"""
Maximum-likelihood similarity between point sets with per-point covariances.

Conventions (stated once for the package; the other modules point here)
-----------------------------------------------------------------------
* Model: ``r'_a = s R r_a + t`` maps *source* points ``r_a`` into the
  *target* frame (``S_target_source``); N&K Eq. (2).
* Noise: independent Gaussian, ``V[r_a] = sigma^2 V0[r_a]`` and
  ``V[r'_a] = sigma^2 V0[r'_a]``.  The covariances given to the estimator are
  *normalized* (known up to the common factor sigma^2); missing ones are the
  identity (homogeneous isotropic noise).
* Cost, N&K Eqs. (8)-(9)::

      J(R, t, s) = 1/2 sum_a (e_a, W_a e_a),   e_a = r'_a - s R r_a - t,
      W_a = (s^2 R V0[r_a] R^T + V0[r'_a])^-1

* Updates: ``R <- exp([w]x) R`` (left perturbation, see so3.py),
  ``t <- t + dt``, ``s <- s + ds`` (additive scale), N&K Eq. (33).
* Parameter order of gradients, Hessians and covariances:
  ``theta = (w1, w2, w3, t1, t2, t3, s)``.  Every covariance is 7x7; a
  parameter the model holds fixed (rigid: s = 1; rotation: t = 0, s = 1)
  has zero rows and columns.
* Noise level ``sigma_hat^2 = 2 J / (3N - p)`` (p = 3, 6, 7 free
  parameters) and ``covariance = sigma_hat^2 H^-1`` with H the Gauss-Newton
  Hessian of J at the solution.  When the caller states that the input
  covariances are absolute (m^2), ``covariance_absolute = H^-1`` too.
"""

from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple, Union

import numpy as np

from lie_registration import so3

Mat3 = np.ndarray     # (3, 3)
Vec3 = np.ndarray     # (3,)
Points = np.ndarray   # (N, 3)
Covs = np.ndarray     # (N, 3, 3)

MODELS: Dict[str, Tuple[int, ...]] = {
    "rotation": (0, 1, 2),
    "rigid": (0, 1, 2, 3, 4, 5),
    "similarity": (0, 1, 2, 3, 4, 5, 6),
}

# Rows of a row-major 3x3 matrix kept for a symmetric one: xx xy xz yy yz zz.
_SYM6 = np.array([0, 1, 2, 4, 5, 8])
# From the 6 unique entries back to the 9 of the full matrix.
_FULL9 = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])


class EstimationInputError(ValueError):
    """Input to the estimator is malformed; the message names what is wrong."""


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
                       hessian=_pull_back_hessian(self.hessian, g))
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
        m = np.asarray(m, dtype=float)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise EstimationInputError(
                f"a transform must be a finite 4x4 matrix, got shape "
                f"{m.shape}")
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
        """Return a JSON-ready dict with the DESIGN.md field names."""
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
        _check_transform(est.rotation, est.translation, est.scale)
        return est


def _replace(est: SimilarityEstimate, **kw) -> SimilarityEstimate:
    values = dict(est.__dict__)
    values.update(kw)
    return SimilarityEstimate(**values)


def _pull_back_hessian(h: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Hessian in new parameters theta' = g theta: g^-T H g^-1."""
    gi = np.linalg.inv(g)
    return gi.T @ h @ gi


# ---------------------------------------------------------------------------
# Input validation
# ---------------------------------------------------------------------------

def _as_points(x, name: str) -> Points:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as err:
        raise EstimationInputError(f"{name} is not numeric: {err}") from None
    if a.ndim != 2 or a.shape[1] != 3:
        raise EstimationInputError(
            f"{name} must have shape (N, 3), got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        row = int(np.argwhere(bad)[0, 0])
        raise EstimationInputError(
            f"{name} has {int(bad.sum())} non-finite values (first in row "
            f"{row}: {a[row].tolist()})")
    return a


def _as_covariances(v, n: int, name: str) -> Optional[Covs]:
    """
    Validate (N,3,3) or (3,3) covariances: finite, symmetric, PSD.

    None (the identity) stays None, so that the isotropic case takes the
    constant-weight path of _Problem.
    """
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as err:
        raise EstimationInputError(f"{name} is not numeric: {err}") from None
    if a.shape == (3, 3):
        a = np.broadcast_to(a, (n, 3, 3))
    if a.shape != (n, 3, 3):
        raise EstimationInputError(
            f"{name} must have shape ({n}, 3, 3) or (3, 3), got {a.shape}")
    check_covariances(a, name, error=EstimationInputError)
    return a


def check_covariances(a: Covs, name: str, error=ValueError,
                      rtol: float = 1e-9, psd_rtol: float = 1e-6) -> None:
    """
    Raise ``error`` unless every a[i] is finite, symmetric and PSD.

    Vectorized (in blocks that stay in cache): symmetry to ``rtol`` of the
    diagonal's size, and positive semi-definiteness by the principal minors,
    each allowed to be negative by ``psd_rtol`` times the matching power of
    the trace, which is float32 rounding of a singular (plane- or
    line-shaped) covariance.  The offending index and its eigenvalues go in
    the message.
    """
    a = np.asarray(a)
    n = a.shape[0]
    flat = a.reshape(n, 9)
    for start in range(0, n, _CHECK_BLOCK):
        bad, what = _check_block(flat[start:start + _CHECK_BLOCK], rtol,
                                 psd_rtol)
        if bad is None:
            continue
        i = start + bad
        if what == "finite":
            raise error(f"{name}[{i}] has non-finite entries: "
                        f"{a[i].tolist()}")
        if what == "symmetric":
            asym = np.abs(a[i] - a[i].T).max()
            raise error(f"{name}[{i}] is not symmetric (|V - V^T| = "
                        f"{asym:.3g}): {a[i].tolist()}")
        eig = np.linalg.eigvalsh(a[i])
        raise error(f"{name}[{i}] is not positive semi-definite "
                    f"(eigenvalues {eig.tolist()})")


_CHECK_BLOCK = 8192


def _check_block(flat: np.ndarray, rtol: float, psd_rtol: float):
    """Return (index, what failed) of the first bad row, or (None, "")."""
    # Component-major copy: row-wise reductions over (N, 9) are slow.
    comp = np.ascontiguousarray(flat.T)
    finite = np.isfinite(comp).all(axis=0)
    if not finite.all():
        return int(np.argmin(finite)), "finite"
    xx, xy, xz, yx, yy, yz, zx, zy, zz = comp
    scale = np.abs(xx) + np.abs(yy) + np.abs(zz) + np.finfo(float).tiny
    asym = np.maximum(np.maximum(np.abs(xy - yx), np.abs(xz - zx)),
                      np.abs(yz - zy))
    bad = asym > rtol * scale
    if bad.any():
        return int(np.argmax(bad)), "symmetric"
    tr = np.maximum(xx + yy + zz, 0.0)
    tol = psd_rtol * tr
    tol2 = tol * tr
    det = (xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz)
           + xz * (xy * yz - yy * xz))
    ok = ((xx >= -tol) & (yy >= -tol) & (zz >= -tol)
          & (xx * yy - xy * xy >= -tol2) & (xx * zz - xz * xz >= -tol2)
          & (yy * zz - yz * yz >= -tol2) & (det >= -tol2 * tr))
    if not ok.all():
        return int(np.argmin(ok)), "psd"
    return None, ""


def _check_model(model: str) -> Tuple[int, ...]:
    if model not in MODELS:
        raise EstimationInputError(
            f"model must be one of {sorted(MODELS)}, got {model!r}")
    return MODELS[model]


def _check_transform(r, t, s) -> None:
    r = np.asarray(r, dtype=float)
    t = np.asarray(t, dtype=float)
    if r.shape != (3, 3) or t.shape != (3,):
        raise EstimationInputError(
            f"a transform needs a 3x3 rotation and a 3-vector translation, "
            f"got {r.shape} and {t.shape}")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))
            and np.isfinite(s)):
        raise EstimationInputError("the transform has non-finite values")
    if not s > 0:
        raise EstimationInputError(f"the scale must be positive, got {s}")
    if (not np.allclose(r.T @ r, np.eye(3), atol=1e-6)
            or np.linalg.det(r) < 0):
        raise EstimationInputError("the rotation is not orthonormal with "
                                   "determinant +1")


InitialGuess = Union[None, SimilarityEstimate, np.ndarray,
                     Tuple[Mat3, Vec3, float]]


def _as_initial(initial: InitialGuess) -> Optional[Tuple[Mat3, Vec3, float]]:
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
    _check_transform(r, t, s)
    return so3.project(r), np.array(t, dtype=float), float(s)


# ---------------------------------------------------------------------------
# The normalized problem: centred, scaled, component-major arrays
# ---------------------------------------------------------------------------

def _centroid(points: Points) -> Vec3:
    """
    Mean of (N, 3) points by pairwise summation over contiguous rows.

    As accurate as ``mean(axis=0)`` (identical below 8 points, which keeps
    the GPS example's digits) and 10x faster on large clouds.
    """
    return np.ascontiguousarray(points.T).sum(axis=1) / points.shape[0]


def _kron6(r: Mat3) -> np.ndarray:
    """(6, 9) map vec(V) -> the 6 unique entries of vec(R V R^T)."""
    return np.kron(r, r)[_SYM6]


def _inv_sym(v6: np.ndarray):
    """
    Invert stacked symmetric 3x3 matrices given as (6, N) entries.

    Returns (W as (6, N), determinant (N,)), by cofactors.
    """
    a, b, c, d, e, f = v6
    ca = d * f - e * e
    cb = c * e - b * f
    cc = b * e - c * d
    det = a * ca + b * cb + c * cc
    inv_det = 1.0 / np.where(det > 0, det, 1.0)
    w = np.stack([ca, cb, cc, a * f - c * c, b * c - a * e, a * d - b * b])
    return w * inv_det, det


def mahalanobis2(residuals: Points, covs: Covs) -> np.ndarray:
    """
    Return ``e_a^T V_a^-1 e_a`` for (M, 3) residuals and (M, 3, 3) SPD V_a.

    Vectorized with the cofactor inverse; a singular V_a gives inf.
    """
    n = len(residuals)
    v6 = np.ascontiguousarray(np.asarray(covs).reshape(n, 9).T[_SYM6])
    w6, det = _inv_sym(v6)
    e = np.ascontiguousarray(np.asarray(residuals).T)
    d2 = np.einsum("ij,ij->j", e, _sym_matvec(w6, e))
    return np.where(det > 0, d2, np.inf)


def _sym_matvec(m6: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Stacked symmetric (6, N) times (3, N) vectors."""
    a, b, c, d, e, f = m6
    x0, x1, x2 = x
    return np.stack([a * x0 + b * x1 + c * x2,
                     b * x0 + d * x1 + e * x2,
                     c * x0 + e * x1 + f * x2])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (3, N) arrays (component-major)."""
    return np.stack([a[1] * b[2] - a[2] * b[1],
                     a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _jacobian_basis() -> np.ndarray:
    """
    Constant tensor T with H = S . T for S_{mnij} = sum q~m q~n W_ij.

    The Jacobian of e_a = r'_a - s R r_a - t w.r.t. (w, t, s), with the s
    of the rotation columns taken out, is linear in q~ = (R r_a, 1):
    ``de/dtheta = sum_m q~_m E_m``, ``E_k = [hat(e_k), 0, -e_k]`` (k < 3),
    ``E_3 = [0, -I, 0]``.  Then ``J^T W J = sum q~m q~n E_m^T W E_n``.
    """
    e = np.zeros((4, 3, 7))
    for k in range(3):
        unit = np.zeros(3)
        unit[k] = 1.0
        e[k, :, :3] = so3.hat(unit)
        e[k, k, 6] = -1.0
    e[3, :, 3:6] = -np.eye(3)
    t = np.einsum("mip,njq->mnijpq", e, e)
    return e, t.reshape(16, 3, 3, 49)


_E_BASIS, _T_BASIS = _jacobian_basis()
_T_BASIS6 = np.zeros((16, 6, 49))
for _i in range(3):
    for _j in range(3):
        _T_BASIS6[:, _FULL9[3 * _i + _j]] += _T_BASIS[:, _i, _j]
_T_BASIS6 = _T_BASIS6.reshape(96, 49)


def _gauss_newton_hessian(q: np.ndarray, w6: np.ndarray,
                          s: float) -> np.ndarray:
    """
    Gauss-Newton Hessian of J, N&K Eqs. (23)-(31), as one small gemm.

    ``H = sum_a J_a^T W_a J_a`` with ``J_a = [s [q_a]x, -I, -q_a]``,
    ``q_a = R r_a``.  Written as sums of ``q~_m q~_n W_ij`` over the points
    (one (16, N) x (N, 6) product) contracted with a constant tensor.
    (N&K Eq. (30) prints ``s sum W R r``; the derivative of Eq. (20) with
    respect to s is ``sum W R r``, which is what this computes.)
    """
    n = q.shape[1]
    qt = np.empty((4, n))
    qt[:3] = q
    qt[3] = 1.0
    if w6.shape[1] == 1:                    # one W for all points
        s_mat = (qt @ qt.T).reshape(16, 1) * w6[:, 0][None, :]
    else:
        q2 = (qt[:, None, :] * qt[None, :, :]).reshape(16, n)
        s_mat = q2 @ w6.T                   # (16, 6)
    h = (s_mat.reshape(96) @ _T_BASIS6).reshape(7, 7)
    d = np.array([s, s, s, 1.0, 1.0, 1.0, 1.0])
    return h * d[:, None] * d[None, :]


@dataclass
class _Evaluation:
    cost: float
    q: np.ndarray       # (3, N) R r_a
    e: np.ndarray       # (3, N) residuals e_a
    m6: np.ndarray      # (6, N) R V0[r_a] R^T
    w6: np.ndarray      # (6, N) W_a
    u: np.ndarray       # (3, N) W_a e_a


class _Problem:
    """
    The estimation problem in centred, scaled coordinates.

    ``r^ = (r - c) / L`` and ``r'^ = (r' - c') / L``; then
    ``r'^ = s R r^ + t^`` with ``t^ = (t + s R c - c') / L``.  J, R and s
    are unchanged; this keeps the GPS data (6,000 km from the origin) as
    well conditioned as data at the origin.  Covariances are held as
    component-major (9, N) / (6, N) arrays; when both are None (identity)
    they are single columns that broadcast over the points.
    """

    def __init__(self, src: Points, tgt: Points, vs: Optional[Covs],
                 vt: Optional[Covs], centre: bool):
        n = src.shape[0]
        if centre:
            self.c = _centroid(src)
            self.cp = _centroid(tgt)
        else:
            self.c = np.zeros(3)
            self.cp = np.zeros(3)
        a = src - self.c
        spread = float(np.sqrt(np.einsum("ij,ij->", a, a) / n))
        self.length = spread if spread > 0 else 1.0
        inv_l = 1.0 / self.length
        self.r = np.ascontiguousarray((a * inv_l).T)
        self.rp = np.ascontiguousarray(((tgt - self.cp) * inv_l).T)
        l2 = inv_l * inv_l
        eye9 = np.eye(3).reshape(9, 1)
        if vs is None and vt is None:
            self.v9 = eye9 * l2
            self.vp6 = eye9[_SYM6] * l2
        else:
            vs = np.broadcast_to(np.eye(3), (n, 3, 3)) if vs is None else vs
            vt = np.broadcast_to(np.eye(3), (n, 3, 3)) if vt is None else vt
            self.v9 = np.ascontiguousarray(vs.reshape(n, 9).T) * l2
            self.vp6 = vt.reshape(n, 9).T[_SYM6] * l2
        self.n = n

    def to_normalized(self, r: Mat3, t: Vec3, s: float) -> Vec3:
        return (t + s * r @ self.c - self.cp) / self.length

    def from_normalized(self, r: Mat3, tn: Vec3, s: float) -> Vec3:
        return self.length * tn - s * r @ self.c + self.cp

    def parameter_jacobian(self, r: Mat3, s: float) -> np.ndarray:
        """d(w, t, s) / d(w, t^, s) at (r, s): the covariance map back."""
        rc = r @ self.c
        g = np.eye(7)
        g[3:6, :3] = s * so3.hat(rc)
        g[3:6, 3:6] = self.length * np.eye(3)
        g[3:6, 6] = -rc
        return g

    def evaluate(self, r: Mat3, tn: Vec3, s: float) -> Optional[_Evaluation]:
        """J and its pieces at (R, t^, s); None where some W_a is singular."""
        q = r @ self.r
        e = self.rp - s * q - tn[:, None]
        m6 = _kron6(r) @ self.v9
        v6 = (s * s) * m6 + self.vp6          # Eq. (8), before inversion
        w6, det = _inv_sym(v6)
        tr = v6[0] + v6[3] + v6[5]
        if not np.all(det > 1e-15 * tr ** 3):
            return None
        u = _sym_matvec(w6, e)
        cost = 0.5 * float(np.einsum("ij,ij->", e, u))   # Eq. (9)
        return _Evaluation(cost, q, e, m6, w6, u)

    def best_translation(self, r: Mat3, s: float, tn: Vec3) -> Vec3:
        """
        Return the t^ minimising J at fixed (R, s); tn where W is singular.

        W does not depend on t, so ``t^ = (sum W)^-1 sum W (r'^ - s R r^)``
        exactly.  Starting LM there keeps a rotation error in the initial
        guess from turning into a large offset of data far from the origin.
        """
        v6 = (s * s) * (_kron6(r) @ self.v9) + self.vp6
        w6, det = _inv_sym(v6)
        if not np.all(det > 0):
            return tn
        d = self.rp - s * (r @ self.r)
        if w6.shape[1] == 1:
            return d.mean(axis=1)
        wsum = w6.sum(axis=1)[_FULL9].reshape(3, 3)
        return np.linalg.solve(wsum, _sym_matvec(w6, d).sum(axis=1))

    def singular_point(self, r: Mat3, s: float) -> int:
        """Index of the first point whose s^2 R V R^T + V' is singular."""
        v6 = (s * s) * (_kron6(r) @ self.v9) + self.vp6
        _, det = _inv_sym(v6)
        tr = v6[0] + v6[3] + v6[5]
        return int(np.argmin(det > 1e-15 * tr ** 3))

    @staticmethod
    def gradient(ev: _Evaluation, s: float) -> np.ndarray:
        """
        Exact gradient of J in (w, t^, s): Eqs. (19), (20), (21)+dW/ds.

        With ``u = W e`` and ``m = R V0[r] R^T u``:
        ``grad_w = s sum u x (R r + s m)``   (Eq. (19), W term included),
        ``grad_t = -sum u``                   (Eq. (20)),
        ``dJ/ds = -sum (R r, u) - s sum (u, m)``.  The second term of
        dJ/ds is ``1/2 e^T (dW/ds) e`` with ``dW/ds = -2 s W R V0 R^T W``;
        N&K Eq. (21) as printed omits it.
        """
        m = _sym_matvec(ev.m6, ev.u)
        g = np.empty(7)
        g[:3] = s * _cross(ev.u, ev.q + s * m).sum(axis=1)
        g[3:6] = -ev.u.sum(axis=1)
        g[6] = -np.einsum("ij,ij->", ev.q, ev.u) - s * np.einsum(
            "ij,ij->", ev.u, m)
        return g


# ---------------------------------------------------------------------------
# Closed form (Method 1) and the rotation of Appendix B
# ---------------------------------------------------------------------------

def svd_rotation(source: Points, target: Points) -> Mat3:
    """
    Least-squares rotation with ``target ~ R source`` (N&K Appendix B).

    ``N = sum r'_a r_a^T`` (Eq. (46)), ``N = U diag V^T`` (Eq. (47)),
    ``R = U diag(1, 1, det(U V^T)) V^T`` (Eq. (48)).
    """
    n_mat = np.asarray(target).T @ np.asarray(source)
    u, _, vt = np.linalg.svd(n_mat)
    d = np.linalg.det(u @ vt)
    return (u * np.array([1.0, 1.0, d])) @ vt


def _closed_form_params(src: Points, tgt: Points, model: str):
    if model == "rotation":
        return svd_rotation(src, tgt), np.zeros(3), 1.0
    c = _centroid(src)
    cp = _centroid(tgt)
    a = src - c
    b = tgt - cp
    s = 1.0
    if model == "similarity":
        den = float(np.sum(a * a))
        s = float(np.sqrt(np.sum(b * b) / den)) if den > 0 else 1.0
    r = svd_rotation(a, b / s)
    return r, cp - s * r @ c, s


def closed_form_similarity(source, target, with_scale: bool = True,
                           ) -> SimilarityEstimate:
    """
    Solve the paper's Method 1 (isotropic homogeneous noise; N&K Sec. 6).

    Centroids ``r_c, r'_c``; scale ``s = sqrt(sum |r'~|^2 / sum |r~|^2)``
    (the spread ratio); R from the SVD of Appendix B applied to ``r~`` and
    ``r'~ / s``; ``t = r'_c - s R r_c``.  With ``with_scale=False`` s = 1
    (Arun et al.).  Cost, noise level and covariance are those of the
    isotropic model (identity covariances) at this solution.
    """
    src = _as_points(source, "source")
    tgt = _as_points(target, "target")
    _check_pair(src, tgt)
    model = "similarity" if with_scale else "rigid"
    r, t, s = _closed_form_params(src, tgt, model)
    prob = _Problem(src, tgt, None, None, centre=True)
    return _finish(prob, model, r, prob.to_normalized(r, t, s), s, 0, True,
                   "closed form", absolute=False)


def decoupled_similarity(source, target, source_cov=None, target_cov=None,
                         ) -> SimilarityEstimate:
    """
    Solve the paper's Method 2: Method 1's centroids and scale, ML rotation.

    The deviations ``r~`` and ``r'~ / s`` get the normalized covariances
    ``V0[r]`` and ``V0[r'] / s^2`` and the rotation is estimated by maximum
    likelihood (model "rotation"), then ``t = r'_c - s R r_c`` (N&K Sec. 6).
    Cost and noise level are J of Eq. (9) at the result; the covariance is
    that of the rotation alone.
    """
    src = _as_points(source, "source")
    tgt = _as_points(target, "target")
    _check_pair(src, tgt)
    n = src.shape[0]
    vs = _as_covariances(source_cov, n, "source_cov")
    vt = _as_covariances(target_cov, n, "target_cov")
    r1, _, s = _closed_form_params(src, tgt, "similarity")
    c, cp = _centroid(src), _centroid(tgt)
    rot = estimate_similarity(
        src - c, (tgt - cp) / s, vs, None if vt is None else vt / s ** 2,
        model="rotation", initial=(r1, np.zeros(3), 1.0))
    r = rot.rotation
    prob = _Problem(src, tgt, vs, vt, centre=True)
    tn = prob.to_normalized(r, cp - s * r @ c, s)
    est = _finish(prob, "rotation", r, tn, s, rot.iterations, rot.converged,
                  rot.stop_reason, absolute=False)
    est.model = "similarity"
    return est


def _check_pair(src: Points, tgt: Points) -> None:
    if src.shape[0] != tgt.shape[0]:
        raise EstimationInputError(
            f"source and target must have the same number of points, got "
            f"{src.shape[0]} and {tgt.shape[0]}")
    if src.shape[0] < 3:
        raise EstimationInputError(
            f"at least 3 point pairs are needed, got {src.shape[0]}")
    for name, pts in (("source", src), ("target", tgt)):
        if np.all(pts == pts[0]):
            raise EstimationInputError(
                f"all {name} points coincide: rotation and scale are "
                "undefined")


# ---------------------------------------------------------------------------
# The ML estimator: Levenberg-Marquardt on the Lie algebra (N&K Sec. 5)
# ---------------------------------------------------------------------------

def estimate_similarity(source, target, source_cov=None, target_cov=None, *,
                        model: str = "similarity",
                        initial: InitialGuess = None,
                        max_iterations: int = 100,
                        ftol: float = 1e-12,
                        xtol: float = 1e-12,
                        absolute_covariance: bool = False,
                        validate: bool = True,
                        statistics: bool = True,
                        ) -> SimilarityEstimate:
    """
    Estimate the maximum-likelihood similarity ``target ~ s R source + t``.

    Levenberg-Marquardt on the Lie algebra (N&K Sec. 5) with the exact
    gradient of J, in centred and scaled coordinates.

    :param source: (N, 3) points r_a, N >= 3.
    :param target: (N, 3) corresponding points r'_a.
    :param source_cov: (N, 3, 3) or (3, 3) normalized covariances V0[r_a];
        None means the identity.
    :param target_cov: likewise V0[r'_a].
    :param model: "similarity" (R, t, s), "rigid" (s = 1) or "rotation"
        (t = 0, s = 1; Kanatani Sec. 10.6).
    :param initial: starting (R, t, s) as a SimilarityEstimate, a 4x4
        matrix or a tuple; None starts from the closed form (Method 1).
    :param max_iterations: limit on accepted LM steps.
    :param ftol: stop when ``|J~ - J| <= ftol * J`` (relative; Steps 6-7).
    :param xtol: stop when the step in normalized coordinates is below it.
    :param absolute_covariance: the covariances are absolute (m^2); then
        ``covariance_absolute = H^-1`` is reported too.
    :param validate: check the covariances (finite, symmetric, PSD); an
        inner loop that passes the same checked arrays again may skip it.
    :param statistics: compute H, the covariance and the degeneracy verdict
        at the solution; an inner loop that needs only (R, t, s), J and
        sigma_hat may skip it (covariance and hessian are then zero).
    :returns: SimilarityEstimate in the conventions at the top of this
        module.
    :raises EstimationInputError: malformed shapes, N < 3, NaN/Inf,
        covariances that are not symmetric PSD, or s^2 R V R^T + V'
        singular.
    """
    free = _check_model(model)
    src = _as_points(source, "source")
    tgt = _as_points(target, "target")
    _check_pair(src, tgt)
    n = src.shape[0]
    if validate:
        vs = _as_covariances(source_cov, n, "source_cov")
        vt = _as_covariances(target_cov, n, "target_cov")
    else:
        vs = None if source_cov is None else np.asarray(source_cov, float)
        vt = None if target_cov is None else np.asarray(target_cov, float)
    if not (isinstance(max_iterations, (int, np.integer))
            and max_iterations >= 0):
        raise EstimationInputError(
            f"max_iterations must be a non-negative integer, got "
            f"{max_iterations!r}")
    guess = _as_initial(initial)
    if guess is None:
        guess = _closed_form_params(src, tgt, model)
    r, t, s = guess
    if model != "similarity":
        s = 1.0
    if model == "rotation":
        t = np.zeros(3)
    prob = _Problem(src, tgt, vs, vt, centre=(model != "rotation"))
    tn = prob.to_normalized(r, t, s)
    if model != "rotation":
        tn = prob.best_translation(r, s, tn)
    return _levenberg_marquardt(prob, model, free, r, tn, s, max_iterations,
                                ftol, xtol, absolute_covariance, statistics)


def _levenberg_marquardt(prob: _Problem, model: str, free, r, tn, s,
                         max_iterations, ftol, xtol, absolute,
                         statistics=True):
    """N&K Sec. 5, Steps 1-7, with D[H] damping and C <- 10C / C/10."""
    idx = np.asarray(free)
    ev = prob.evaluate(r, tn, s)
    if ev is None:
        i = prob.singular_point(r, s)
        raise EstimationInputError(
            f"s^2 R V R^T + V' is singular at point {i}: source_cov[{i}] and "
            f"target_cov[{i}] leave a direction with no noise at all")
    # Costs below this are rounding noise (residuals ~1e-14 in normalized
    # units), so the relative test of Steps 6-7 cannot be met exactly.
    floor = 1e-28 * prob.n * float(np.mean(ev.w6[0] + ev.w6[3] + ev.w6[5]))
    c_damp = 1e-4                                   # Step 1
    iterations = 0
    converged = False
    reason = "iteration limit"
    while iterations < max_iterations:
        g = prob.gradient(ev, s)[idx]                # Step 2
        h = _gauss_newton_hessian(ev.q, ev.w6, s)[np.ix_(idx, idx)]
        dh = np.diag(np.diag(h))
        while True:
            delta = _solve(h + c_damp * dh, -g)          # Step 3, Eq. (32)
            step = np.zeros(7)
            step[idx] = delta
            r_new = so3.exp(step[:3]) @ r                # Step 4, Eq. (33)
            tn_new = tn + step[3:6]
            s_new = s + step[6]
            ev_new = (prob.evaluate(r_new, tn_new, s_new)
                      if s_new > 0 else None)             # Step 5
            same = (ev_new is not None and abs(ev_new.cost - ev.cost)
                    <= ftol * ev.cost + floor)
            if ev_new is not None and (ev_new.cost < ev.cost or same):
                break                                    # Step 6
            c_damp *= 10.0
            if c_damp > 1e20:
                ev_new = None
                break
        if ev_new is None:
            reason = "no decrease of J at any damping"
            converged = bool(np.linalg.norm(g) <= 1e-8 * (1 + ev.cost))
            break
        r, tn, s, ev = r_new, tn_new, s_new, ev_new      # Step 7
        iterations += 1
        if same:
            converged, reason = True, "relative change of J below ftol"
            break
        if np.linalg.norm(delta) <= xtol:
            converged, reason = True, "step below xtol"
            break
        c_damp /= 10.0
    if not statistics:
        sigma2 = 2.0 * ev.cost / (3 * prob.n - len(idx))
        return SimilarityEstimate(
            rotation=r, translation=prob.from_normalized(r, tn, s),
            scale=float(s), cost=ev.cost, noise_level=float(np.sqrt(sigma2)),
            iterations=iterations, converged=bool(converged),
            stop_reason=reason, model=model, num_points=prob.n)
    return _finish(prob, model, r, tn, s, iterations, converged, reason,
                   absolute, ev)


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(a, b, rcond=None)[0]


def _finish(prob: _Problem, model, r, tn, s, iterations, converged, reason,
            absolute, ev: Optional[_Evaluation] = None) -> SimilarityEstimate:
    """Map the solution back and attach J, sigma_hat, H, covariance."""
    if ev is None:
        ev = prob.evaluate(r, tn, s)
    idx = np.asarray(MODELS[model])
    p = len(idx)
    h_norm = _gauss_newton_hessian(ev.q, ev.w6, s)
    cov_norm, degenerate, why = _inverse_on(h_norm, idx, prob, r)
    dof = 3 * prob.n - p
    sigma2 = 2.0 * ev.cost / dof
    g = prob.parameter_jacobian(r, s)
    h_full = np.zeros((7, 7))
    sub = np.ix_(idx, idx)
    h_full[sub] = h_norm[sub]
    cov = g @ cov_norm @ g.T
    est = SimilarityEstimate(
        rotation=r, translation=prob.from_normalized(r, tn, s),
        scale=float(s), cost=ev.cost, covariance=sigma2 * cov,
        noise_level=float(np.sqrt(sigma2)), iterations=iterations,
        converged=bool(converged), stop_reason=reason, model=model,
        num_points=prob.n, hessian=_pull_back_hessian(h_full, g),
        degenerate=degenerate, degeneracy=why)
    if absolute:
        est.covariance_absolute = cov
    return est


def _inverse_on(h: np.ndarray, idx: np.ndarray, prob: _Problem, r: Mat3):
    """
    Inverse of H on the free parameters, with a degeneracy verdict.

    H is scaled to unit diagonal first; a relative eigenvalue below 1e-10
    counts as rank deficiency, and the pseudo-inverse is returned instead
    of NaN or inf.
    """
    sub = h[np.ix_(idx, idx)]
    d = np.sqrt(np.maximum(np.diag(sub), 0.0))
    d = np.where(d > 0, d, 1.0)
    scaled = sub / d[:, None] / d[None, :]
    eig, vec = np.linalg.eigh(scaled)
    keep = eig > 1e-10 * max(eig.max(), np.finfo(float).tiny)
    inv = (vec[:, keep] / eig[keep]) @ vec[:, keep].T
    out = np.zeros((7, 7))
    out[np.ix_(idx, idx)] = inv / d[:, None] / d[None, :]
    rank = int(keep.sum())
    if rank == len(idx):
        return out, False, ""
    sv = np.linalg.svd(prob.r, compute_uv=False)
    if sv[1] <= 1e-8 * sv[0]:
        shape = "the points are collinear: rotation about their line is " \
                "unobservable"
    else:
        shape = "the geometry does not determine every parameter"
    return out, True, (f"rank-deficient Hessian (rank {rank} of "
                       f"{len(idx)}): {shape}")


# ---------------------------------------------------------------------------
# Derivatives and bounds for tests and benchmarks
# ---------------------------------------------------------------------------

def cost_and_gradient(source, target, source_cov=None, target_cov=None, *,
                      rotation=None, translation=None, scale: float = 1.0,
                      ) -> Tuple[float, np.ndarray]:
    """
    Return J (Eq. (9)) and its exact gradient in (w, t, s) at (R, t, s).

    In original coordinates; the gradient is with respect to the left
    perturbation of R, t and s (7 components, all models).
    """
    src = _as_points(source, "source")
    tgt = _as_points(target, "target")
    n = src.shape[0]
    r = np.eye(3) if rotation is None else np.asarray(rotation, float)
    t = np.zeros(3) if translation is None else np.asarray(translation,
                                                           float)
    prob = _Problem(src, tgt, _as_covariances(source_cov, n, "source_cov"),
                    _as_covariances(target_cov, n, "target_cov"),
                    centre=False)
    tn = prob.to_normalized(r, t, scale)
    ev = prob.evaluate(r, tn, scale)
    if ev is None:
        i = prob.singular_point(r, scale)
        raise EstimationInputError(f"s^2 R V R^T + V' is singular at point "
                                   f"{i}")
    g = prob.gradient(ev, scale)
    # back from (w, t^, s) to (w, t, s): t^ = (t + s R c - c') / L, c = 0.
    g[3:6] /= prob.length
    return ev.cost, g


def kcr_bound(source, rotation, scale: float = 1.0, source_cov=None,
              target_cov=None, *, model: str = "similarity",
              noise_level: float = 1.0) -> np.ndarray:
    """
    KCR lower bound on the 7x7 covariance of (w, t, s).

    ``V[theta] >= sigma^2 (sum_a J_a^T W_a J_a)^-1`` evaluated at the true
    source points, true R and s, with ``W_a`` of Eq. (8) (Kanatani 1996;
    N&K ref. [15]).  The translation does not enter.  ``source_cov`` and
    ``target_cov`` are normalized covariances; ``noise_level`` is sigma.
    Fixed parameters of the model have zero rows and columns.
    """
    idx = np.asarray(_check_model(model))
    src = _as_points(source, "source")
    n = src.shape[0]
    r = np.asarray(rotation, dtype=float)
    prob = _Problem(src, src, _as_covariances(source_cov, n, "source_cov"),
                    _as_covariances(target_cov, n, "target_cov"),
                    centre=(model != "rotation"))
    ev = prob.evaluate(r, np.zeros(3), scale)
    if ev is None:
        raise EstimationInputError("s^2 R V R^T + V' is singular")
    cov, _, _ = _inverse_on(_gauss_newton_hessian(ev.q, ev.w6, scale), idx,
                            prob, r)
    g = prob.parameter_jacobian(r, scale)
    return noise_level ** 2 * (g @ cov @ g.T)
