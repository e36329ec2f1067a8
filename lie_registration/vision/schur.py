"""
Bundle adjustment's normal equations, solved by the Schur complement.

The Gauss-Newton system, reduced on the point blocks (Sec. 10.8, last
paragraphs).  Unknowns are ordered cameras first (C blocks of ``nc``
numbers), then points (P blocks of 3).  With the Gauss-Newton second
derivatives of Eq. (10.87) the system of Eq. (10.90) is::

    [ U   W ] [dc]     [g_c]      U: block diagonal (C, nc, nc)
    [ W^T V ] [dp] = - [g_p]      V: block diagonal (P, 3, 3)

Eliminating the points gives the reduced camera system ``S dc = -g_c +
W V^-1 g_p`` with ``S = U - W V^-1 W^T`` (cameras that share a point are
coupled), then ``dp = -V^-1 (g_p + W^T dc)``.  W has one nc x 3 block per
observation.  ``W V^-1 W^T`` is summed over chunks of points that are
seen by few cameras (points ordered by the mean index of the cameras that
see them), each chunk one dense BLAS product on just those cameras: 16x
faster than scipy.sparse's product on a 100-camera street.  S is then
factorized dense (Cholesky) up to ``DENSE_LIMIT`` unknowns, else sparse
(SuperLU); products with W and W^T are per-observation sums.  That is the
numpy twin; the compiled path (kernels.py) forms S as 9 x 9 blocks of the
camera pairs that share a point, point by point, and factorizes it dense
(small S), banded (a band that reverse Cuthill-McKee ordering keeps
narrow: streets, sequences; LAPACK's banded Cholesky) or sparse (SuperLU),
whichever the structure makes cheapest (``Pattern.solver``).
"""

from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg

from lie_registration.vision import kernels, schur_kernels
from lie_registration.vision.schur_blocks import Blocks, DENSE_LIMIT

# Observations per chunk of points in the product W V^-1 W^T.
CHUNK_OBSERVATIONS = 2000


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
    on observations sorted once; ``chunks`` lists, for groups of points,
    their observations, the cameras that see them and where each
    observation's block goes in the chunk's dense matrix.
    """

    def __init__(self, cam: np.ndarray, pt: np.ndarray, n_cam: int,
                 n_pts: int, nc: int):
        """Index the observations ``(cam[m], pt[m])`` for blocks of nc."""
        cam = np.ascontiguousarray(cam, dtype=np.int64)
        pt = np.ascontiguousarray(pt, dtype=np.int64)
        self.cam, self.pt = cam, pt
        self.n_cam, self.n_pts, self.nc = n_cam, n_pts, nc
        self.by_cam, self.cam_starts = self._groups(cam, n_cam)
        self.by_pt, self.pt_starts = self._groups(pt, n_pts)
        self.unique = len(np.unique(cam * n_pts + pt)) == len(cam)
        self.blocks: Optional[Blocks] = None     # the compiled path's S
        if kernels.enabled():
            self.blocks = Blocks(cam, pt, n_cam, n_pts, nc)
        else:
            self._chunk_structure()

    def _chunk_structure(self) -> None:
        """Group the points into chunks for the numpy twin's products."""
        cam, pt, n_pts, nc = self.cam, self.pt, self.n_pts, self.nc
        mean_cam = np.bincount(pt, weights=cam, minlength=n_pts) / \
            np.bincount(pt, minlength=n_pts)
        order = np.argsort(mean_cam, kind="stable")
        rank = np.empty(n_pts, dtype=np.int64)
        rank[order] = np.arange(n_pts)
        self.chunks: List[tuple] = []
        obs_sorted = np.argsort(rank[pt], kind="stable")
        counts = np.bincount(rank[pt], minlength=n_pts)
        bounds = np.searchsorted(np.cumsum(counts),
                                 np.arange(CHUNK_OBSERVATIONS,
                                           counts.sum(), CHUNK_OBSERVATIONS))
        edges = np.unique(np.concatenate([[0], bounds + 1, [n_pts]]))
        first = np.concatenate([[0], np.cumsum(counts)])
        for lo, hi in zip(edges[:-1], edges[1:]):
            obs = obs_sorted[first[lo]:first[hi]]
            cams = np.unique(cam[obs])
            rows = (cams[:, None] * nc + np.arange(nc)).ravel()
            self.chunks.append((obs, np.searchsorted(cams, cam[obs]),
                                rank[pt[obs]] - lo, len(cams), hi - lo,
                                rows))
        if self.n_cam * nc > DENSE_LIMIT:
            self._sparse_structure()

    def _sparse_structure(self) -> None:
        """Map every chunk entry of S to its slot in one CSC structure."""
        n, nc = self.n_cam * self.nc, self.nc
        idx = np.arange(self.n_cam)[:, None] * nc + np.arange(nc)
        rows = [np.repeat(idx, nc, axis=1).ravel()]
        cols = [np.tile(idx, (1, nc)).ravel()]
        for chunk in self.chunks:
            r = chunk[5]
            rows.append(np.repeat(r, len(r)))
            cols.append(np.tile(r, len(r)))
        key = np.concatenate(cols) * n + np.concatenate(rows)   # CSC order
        uniq, self.slot = np.unique(key, return_inverse=True)
        self.csc_indices = (uniq % n).astype(np.int32)
        self.csc_indptr = np.searchsorted(uniq // n, np.arange(n + 1)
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

    def scatter(self, blocks: np.ndarray, n_rows: int, n_cols: int,
                rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Return a dense (n_rows nc, 3 n_cols) matrix of nc x 3 blocks."""
        out = np.zeros((n_rows, self.nc, n_cols, 3))
        if self.unique:
            out[rows, :, cols, :] = blocks
        else:
            np.add.at(out, (rows, slice(None), cols, slice(None)), blocks)
        return out.reshape(n_rows * self.nc, n_cols * 3)

    def reduced(self, u: np.ndarray, t: np.ndarray, w: np.ndarray):
        """Return S = blockdiag(u) - sum over points of T W^T."""
        n = self.n_cam * self.nc
        dense = n <= DENSE_LIMIT
        s = np.zeros((n, n)) if dense else None
        vals = [] if dense else [u.ravel()]
        for obs, loc, col, n_rows, n_cols, rows in self.chunks:
            prod = self.scatter(t[obs], n_rows, n_cols, loc, col) @ \
                self.scatter(w[obs], n_rows, n_cols, loc, col).T
            if dense:
                s[np.ix_(rows, rows)] -= prod
            else:
                vals.append(-prod.ravel())
        c = np.arange(self.n_cam)
        if dense:
            view = s.reshape(self.n_cam, self.nc, self.n_cam, self.nc)
            view[c, :, c, :] += u
            return s
        data = np.bincount(self.slot, weights=np.concatenate(vals),
                           minlength=len(self.csc_indices))
        return scipy.sparse.csc_matrix(
            (data, self.csc_indices, self.csc_indptr), shape=(n, n))

    def times_w(self, blocks: np.ndarray, x_pt: np.ndarray) -> np.ndarray:
        """Return ``B x`` for per-observation blocks B (W or T): (C, nc)."""
        return self.sum_cameras(np.einsum("mij,mj...->mi...", blocks,
                                          x_pt[self.pt]))

    def times_wt(self, blocks: np.ndarray, x_cam: np.ndarray) -> np.ndarray:
        """Return ``B^T x`` for per-observation blocks B: (P, 3)."""
        return self.sum_points(np.einsum("mij,mi...->mj...", blocks,
                                         x_cam[self.cam]))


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
    jt_cam = np.ascontiguousarray(j_cam.transpose(0, 2, 1))
    jt_pt = np.ascontiguousarray(j_pt.transpose(0, 2, 1))
    w = jt_cam @ j_pt
    u = pattern.sum_cameras(jt_cam @ j_cam)
    v = pattern.sum_points(jt_pt @ j_pt)
    g_c = pattern.sum_cameras(np.einsum("mik,mk->mi", jt_cam, res))
    g_p = pattern.sum_points(np.einsum("mik,mk->mi", jt_pt, res))
    return Normal(u, v, w, g_c, g_p, fixed)


def damping_terms(normal: Normal, damping: float, mode: str):
    """Return what LM adds to the diagonals of U (C, nc) and V (P, 3)."""
    if mode == "additive":
        return damping * (1.0 - normal.fixed), np.full((len(normal.v), 3),
                                                       damping)
    nc = normal.u.shape[1]
    idx, idx3 = np.arange(nc), np.arange(3)
    return damping * normal.u[:, idx, idx], damping * normal.v[:, idx3, idx3]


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
        nc = normal.u.shape[1]
        idx, idx3 = np.arange(nc), np.arange(3)
        self.d_u, self.d_v = damping_terms(normal, damping, mode)
        self.size = pattern.n_cam * nc
        self.dense: Optional[np.ndarray] = None
        self.band: Optional[np.ndarray] = None
        self.lu = None
        self.rhs: Optional[np.ndarray] = None
        blk = pattern.blocks
        if blk is not None:                     # the compiled path
            blocks = np.zeros((len(blk.block_col), nc, nc))
            self.rhs = np.empty(normal.g_c.shape)
            self.v_inv = np.empty(normal.v.shape)
            self.t = np.empty(normal.w.shape)
            schur_kernels.reduced_blocks(
                normal.u, normal.v, normal.w, normal.g_c, normal.g_p,
                self.d_u + normal.fixed, self.d_v, pattern.cam,
                pattern.by_pt, pattern.pt_starts, blk.block_ptr,
                blk.block_col, blocks, self.rhs, self.v_inv, self.t)
            self._factorize(blk.assemble(blocks))
            return
        u = normal.u.copy()
        v = normal.v.copy()
        u[:, idx, idx] += self.d_u
        v[:, idx3, idx3] += self.d_v
        u[:, idx, idx] += normal.fixed          # fixed: unit diagonal
        self.v_inv = inv3(v)
        # T_m = W_m V^-1 of the observation's point.
        self.t = normal.w @ self.v_inv[pattern.pt]
        self._factorize(pattern.reduced(u, self.t, normal.w))

    def _factorize(self, s) -> None:
        """Cholesky (dense or banded) or SuperLU of S."""
        if scipy.sparse.issparse(s):
            self.lu = scipy.sparse.linalg.splu(
                s, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                options={"SymmetricMode": True})
        elif self.rhs is not None and self.pattern.blocks.solver == "banded":
            try:
                self.band = scipy.linalg.cholesky_banded(
                    s, lower=True, check_finite=False)
            except np.linalg.LinAlgError as err:
                raise np.linalg.LinAlgError(
                    f"reduced camera system not positive definite "
                    f"({err})") from None
        else:
            factor, info = scipy.linalg.lapack.dpotrf(s, lower=1,
                                                      overwrite_a=1)
            if info != 0:
                raise np.linalg.LinAlgError(
                    f"reduced camera system not positive definite "
                    f"(minor {info})")
            self.dense = factor

    def solve_cameras(self, rhs: np.ndarray) -> np.ndarray:
        """Return S^-1 rhs for (n,) or (n, k) right-hand sides."""
        if self.dense is not None:
            out, info = scipy.linalg.lapack.dpotrs(self.dense, rhs, lower=1)
            return out
        if self.band is not None:
            rows = self.pattern.blocks.band_rows
            permuted = np.empty_like(rhs, dtype=np.float64)
            permuted[rows] = rhs
            return scipy.linalg.cho_solve_banded(
                (self.band, True), permuted, check_finite=False)[rows]
        return self.lu.solve(np.asarray(rhs, dtype=np.float64))

    def step(self):
        """Return the LM step of Eq. (10.90): cameras (C, nc), points (P, 3)."""
        n, pat = self.normal, self.pattern
        if self.rhs is not None:
            d_cam = self.solve_cameras(self.rhs.ravel()).reshape(
                n.g_c.shape)
            d_pt = np.empty(n.g_p.shape)
            schur_kernels.back_substitute(self.v_inv, n.w, n.g_p, d_cam,
                                          pat.cam, pat.by_pt, pat.pt_starts,
                                          d_pt)
            return d_cam, d_pt
        rhs = -n.g_c + pat.times_w(self.t, n.g_p)
        d_cam = self.solve_cameras(rhs.ravel()).reshape(n.g_c.shape)
        back = n.g_p + pat.times_wt(n.w, d_cam)
        d_pt = -np.einsum("pij,pj->pi", self.v_inv, back)
        return d_cam, d_pt
