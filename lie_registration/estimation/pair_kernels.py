"""
Compiled kernels over index pairs into two clouds (numba), with numpy twins.

A pair a is the source point ``src[psi[a]]`` and the target point
``tgt[pti[a]]``, with the covariances ``vs[vsi[a]]`` and ``vt[vti[a]]``:
whole clouds' arrays are read where they lie, nothing is gathered (the
pipeline's pairs change every iteration; copying their points and
covariances cost more than the passes themselves).  As in kernels.py, each
kernel sits beside the numpy function it replaces and the tests compare the
two (test/project/test_kernel_twins.py):

* ``pair_moments``: the centroids of the paired points and the source's
  spread about its own, the normalization of problem.Problem; twin:
  ``sym3.centroid`` and a sum of squares on the gathered points.
* ``residuals``: each pair's residual and weight from kernels._residual,
  the one pair kernel the estimator's passes inline; twin:
  ``Problem.evaluate``.
* ``point_gradients``: the per-pair gradients ``dJ_a/d(w, t^, s)`` (N&K
  Eqs. (19)-(21) with the dW/ds term; the pair's residual and weight from
  kernels._residual) in normalized coordinates, one column
  a pair or summed by group (the sandwich's cells, a finite difference's
  two pair sets; registration/uncertainty.py); twin:
  ``sandwich.point_gradients`` on ``Problem.evaluate`` and ``np.bincount``.
* ``gate_pairs``: the chi-square gate: the pairs whose ``e^T (s^2 R V R^T
  + V')^-1 e`` is within a limit, the source already mapped, and the sums
  of W and W e over them (the best translation at the gate's R and s, in
  the same pass); twin: ``correspondence.pair_distances`` and
  ``translation_sums_numpy``.
"""

import numpy as np

from lie_registration.estimation.kernels import (_c, _ci, _cofactors, _index,
                                                 _pair_gradient, _points,
                                                 _residual, _rotated9, _t3,
                                                 _t9, jit)


@jit
def _pair_moments(src, tgt, psi, pti, centre):
    n = psi.shape[0]
    a0 = a1 = a2 = b0 = b1 = b2 = 0.0
    if centre:
        for p in range(n):
            i = psi[p]
            k = pti[p]
            a0 += src[i, 0]
            a1 += src[i, 1]
            a2 += src[i, 2]
            b0 += tgt[k, 0]
            b1 += tgt[k, 1]
            b2 += tgt[k, 2]
        a0, a1, a2 = a0 / n, a1 / n, a2 / n
        b0, b1, b2 = b0 / n, b1 / n, b2 / n
    spread = 0.0
    for p in range(n):
        i = psi[p]
        d0 = src[i, 0] - a0
        d1 = src[i, 1] - a1
        d2 = src[i, 2] - a2
        spread += d0 * d0 + d1 * d1 + d2 * d2
    return np.array([a0, a1, a2]), np.array([b0, b1, b2]), spread


def pair_moments(src, tgt, psi, pti, centre: bool = True):
    """
    Return (c, c', sum_a |src[psi[a]] - c|^2) of the pairs (psi, pti).

    ``c`` and ``c'`` are the means of the paired source and target points
    (zero without ``centre``).  Sums in pair order; the numpy twin sums
    pairwise, which differs in the last digits.
    """
    return _pair_moments(_c(src), _c(tgt), _ci(psi), _ci(pti), bool(centre))


@jit
def _residuals(rot9, s, tn3, c3, cp3, inv_l, l2, src, tgt, vs, vt, psi, pti,
               vsi, vti):
    n = psi.shape[0]
    out = np.empty((22, n))
    for p in range(n):
        (ok, q0, q1, q2, e0, e1, e2, ma, mb, mc, md, me, mf, wa, wb, wc, wd,
         we, wf, u0, u1, u2) = _residual(rot9, s, tn3, c3, cp3, inv_l, l2,
                                         src, tgt, psi[p], pti[p], vs, vt,
                                         vsi[p], vti[p])
        row = (1.0 if ok else 0.0, q0, q1, q2, e0, e1, e2, ma, mb, mc, md,
               me, mf, wa, wb, wc, wd, we, wf, u0, u1, u2)
        for j in range(22):
            out[j, p] = row[j]
    return out


def residuals(rot, tn, s, src, tgt, c, cp, inv_l, vs, vt, vsi=None,
              vti=None, psi=None, pti=None):
    """
    Return (regular (N,), q, e, u (3, N), M, W (6, N)) of every pair.

    kernels._residual, which kernels.cost_derivatives, weighted_sums and
    point_gradients inline, run over all pairs (arguments as for
    kernels.cost_derivatives); twin: ``Problem.evaluate``.
    """
    psi, pti, n = _points(psi, pti, src)
    out = _residuals(_t9(rot), float(s), _t3(tn), _t3(c), _t3(cp),
                     float(inv_l), float(inv_l) ** 2, _c(src), _c(tgt),
                     _c(vs), _c(vt), psi, pti, _index(vsi, vs, n),
                     _index(vti, vt, n))
    return out[0] > 0.5, out[1:4], out[4:7], out[19:22], out[7:13], \
        out[13:19]


@jit
def _point_gradients(rot9, tn3, s, src, tgt, c3, cp3, inv_l, l2, vs, vt, psi,
                     pti, vsi, vti, groups, count):
    out = np.zeros((7, count))
    for p in range(psi.shape[0]):
        (ok, q0, q1, q2, e0, e1, e2, ma, mb, mc, md, me, mf, wa, wb, wc, wd,
         we, wf, u0, u1, u2) = _residual(rot9, s, tn3, c3, cp3, inv_l, l2,
                                         src, tgt, psi[p], pti[p], vs, vt,
                                         vsi[p], vti[p])
        if not ok:
            return p, out
        r0, r1, r2, d6 = _pair_gradient(ma, mb, mc, md, me, mf, q0, q1,
                                        q2, u0, u1, u2, s)
        g = groups[p]
        out[0, g] += s * r0
        out[1, g] += s * r1
        out[2, g] += s * r2
        out[3, g] -= u0
        out[4, g] -= u1
        out[5, g] -= u2
        out[6, g] -= d6
    return -1, out


def point_gradients(rot, tn, s, src, tgt, c, cp, inv_l, vs, vt, vsi=None,
                    vti=None, psi=None, pti=None, groups=None, count=0):
    """
    Return ``(bad, (7, K) gradients dJ_a / d(w, t^, s))``, per pair or group.

    The terms of kernels.cost_derivatives' gradient before the sum over the
    pairs (arguments as there).  ``groups`` None: one column a pair (K =
    N); else ``groups[a]`` in [0, count) says which of K = ``count``
    columns pair a is added to.  ``bad`` as in cost_derivatives.
    """
    psi, pti, n = _points(psi, pti, src)
    if groups is None:
        groups, count = np.arange(n, dtype=np.int64), n
    return _point_gradients(
        _t9(rot), _t3(tn), float(s), _c(src), _c(tgt), _t3(c), _t3(cp),
        float(inv_l), float(inv_l) ** 2, _c(vs), _c(vt), psi, pti,
        _index(vsi, vs, n), _index(vti, vt, n), _ci(groups), int(count))


@jit
def _gate_pairs(mapped, target, si, ti, src_cov, tgt_cov, rot, s, limit):
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    n = si.shape[0]
    keep = np.empty(n, dtype=np.bool_)
    s2 = s * s
    sa = sb = sc = sd = se = sf = 0.0
    h0 = h1 = h2 = 0.0
    for p in range(n):
        i = si[p]
        k = ti[p]
        m = _rotated9(r00, r01, r02, r10, r11, r12, r20, r21, r22, src_cov,
                      i, 1.0)
        wa, wb, wc, wd, we, wf, det = _cofactors(
            s2 * m[0] + tgt_cov[k, 0, 0], s2 * m[1] + tgt_cov[k, 0, 1],
            s2 * m[2] + tgt_cov[k, 0, 2], s2 * m[3] + tgt_cov[k, 1, 1],
            s2 * m[4] + tgt_cov[k, 1, 2], s2 * m[5] + tgt_cov[k, 2, 2])
        if not det > 0:             # d^2 = inf, as the twin's
            keep[p] = np.inf <= limit
            continue
        inv = 1.0 / det
        e0 = target[k, 0] - mapped[i, 0]
        e1 = target[k, 1] - mapped[i, 1]
        e2 = target[k, 2] - mapped[i, 2]
        u0 = wa * inv * e0 + wb * inv * e1 + wc * inv * e2
        u1 = wb * inv * e0 + wd * inv * e1 + we * inv * e2
        u2 = wc * inv * e0 + we * inv * e1 + wf * inv * e2
        keep[p] = e0 * u0 + e1 * u1 + e2 * u2 <= limit
        if keep[p]:
            sa += wa * inv
            sb += wb * inv
            sc += wc * inv
            sd += wd * inv
            se += we * inv
            sf += wf * inv
            h0 += u0
            h1 += u1
            h2 += u2
    return keep, np.array([sa, sb, sc, sd, se, sf]), np.array([h0, h1, h2])


def gate_pairs(mapped, target, si, ti, src_cov, tgt_cov, rot, s,
               limit: float):
    """
    Return the pairs (i, k) = (si, ti) with ``e^T V^-1 e <= limit``.

    ``e = target[k] - mapped[i]`` with ``mapped`` the source points already
    mapped by (R, t, s), ``V = s^2 R V_i R^T + V'_k`` from the (N, 3, 3)
    covariances (only the upper triangle of ``V'`` is read).  A pair whose
    V has no positive determinant has d^2 = inf.  Returns (mask, sum W,
    sum W e) with ``W = V^-1`` (6 entries, xx xy xz yy yz zz) over the
    pairs kept that have a W: the best translation at (R, s) is then ``t
    + (sum W)^-1 sum W e``.
    """
    return _gate_pairs(_c(mapped), _c(target), _ci(si), _ci(ti), _c(src_cov),
                       _c(tgt_cov), _c(rot), float(s), float(limit))


def translation_sums_numpy(mapped, target, si, ti, src_cov, tgt_cov, rot,
                           s):
    """Numpy twin of gate_pairs' sums: (sum W, sum W e) over the pairs."""
    v = s * s * np.einsum("ij,njk,lk->nil", rot, src_cov[si], rot) + \
        tgt_cov[ti]
    w = np.linalg.inv(v)
    e = target[ti] - mapped[si]
    total = w.sum(axis=0)
    return total[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]], \
        np.einsum("nij,nj->i", w, e)


def warm_up() -> None:
    """Compile (or load from the disk cache) every kernel."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    c, rot, idx = np.zeros(3), np.eye(3), np.arange(4)
    residuals(rot, c, 1.0, a, b, c, c, 1.0, np.eye(3)[None], np.eye(3)[None])
    for centre in (True, False):
        pair_moments(a, b, idx, idx, centre)
    for covs in (np.eye(3)[None], np.tile(np.eye(3), (4, 1, 1))):
        point_gradients(rot, c, 1.0, a, b, c, c, 1.0, covs, covs)
    covs = np.tile(np.eye(3), (4, 1, 1))
    gate_pairs(a, b, idx, idx, covs, covs, rot, 1.0, 1.0)
