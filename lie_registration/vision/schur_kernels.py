"""
Compiled kernels of the reduced camera system (numba), with numpy twins.

The Schur complement of schur.py, fused per point (kernels.py says why):

* ``reduced_blocks``: the damped ``S = U - W V^-1 W^T`` as 9 x 9 blocks
  of the camera pairs that share a point (the lower triangle), its
  right-hand side ``-g_c + W V^-1 g_p``, V^-1 and ``T = W V^-1``; twin:
  ``schur.Pattern.reduced`` (chunked dense products) and ``inv3``.
* ``back_substitute``: the point steps ``-V^-1 (g_p + W^T dc)``; twin:
  ``schur.Pattern.times_wt``.
* ``dense_trial``: one whole LM trial where S is dense (these kernels and
  kernels.py's in turn, LAPACK's Cholesky), so that a trial on a small
  problem is one call; twin: schur.ReducedSystem, its step,
  bundle_model.Model.update and Model.residuals.

test/vision/test_kernels.py compares each with its twin.
"""

import math
import time

import numpy as np

from lie_registration.estimation.kernels import jit
from lie_registration.vision.kernels import residuals, update_state


@jit
def _inverse3(m, out):
    """Write the inverse of the 3x3 m into out (cofactors, as schur.inv3)."""
    a, b, c = m[0, 0], m[0, 1], m[0, 2]
    d, e, f = m[1, 0], m[1, 1], m[1, 2]
    g, h, i = m[2, 0], m[2, 1], m[2, 2]
    c00, c01, c02 = e * i - f * h, c * h - b * i, b * f - c * e
    c10, c11, c12 = f * g - d * i, a * i - c * g, c * d - a * f
    c20, c21, c22 = d * h - e * g, b * g - a * h, a * e - b * d
    det = a * c00 + b * c10 + c * c20
    out[0, 0], out[0, 1], out[0, 2] = c00 / det, c01 / det, c02 / det
    out[1, 0], out[1, 1], out[1, 2] = c10 / det, c11 / det, c12 / det
    out[2, 0], out[2, 1], out[2, 2] = c20 / det, c21 / det, c22 / det


@jit
def _block(block_ptr, block_col, row, col):
    """Return the index of block (row, col), col <= row (binary search)."""
    lo, hi = block_ptr[row], block_ptr[row + 1] - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if block_col[mid] < col:
            lo = mid + 1
        else:
            hi = mid
    return lo


@jit
def reduced_blocks(u, v, w, g_c, g_p, d_u, d_v, cam, by_pt, pt_starts,
                   block_ptr, block_col, blocks, rhs, v_inv, t):
    """
    Write the damped reduced camera system: blocks, rhs, V^-1 and T.

    ``d_u`` (C, nc) and ``d_v`` (P, 3) are added to the diagonals of U and
    V (the damping, and 1 for the unknowns the gauge holds); observations
    are taken point by point (``by_pt``, ``pt_starts`` as schur.Pattern's);
    ``block_ptr`` / ``block_col`` list, per camera row, the sorted columns
    (<= the row, the diagonal included) of the blocks of S; ``blocks``
    (given zero) gets S's lower blocks, ``rhs`` ``-g_c + W V^-1 g_p``.
    """
    n_cam, nc = d_u.shape
    n_pts = d_v.shape[0]
    m_obs = cam.shape[0]
    vd = np.empty((3, 3))
    widest = 0
    for p in range(n_pts):
        hi = pt_starts[p + 1] if p + 1 < n_pts else m_obs
        widest = max(widest, hi - pt_starts[p])
    wt = np.empty((widest, 3, nc))     # the point's W_m^T, rows contiguous
    for c in range(n_cam):
        b = _block(block_ptr, block_col, c, c)
        for i in range(nc):
            rhs[c, i] = -g_c[c, i]
            for j in range(nc):
                blocks[b, i, j] = u[c, i, j]
            blocks[b, i, i] += d_u[c, i]
    for p in range(n_pts):
        lo = pt_starts[p]
        hi = pt_starts[p + 1] if p + 1 < n_pts else m_obs
        for i in range(3):
            for j in range(3):
                vd[i, j] = v[p, i, j]
            vd[i, i] += d_v[p, i]
        _inverse3(vd, v_inv[p])
        for k in range(lo, hi):
            a = by_pt[k]
            for i in range(nc):
                for j in range(3):
                    t[a, i, j] = w[a, i, 0] * v_inv[p, 0, j] + \
                        w[a, i, 1] * v_inv[p, 1, j] + \
                        w[a, i, 2] * v_inv[p, 2, j]
                    wt[k - lo, j, i] = w[a, i, j]
                rhs[cam[a], i] += t[a, i, 0] * g_p[p, 0] + \
                    t[a, i, 1] * g_p[p, 1] + t[a, i, 2] * g_p[p, 2]
        for k in range(lo, hi):
            a = by_pt[k]
            ca = cam[a]
            for k2 in range(lo, hi):
                cb = cam[by_pt[k2]]
                if cb > ca:
                    continue
                b = _block(block_ptr, block_col, ca, cb)
                w0, w1, w2 = wt[k2 - lo, 0], wt[k2 - lo, 1], wt[k2 - lo, 2]
                for i in range(nc):
                    t0, t1, t2 = t[a, i, 0], t[a, i, 1], t[a, i, 2]
                    row = blocks[b, i]
                    for j in range(nc):
                        row[j] -= t0 * w0[j] + t1 * w1[j] + t2 * w2[j]


@jit
def back_substitute(v_inv, w, g_p, d_cam, cam, by_pt, pt_starts, out):
    """Write the point steps ``-V^-1 (g_p + sum_m W_m^T dc_c(m))``."""
    n_pts = g_p.shape[0]
    m_obs = cam.shape[0]
    nc = d_cam.shape[1]
    acc = np.empty(3)
    for p in range(n_pts):
        for j in range(3):
            acc[j] = g_p[p, j]
        hi = pt_starts[p + 1] if p + 1 < n_pts else m_obs
        for k in range(pt_starts[p], hi):
            a = by_pt[k]
            c = cam[a]
            for j in range(3):
                s = 0.0
                for i in range(nc):
                    s += w[a, i, j] * d_cam[c, i]
                acc[j] += s
        for i in range(3):
            out[p, i] = -(v_inv[p, i, 0] * acc[0] + v_inv[p, i, 1] * acc[1]
                          + v_inv[p, i, 2] * acc[2])


@jit
def _triangular_solve(low, b):
    """Solve ``L L^T x = b`` in place for a lower-triangular L."""
    n = b.shape[0]
    for i in range(n):                     # L y = b
        acc = b[i]
        for k in range(i):
            acc -= low[i, k] * b[k]
        b[i] = acc / low[i, i]
    for i in range(n - 1, -1, -1):         # L^T x = y
        acc = b[i]
        for k in range(i + 1, n):
            acc -= low[k, i] * b[k]
        b[i] = acc / low[i, i]


@jit
def dense_trial(u, v, w, g_c, g_p, d_u, d_v, cam, pt, by_pt, pt_starts,
                block_ptr, block_col, block_row, rw, center, intr, points,
                columns, tmap, radius, obs, sign, offsets, new_rw,
                new_center, new_intr, new_points, res):
    """
    Run one LM trial with a dense S: solve, move, and return the new E.

    The composition of reduced_blocks, LAPACK's Cholesky of S (by
    np.linalg.cholesky), the step, back_substitute, update_state (with
    camera 1 put back at distance ``radius`` from camera 0 when radius >
    0: the paper gauge) and residuals; returns inf when S is not positive
    definite.  Twin: schur.ReducedSystem, its step, Model.update and
    Model.residuals in turn.
    """
    n_cam, nc = d_u.shape
    n = n_cam * nc
    blocks = np.zeros((block_col.shape[0], nc, nc))
    rhs = np.empty((n_cam, nc))
    v_inv = np.empty(v.shape)
    t = np.empty(w.shape)
    reduced_blocks(u, v, w, g_c, g_p, d_u, d_v, cam, by_pt, pt_starts,
                   block_ptr, block_col, blocks, rhs, v_inv, t)
    s = np.zeros((n, n))
    for b in range(block_col.shape[0]):
        r0, c0 = block_row[b] * nc, block_col[b] * nc
        for i in range(nc):
            for j in range(nc):
                s[r0 + i, c0 + j] = blocks[b, i, j]
                s[c0 + j, r0 + i] = blocks[b, i, j]
    try:
        low = np.linalg.cholesky(s)
    except Exception:                     # not positive definite
        return np.inf
    x = rhs.ravel().copy()
    _triangular_solve(low, x)
    d_cam = x.reshape(n_cam, nc)
    d_pt = np.empty(g_p.shape)
    back_substitute(v_inv, w, g_p, d_cam, cam, by_pt, pt_starts, d_pt)
    update_state(rw, center, intr, points, d_cam, d_pt, columns, tmap,
                 new_rw, new_center, new_intr, new_points)
    if radius > 0.0:
        bx = new_center[1, 0] - new_center[0, 0]
        by = new_center[1, 1] - new_center[0, 1]
        bz = new_center[1, 2] - new_center[0, 2]
        f = radius / math.sqrt(bx * bx + by * by + bz * bz)
        new_center[1, 0] = new_center[0, 0] + bx * f
        new_center[1, 1] = new_center[0, 1] + by * f
        new_center[1, 2] = new_center[0, 2] + bz * f
    residuals(new_rw, new_center, new_intr, new_points, cam, pt, obs, sign,
              offsets, res)
    cost = 0.0
    for m in range(res.shape[0]):
        cost += res[m, 0] * res[m, 0] + res[m, 1] * res[m, 1]
    return cost


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    from lie_registration.vision import kernels

    t0 = time.perf_counter()
    kernels.warm_up()
    rw, center, intr, points, cam, pt = kernels.toy_problem()
    by_pt, starts = np.array([0, 1, 2, 3]), np.array([0, 2])
    ptr, col, row = np.array([0, 1, 3]), np.array([0, 0, 1]), \
        np.array([0, 1, 1])
    for offsets in (np.zeros((0, 3)), np.zeros((4, 3))):
        for columns in (np.array([0, 1, 2]), np.array([], np.int64)):
            nc = 6 + len(columns)
            u = np.tile(np.eye(nc), (2, 1, 1))
            v = np.tile(np.eye(3), (2, 1, 1))
            w = np.zeros((4, nc, 3))
            g_c, g_p = np.zeros((2, nc)), np.zeros((2, 3))
            v_inv, d_cam = np.empty((2, 3, 3)), np.zeros((2, nc))
            reduced_blocks(u, v, w, g_c, g_p, np.ones((2, nc)),
                           np.ones((2, 3)), cam, by_pt, starts, ptr, col,
                           np.zeros((3, nc, nc)), np.empty((2, nc)), v_inv,
                           np.empty((4, nc, 3)))
            back_substitute(v_inv, w, g_p, d_cam, cam, by_pt, starts,
                            np.empty((2, 3)))
            dense_trial(u, v, w, g_c, g_p, np.ones((2, nc)),
                        np.ones((2, 3)), cam, pt, by_pt, starts, ptr, col,
                        row, rw, center, intr, points, columns, rw.copy(),
                        1.0, np.zeros((4, 2)), -1.0, offsets,
                        np.empty_like(rw), np.empty_like(center),
                        np.empty_like(intr), np.empty_like(points),
                        np.empty((4, 2)))
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"bundle-adjustment kernels ready in {warm_up():.2f} s")
