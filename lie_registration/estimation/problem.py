"""
The estimation problem in normalized coordinates: J, its gradient, H.

``Problem`` holds the point pairs centred and scaled, with the covariances
as component-major arrays; ``evaluate`` gives J of N&K Eq. (9) and its
pieces, ``gradient`` the exact gradient (Eqs. (19)-(21), with the dW/ds
term Eq. (21) omits), ``gauss_newton_hessian`` H (Eqs. (23)-(31)), and
``finish`` the statistics at a solution: sigma_hat, the covariance
sigma_hat^2 H^-1 mapped back to original coordinates and the degeneracy
verdict.  The solvers (similarity.py, closed_form.py, kcr.py) share it.
``derivatives`` gives J, gradient and H in one pass of the compiled kernel
(kernels.py), with ``derivatives_numpy`` (the three numpy functions above)
as its twin.
"""

from dataclasses import dataclass
from functools import cached_property
from typing import Optional

import numpy as np

from lie_registration.estimation import degeneracy, kernels, pair_kernels, so3
from lie_registration.estimation.checks import MODELS
from lie_registration.estimation.estimate import (pull_back_hessian,
                                                  SimilarityEstimate)
from lie_registration.estimation.sym3 import (centroid, Covs, cross, FULL9,
                                              inv_sym, kron6, Mat3, Points,
                                              SYM6, sym_matvec, Vec3)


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
        _T_BASIS6[:, FULL9[3 * _i + _j]] += _T_BASIS[:, _i, _j]
_T_BASIS6 = _T_BASIS6.reshape(96, 49)


def gauss_newton_hessian(q: np.ndarray, w6: np.ndarray,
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
class Evaluation:
    cost: float
    q: np.ndarray       # (3, N) R r_a
    e: np.ndarray       # (3, N) residuals e_a
    m6: np.ndarray      # (6, N) R V0[r_a] R^T
    w6: np.ndarray      # (6, N) W_a
    u: np.ndarray       # (3, N) W_a e_a


@dataclass
class Derivatives:
    """J, its exact gradient and H at one (R, t^, s), and sum_a tr W_a."""

    cost: float
    gradient: np.ndarray    # (7,) in (w, t^, s)
    hessian: np.ndarray     # (7, 7) Gauss-Newton
    wtrace: float           # sum over the points of tr W_a


class Problem:
    """
    The estimation problem in centred, scaled coordinates.

    ``r^ = (r - c) / L`` and ``r'^ = (r' - c') / L``; then
    ``r'^ = s R r^ + t^`` with ``t^ = (t + s R c - c') / L``.  J, R and s
    are unchanged; this keeps the GPS data (6,000 km from the origin) as
    well conditioned as data at the origin.  The points and covariances
    are kept as given (point-major, for the compiled kernels, which
    normalize on the fly); the numpy twins read the component-major
    (3, N), (9, N) and (6, N) forms ``r``, ``rp``, ``v9``, ``vp6``, built
    on first use (single columns that broadcast when both covariances are
    None, the identity).
    """

    def __init__(self, src: Points, tgt: Points, vs: Optional[Covs],
                 vt: Optional[Covs], centre: bool, cov_index=None,
                 point_index=None):
        """
        Centre and scale the pairs (src[a], tgt[a]).

        ``cov_index`` / ``point_index``: None, or (si, ti) when ``vs``,
        ``vt`` / ``src``, ``tgt`` are whole clouds' and pair a has index
        si[a] in the source's, ti[a] in the target's (nothing gathered).
        """
        self.src = np.ascontiguousarray(src, dtype=np.float64)
        self.tgt = np.ascontiguousarray(tgt, dtype=np.float64)
        self.psi, self.pti = (None, None) if point_index is None else (
            np.ascontiguousarray(i, dtype=np.int64) for i in point_index)
        self.n = n = src.shape[0] if point_index is None else len(self.psi)
        self.c, self.cp, spread2 = self._moments(centre)
        spread = float(np.sqrt(spread2 / n))
        self.length = spread if spread > 0 else 1.0
        self.inv_l = 1.0 / self.length
        self.identity = vs is None and vt is None
        self.vsi, self.vti = (None, None) if cov_index is None else cov_index
        if cov_index is None:
            self.vs, self.vt = _point_major(vs, n), _point_major(vt, n)
        else:
            self.vs = np.ascontiguousarray(vs, dtype=np.float64)
            self.vt = np.ascontiguousarray(vt, dtype=np.float64)

    def _moments(self, centre: bool):
        """Return (c, c', sum |r - c|^2) of the pairs (pair_kernels)."""
        if self.psi is not None and kernels.ENABLED:
            return pair_kernels.pair_moments(self.src, self.tgt, self.psi,
                                             self.pti, centre)
        src, tgt = self.paired()
        c, cp = ((centroid(src), centroid(tgt)) if centre
                 else (np.zeros(3), np.zeros(3)))
        a = src - c
        return c, cp, float(np.einsum("ij,ij->", a, a))

    def paired(self):
        """Return the (N, 3) source and target points of the pairs."""
        if self.psi is None:
            return self.src, self.tgt
        return self.src[self.psi], self.tgt[self.pti]

    @property
    def compiled(self) -> bool:
        """Whether the kernels serve this problem (kernels.MIN_PAIRS)."""
        return kernels.ENABLED and self.n >= kernels.MIN_PAIRS

    @cached_property
    def r(self) -> np.ndarray:
        """(3, N) normalized source points (numpy twins)."""
        return np.ascontiguousarray(((self.paired()[0] - self.c)
                                     * self.inv_l).T)

    @cached_property
    def rp(self) -> np.ndarray:
        """(3, N) normalized target points (numpy twins)."""
        return np.ascontiguousarray(((self.paired()[1] - self.cp)
                                     * self.inv_l).T)

    @cached_property
    def v9(self) -> np.ndarray:
        """(9, N) or (9, 1) normalized source covariances (numpy twins)."""
        l2 = self.inv_l * self.inv_l
        if self.identity:
            return np.eye(3).reshape(9, 1) * l2
        vs = self._per_point(self.vs, self.vsi)
        return np.ascontiguousarray(vs.reshape(self.n, 9).T) * l2

    @cached_property
    def vp6(self) -> np.ndarray:
        """(6, N) or (6, 1) normalized target covariances (numpy twins)."""
        l2 = self.inv_l * self.inv_l
        if self.identity:
            return np.eye(3).reshape(9, 1)[SYM6] * l2
        vt = self._per_point(self.vt, self.vti)
        return vt.reshape(self.n, 9).T[SYM6] * l2

    def _per_point(self, v: np.ndarray, index) -> np.ndarray:
        """(N, 3, 3): one covariance per pair (gathered, or broadcast)."""
        if index is not None:
            return v[index]
        return np.broadcast_to(v, (self.n, 3, 3))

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

    def evaluate(self, r: Mat3, tn: Vec3, s: float) -> Optional[Evaluation]:
        """J and its pieces at (R, t^, s); None where some W_a is singular."""
        q = r @ self.r
        e = self.rp - s * q - tn[:, None]
        m6 = kron6(r) @ self.v9
        v6 = (s * s) * m6 + self.vp6          # Eq. (8), before inversion
        w6, det = inv_sym(v6)
        tr = v6[0] + v6[3] + v6[5]
        if not np.all(kernels.regular(det, tr)):
            return None
        u = sym_matvec(w6, e)
        cost = 0.5 * float(np.einsum("ij,ij->", e, u))   # Eq. (9)
        return Evaluation(cost, q, e, m6, w6, u)

    def derivatives(self, r: Mat3, tn: Vec3, s: float, full: bool = True
                    ) -> Optional[Derivatives]:
        """
        J, gradient and H at (R, t^, s) in one pass; None where W is singular.

        The compiled kernel (kernels.cost_derivatives) when kernels are
        enabled, else its numpy twin ``derivatives_numpy``.  ``full=False``:
        J (and sum tr W) only; gradient and hessian are None.
        """
        if not self.compiled:
            return self.derivatives_numpy(r, tn, s, full)
        bad, cost, g, h, wtrace = kernels.cost_derivatives(
            r, tn, s, self.src, self.tgt, self.c, self.cp, self.inv_l,
            self.vs, self.vt, self.vsi, self.vti, full, self.psi, self.pti)
        if bad >= 0:
            return None
        if not full:
            return Derivatives(cost, None, None, wtrace)
        return Derivatives(cost, g, h, wtrace)

    def derivatives_numpy(self, r: Mat3, tn: Vec3, s: float,
                          full: bool = True) -> Optional[Derivatives]:
        """Numpy twin of ``derivatives``: evaluate, gradient, H."""
        ev = self.evaluate(r, tn, s)
        if ev is None:
            return None
        wtrace = self.n * float(np.mean(ev.w6[0] + ev.w6[3] + ev.w6[5]))
        if not full:
            return Derivatives(ev.cost, None, None, wtrace)
        return Derivatives(ev.cost, self.gradient(ev, s),
                           gauss_newton_hessian(ev.q, ev.w6, s), wtrace)

    def best_translation(self, r: Mat3, s: float, tn: Vec3) -> Vec3:
        """
        Return the t^ minimising J at fixed (R, s); tn where W is singular.

        W does not depend on t, so ``t^ = (sum W)^-1 sum W (r'^ - s R r^)``
        exactly.  Starting LM there keeps a rotation error in the initial
        guess from turning into a large offset of data far from the origin.
        The compiled kernel (kernels.weighted_sums) when enabled, else the
        numpy twin ``best_translation_numpy``.
        """
        if not self.compiled or self.identity:
            return self.best_translation_numpy(r, s, tn)
        bad, wsum, rhs = kernels.weighted_sums(
            r, s, self.src, self.tgt, self.c, self.cp, self.inv_l, self.vs,
            self.vt, self.vsi, self.vti, self.psi, self.pti)
        if bad >= 0:
            return tn
        return np.linalg.solve(wsum[FULL9].reshape(3, 3), rhs)

    def best_translation_numpy(self, r: Mat3, s: float, tn: Vec3) -> Vec3:
        """Numpy twin of ``best_translation``."""
        v6 = (s * s) * (kron6(r) @ self.v9) + self.vp6
        w6, det = inv_sym(v6)
        if not np.all(kernels.regular(det, v6[0] + v6[3] + v6[5])):
            return tn
        d = self.rp - s * (r @ self.r)
        if w6.shape[1] == 1:
            return d.mean(axis=1)
        wsum = w6.sum(axis=1)[FULL9].reshape(3, 3)
        return np.linalg.solve(wsum, sym_matvec(w6, d).sum(axis=1))

    def singular_point(self, r: Mat3, s: float) -> int:
        """Index of the first point whose s^2 R V R^T + V' is singular."""
        v6 = (s * s) * (kron6(r) @ self.v9) + self.vp6
        _, det = inv_sym(v6)
        tr = v6[0] + v6[3] + v6[5]
        return int(np.argmin(kernels.regular(det, tr)))

    @staticmethod
    def gradient(ev: Evaluation, s: float) -> np.ndarray:
        """
        Exact gradient of J in (w, t^, s): Eqs. (19), (20), (21)+dW/ds.

        With ``u = W e`` and ``m = R V0[r] R^T u``:
        ``grad_w = s sum u x (R r + s m)``   (Eq. (19), W term included),
        ``grad_t = -sum u``                   (Eq. (20)),
        ``dJ/ds = -sum (R r, u) - s sum (u, m)``.  The second term of
        dJ/ds is ``1/2 e^T (dW/ds) e`` with ``dW/ds = -2 s W R V0 R^T W``;
        N&K Eq. (21) as printed omits it.
        """
        m = sym_matvec(ev.m6, ev.u)
        g = np.empty(7)
        g[:3] = s * cross(ev.u, ev.q + s * m).sum(axis=1)
        g[3:6] = -ev.u.sum(axis=1)
        g[6] = -np.einsum("ij,ij->", ev.q, ev.u) - s * np.einsum(
            "ij,ij->", ev.u, m)
        return g


def _point_major(v: Optional[Covs], n: int) -> np.ndarray:
    """(N, 3, 3) float64 covariances, or (1, 3, 3) for one shared by all."""
    if v is None:
        return np.eye(3)[None]
    v = np.asarray(v, dtype=np.float64)
    if v.ndim == 3 and v.shape[0] == n and n > 1 and v.strides[0] == 0:
        return np.ascontiguousarray(v[:1])      # broadcast from one (3, 3)
    return np.ascontiguousarray(v)


def finish(prob: Problem, model, r, tn, s, iterations, converged, reason,
           absolute, ev: Optional[Derivatives] = None) -> SimilarityEstimate:
    """Map the solution back and attach J, sigma_hat, H, covariance."""
    if ev is None:
        ev = prob.derivatives(r, tn, s)
    idx = np.asarray(MODELS[model])
    p = len(idx)
    h_norm = ev.hessian
    cov_norm, degenerate, why = inverse_on(h_norm, idx, prob, r)
    dof = 3 * prob.n - p
    sigma2 = 2.0 * ev.cost / dof
    g = prob.parameter_jacobian(r, s)
    h_full = np.zeros((7, 7))
    sub = np.ix_(idx, idx)
    h_full[sub] = h_norm[sub]
    cov = g @ cov_norm @ g.T
    line = degeneracy.on_a_line(h_norm, idx, prob.n, sigma2)
    unknown = np.zeros((7, 7))
    if line is not None:                  # see degeneracy.py
        rank = why.split(": ")[0] + ": " if degenerate else ""
        degenerate, why = True, rank + line[1]
        unknown = degeneracy.unknown_rotation(
            line[0], s * r @ prob.src.mean(axis=0))
    est = SimilarityEstimate(
        rotation=r, translation=prob.from_normalized(r, tn, s),
        scale=float(s), cost=ev.cost, covariance=sigma2 * cov + unknown,
        noise_level=float(np.sqrt(sigma2)), iterations=iterations,
        converged=bool(converged), stop_reason=reason, model=model,
        num_points=prob.n, hessian=pull_back_hessian(h_full, g),
        degenerate=degenerate, degeneracy=why)
    if absolute:
        est.covariance_absolute = cov + unknown
    return est


def inverse_on(h: np.ndarray, idx: np.ndarray, prob: Problem, r: Mat3):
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
