"""
Bundle adjustment's normal equations, solved by the Schur complement.

The Gauss-Newton system, reduced on the point blocks (Sec. 10.8, last
paragraphs).

Unknowns are ordered cameras first (C blocks of ``nc`` numbers), then
points (P blocks of 3).  With the Gauss-Newton second derivatives of Eq.
(10.87) the system of Eq. (10.90) is::

    [ U   W ] [dc]     [g_c]      U: block diagonal (C, nc, nc)
    [ W^T V ] [dp] = - [g_p]      V: block diagonal (P, 3, 3)

Eliminating the points gives the reduced camera system ``S dc = -g_c +
W V^-1 g_p`` with ``S = U - W V^-1 W^T`` (sparse: cameras that share a
point), then ``dp = -V^-1 (g_p + W^T dc)``.  W has one nc x 3 block per
observation; the assembly uses scipy.sparse, the 3x3 inverses are
vectorized, and S is factorized dense (Cholesky) when small, else by
SuperLU.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

# Below this many camera unknowns S is factorized as a dense matrix.
DENSE_LIMIT = 2000
# W is a dense array up to this many entries (C nc x 3 P; 24 MB).
DENSE_W_LIMIT = 3_000_000


def inv3(m: np.ndarray) -> np.ndarray:
    """Return the inverses of a stack of 3x3 matrices (cofactors)."""
    a, b, c = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    d, e, f = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    g, h, i = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    co = np.empty_like(m)
    co[:, 0, 0] = e * i - f * h
    co[:, 0, 1] = c * h - b * i
    co[:, 0, 2] = b * f - c * e
    co[:, 1, 0] = f * g - d * i
    co[:, 1, 1] = a * i - c * g
    co[:, 1, 2] = c * d - a * f
    co[:, 2, 0] = d * h - e * g
    co[:, 2, 1] = b * g - a * h
    co[:, 2, 2] = a * e - b * d
    det = a * co[:, 0, 0] + b * co[:, 1, 0] + c * co[:, 2, 0]
    return co / det[:, None, None]


class Pattern:
    """
    The fixed sparsity of one problem: who sees whom.

    Built once per adjustment; every iteration then fills values only.
    Sums over a camera's or a point's observations use ``np.add.reduceat``
    on observations sorted once.  W (and T = W V^-1) are dense arrays when
    ``C nc x 3 P`` is at most ``DENSE_W_LIMIT`` entries (small problems,
    where scipy.sparse's per-call overhead would dominate), else CSR.
    """

    def __init__(self, cam: np.ndarray, pt: np.ndarray, n_cam: int,
                 n_pts: int, nc: int):
        """Index the observations ``(cam[m], pt[m])`` for blocks of nc."""
        self.cam, self.pt = cam, pt
        self.n_cam, self.n_pts, self.nc = n_cam, n_pts, nc
        m = len(cam)
        self.by_cam, self.cam_starts = self._groups(cam, n_cam)
        self.by_pt, self.pt_starts = self._groups(pt, n_pts)
        self.shape = (n_cam * nc, n_pts * 3)
        unique = len(np.unique(cam * n_pts + pt)) == m
        self.dense = unique and self.shape[0] * self.shape[1] <= \
            DENSE_W_LIMIT
        if not self.dense:
            # W as CSR: rows cam*nc + i, columns pt*3 + j, entry (m, i, j).
            rows = (cam[:, None, None] * nc + np.arange(nc)[None, :, None])
            cols = (pt[:, None, None] * 3 + np.arange(3)[None, None, :])
            rows = np.broadcast_to(rows, (m, nc, 3)).ravel()
            cols = np.broadcast_to(cols, (m, nc, 3)).ravel()
            self.order = np.lexsort((cols, rows))
            self.indices = cols[self.order].astype(np.int32)
            self.indptr = np.searchsorted(rows[self.order],
                                          np.arange(n_cam * nc + 1)
                                          ).astype(np.int32)

    @staticmethod
    def _groups(index: np.ndarray, count: int):
        order = np.argsort(index, kind="stable")
        starts = np.searchsorted(index[order], np.arange(count))
        if len(index) and len(np.unique(index)) != count:
            raise ValueError("every camera and point needs an observation")
        return order, starts

    def sum_cameras(self, per_obs: np.ndarray) -> np.ndarray:
        """Return per-camera sums of per-observation arrays."""
        return np.add.reduceat(per_obs[self.by_cam], self.cam_starts, axis=0)

    def sum_points(self, per_obs: np.ndarray) -> np.ndarray:
        """Return per-point sums of per-observation arrays."""
        return np.add.reduceat(per_obs[self.by_pt], self.pt_starts, axis=0)

    def w_matrix(self, blocks: np.ndarray):
        """Return the (C nc, 3 P) matrix of per-observation nc x 3 blocks."""
        if self.dense:
            out = np.zeros((self.n_cam, self.nc, self.n_pts, 3))
            out[self.cam, :, self.pt, :] = blocks
            return out.reshape(self.shape)
        return scipy.sparse.csr_matrix(
            (blocks.ravel()[self.order], self.indices, self.indptr),
            shape=self.shape)

    def reduced(self, u: np.ndarray, t, w):
        """Return S = blockdiag(u) - T W^T (dense array or sparse)."""
        n = self.shape[0]
        if self.dense:
            s = -(t @ w.T)
            view = s.reshape(self.n_cam, self.nc, self.n_cam, self.nc)
            c = np.arange(self.n_cam)
            view[c, :, c, :] += u
            return s
        nc = self.nc
        br = np.arange(self.n_cam)[:, None, None] * nc + \
            np.arange(nc)[None, :, None]
        bc = np.arange(self.n_cam)[:, None, None] * nc + \
            np.arange(nc)[None, None, :]
        shape = (self.n_cam, nc, nc)
        diag = scipy.sparse.csr_matrix(
            (u.ravel(), (np.broadcast_to(br, shape).ravel(),
                         np.broadcast_to(bc, shape).ravel())), shape=(n, n))
        return diag - t @ w.T


@dataclass
class Normal:
    """
    The undamped normal equations of one linearization.

    ``u`` (C, nc, nc), ``v`` (P, 3, 3), ``w`` (M, nc, 3) per observation,
    gradients ``g_c`` (C, nc) and ``g_p`` (P, 3) of E/2 (E = the sum of
    squared residuals), ``fixed`` (C, nc) True where the gauge holds a
    camera unknown.
    """

    u: np.ndarray
    v: np.ndarray
    w: np.ndarray
    g_c: np.ndarray
    g_p: np.ndarray
    fixed: np.ndarray


def normal_equations(pattern: Pattern, res: np.ndarray, j_cam: np.ndarray,
                     j_pt: np.ndarray, fixed: np.ndarray) -> Normal:
    """
    Return J^T J and J^T e in blocks (Eqs. (10.86)-(10.87), halved).

    ``res`` (M, 2), ``j_cam`` (M, 2, nc), ``j_pt`` (M, 2, 3); columns of
    fixed unknowns must already be zero in ``j_cam``.
    """
    a0, a1 = j_cam[:, 0, :], j_cam[:, 1, :]
    b0, b1 = j_pt[:, 0, :], j_pt[:, 1, :]
    u_obs = a0[:, :, None] * a0[:, None, :] + a1[:, :, None] * a1[:, None, :]
    v_obs = b0[:, :, None] * b0[:, None, :] + b1[:, :, None] * b1[:, None, :]
    w = a0[:, :, None] * b0[:, None, :] + a1[:, :, None] * b1[:, None, :]
    u = pattern.sum_cameras(u_obs)
    v = pattern.sum_points(v_obs)
    g_c = pattern.sum_cameras(a0 * res[:, 0:1] + a1 * res[:, 1:2])
    g_p = pattern.sum_points(b0 * res[:, 0:1] + b1 * res[:, 1:2])
    return Normal(u, v, w, g_c, g_p, fixed)


class ReducedSystem:
    """
    The damped system reduced to the cameras, factorized once.

    ``mode="additive"`` is the paper's Eq. (10.90): ``c`` is added to every
    diagonal element (as GTSAM's LM does).  ``mode="multiplicative"`` is
    Marquardt's: each diagonal element d becomes ``d (1 + c)``, invariant to
    the units of the unknowns but slow along the focal-length / depth
    valley of narrow-angle views (measured: 13 against 5 iterations on
    Balbianello).  Fixed unknowns get a unit diagonal and no coupling, so
    their step is exactly zero.
    """

    def __init__(self, pattern: Pattern, normal: Normal, damping: float,
                 mode: str = "additive"):
        """Form S = U - W V^-1 W^T with damping and factorize it."""
        self.pattern, self.normal = pattern, normal
        u = normal.u.copy()
        v = normal.v.copy()
        nc = u.shape[1]
        idx = np.arange(nc)
        idx3 = np.arange(3)
        if mode == "additive":
            u[:, idx, idx] += damping * (1.0 - normal.fixed)
            v[:, idx3, idx3] += damping
        else:
            u[:, idx, idx] *= 1.0 + damping
            v[:, idx3, idx3] *= 1.0 + damping
        u[:, idx, idx] += normal.fixed          # fixed: unit diagonal
        self.v_inv = inv3(v)
        # T_m = W_m V^-1 of the observation's point.
        self.t = normal.w @ self.v_inv[pattern.pt]
        self.w_sp = pattern.w_matrix(normal.w)
        self.t_sp = pattern.w_matrix(self.t)
        s = pattern.reduced(u, self.t_sp, self.w_sp)
        self.size = s.shape[0]
        self.dense: Optional[tuple] = None
        self.lu = None
        if self.size <= DENSE_LIMIT:
            mat = s if isinstance(s, np.ndarray) else s.toarray()
            self.matrix = mat
            self.dense = scipy.linalg.cho_factor(mat, lower=True,
                                                 check_finite=False)
        else:
            self.matrix = s
            self.lu = scipy.sparse.linalg.splu(
                s.tocsc(), permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0, options={"SymmetricMode": True})

    def solve_cameras(self, rhs: np.ndarray) -> np.ndarray:
        """Return S^-1 rhs for (n,) or (n, k) right-hand sides."""
        if self.dense is not None:
            return scipy.linalg.cho_solve(self.dense, rhs,
                                          check_finite=False)
        return self.lu.solve(np.asarray(rhs, dtype=np.float64))

    def step(self):
        """Return the LM step of Eq. (10.90): cameras (C, nc), points (P, 3)."""
        n = self.normal
        g_c = n.g_c.ravel()
        g_p = n.g_p.ravel()
        rhs = -g_c + self.t_sp @ g_p
        d_cam = self.solve_cameras(rhs)
        back = (g_p + self.w_sp.T @ d_cam).reshape(-1, 3)
        d_pt = -np.einsum("pij,pj->pi", self.v_inv, back)
        return d_cam.reshape(n.g_c.shape), d_pt
