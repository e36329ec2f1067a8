"""
Compiled per-point kernels of the estimator (numba), each with a numpy twin.

The estimator's work per Levenberg-Marquardt step is one pass over the
point pairs; numpy makes it a dozen passes over (6, N) temporaries.  Each
kernel here fuses one such pass and sits beside the numpy function it
replaces, which stays callable and which the tests compare with (agreement
to 1e-12 on random inputs, test/project/test_kernel_twins.py):

* ``cost_derivatives``: J (N&K Eq. (9)), its exact gradient (Eqs. (19)-(21)
  with the dW/ds term) and the Gauss-Newton Hessian (Eqs. (23)-(31)) in
  normalized coordinates; twin: ``Problem.evaluate`` + ``Problem.gradient``
  + ``gauss_newton_hessian`` (problem.py).
* ``weighted_sums``: ``sum W_a`` and ``sum W_a (r'_a - s R r_a)``, the
  best translation at fixed (R, s); twin: ``Problem.best_translation``.

Both, and pair_kernels.point_gradients, get each pair's residual and
weight from one inlined kernel, ``_residual`` (Eqs. (7)-(8), with the one
singularity test ``SINGULAR``); pair_kernels.residuals runs it over all
pairs for its test against ``Problem.evaluate``.
Pairs are indices into whole clouds (``psi``, ``pti`` for the points,
``vsi``, ``vti`` for the covariances), so that the pipeline's pairs are
read where they lie and nothing is gathered per iteration.  The kernels of
the pairs' normalization, per-pair gradients and the gate are in
pair_kernels.py, the covariance checks' in check_kernels.py.

Compilation is cached on disk (``cache=True``, in ``__pycache__`` beside
this file or numba's user cache); ``warm_up()`` compiles or loads every
signature the package uses, so that the first real call is not the one that
pays (``python -m lie_registration.estimation.kernels`` does it at install,
the node at start).  ``LIE_REGISTRATION_KERNELS=numpy`` in the environment
(or ``ENABLED = False``) runs the numpy twins instead.
"""

import os
import time

import numpy as np

try:
    import numba
except ImportError:                 # pragma: no cover - numba is required
    numba = None

# Whether the compiled kernels run (else the numpy twins).
ENABLED = numba is not None and os.environ.get(
    "LIE_REGISTRATION_KERNELS", "numba").lower() != "numpy"

# Estimation problems with fewer pairs run the numpy twins: they cost well
# under a millisecond there, and they keep the earlier digits exactly (the
# kernels' summation order moves a converged GPS estimate by 1e-12 rad).
MIN_PAIRS = 32


def jit(function):
    """Compile with numba: cached on disk, no GIL, IEEE arithmetic."""
    if numba is None:               # pragma: no cover
        return function
    return numba.njit(cache=True, nogil=True, fastmath=False)(function)


@jit
def _cofactors(a, b, c, d, e, f):
    """Return the cofactors and the determinant of a symmetric 3x3."""
    ca = d * f - e * e
    cb = c * e - b * f
    cc = b * e - c * d
    det = a * ca + b * cb + c * cc
    return ca, cb, cc, a * f - c * c, b * c - a * e, a * d - b * b, det


@jit
def _rotated9(r00, r01, r02, r10, r11, r12, r20, r21, r22, v, i, scale):
    """
    Return the 6 entries (xx xy xz yy yz zz) of R (scale V_i) R^T.

    R comes as nine scalars, which the calling loop keeps in registers
    (read from an array inside the loop, they cost 50 % more).
    """
    v00 = v[i, 0, 0] * scale
    v01 = v[i, 0, 1] * scale
    v02 = v[i, 0, 2] * scale
    v10 = v[i, 1, 0] * scale
    v11 = v[i, 1, 1] * scale
    v12 = v[i, 1, 2] * scale
    v20 = v[i, 2, 0] * scale
    v21 = v[i, 2, 1] * scale
    v22 = v[i, 2, 2] * scale
    t00 = r00 * v00 + r01 * v10 + r02 * v20
    t01 = r00 * v01 + r01 * v11 + r02 * v21
    t02 = r00 * v02 + r01 * v12 + r02 * v22
    t10 = r10 * v00 + r11 * v10 + r12 * v20
    t11 = r10 * v01 + r11 * v11 + r12 * v21
    t12 = r10 * v02 + r11 * v12 + r12 * v22
    t20 = r20 * v00 + r21 * v10 + r22 * v20
    t21 = r20 * v01 + r21 * v11 + r22 * v21
    t22 = r20 * v02 + r21 * v12 + r22 * v22
    return (t00 * r00 + t01 * r01 + t02 * r02,
            t00 * r10 + t01 * r11 + t02 * r12,
            t00 * r20 + t01 * r21 + t02 * r22,
            t10 * r10 + t11 * r11 + t12 * r12,
            t10 * r20 + t11 * r21 + t12 * r22,
            t20 * r20 + t21 * r21 + t22 * r22)


# A pair's V = s^2 R V R^T + V' (Eq. (8)) counts as singular unless
# det V > SINGULAR tr(V)^3: free of the length unit (both sides scale as
# length^6), and the one test of every kernel and of the numpy twins.
SINGULAR = 1e-15


def regular(det, tr):
    """Whether V with this determinant and trace is invertible (numpy)."""
    return det > SINGULAR * tr ** 3


def _inline(function):
    """Compile for inlining into the calling kernel (numba IR level)."""
    if numba is None:               # pragma: no cover
        return function
    return numba.njit(inline="always", fastmath=False)(function)


@_inline
def _residual(rot9, s, tn3, c3, cp3, inv_l, l2, src, tgt, i, k, vs, vt, vi,
              vj):
    """
    One pair's residual and weight in normalized coordinates: the kernel.

    The pair is ``src[i]``, ``tgt[k]`` with ``vs[vi]``, ``vt[vj]``; ``r^ =
    (r - c) inv_l``, ``q = R r^``, ``e = r'^ - s q - t^`` (Eq. (7)), ``M =
    R V R^T``, ``W = (s^2 M + V')^-1`` (Eq. (8), covariances times ``l2 =
    inv_l^2``), ``u = W e``.  Returns (regular, q, e, M, W, u) as 22
    scalars (M and W as xx xy xz yy yz zz); W and u are meaningless when
    not regular.  Inlined, so the caller's loop keeps them in registers.
    """
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot9
    t0, t1, t2 = tn3
    x0 = (src[i, 0] - c3[0]) * inv_l
    x1 = (src[i, 1] - c3[1]) * inv_l
    x2 = (src[i, 2] - c3[2]) * inv_l
    q0 = r00 * x0 + r01 * x1 + r02 * x2
    q1 = r10 * x0 + r11 * x1 + r12 * x2
    q2 = r20 * x0 + r21 * x1 + r22 * x2
    e0 = (tgt[k, 0] - cp3[0]) * inv_l - s * q0 - t0
    e1 = (tgt[k, 1] - cp3[1]) * inv_l - s * q1 - t1
    e2 = (tgt[k, 2] - cp3[2]) * inv_l - s * q2 - t2
    ma, mb, mc, md, me, mf = _rotated9(
        r00, r01, r02, r10, r11, r12, r20, r21, r22, vs, vi, l2)
    s2 = s * s
    a = s2 * ma + vt[vj, 0, 0] * l2
    b = s2 * mb + vt[vj, 0, 1] * l2
    cc = s2 * mc + vt[vj, 0, 2] * l2
    d = s2 * md + vt[vj, 1, 1] * l2
    e = s2 * me + vt[vj, 1, 2] * l2
    f = s2 * mf + vt[vj, 2, 2] * l2
    wa, wb, wc, wd, we, wf, det = _cofactors(a, b, cc, d, e, f)
    tr = a + d + f
    ok = det > SINGULAR * (tr * tr * tr)
    inv = 1.0 / (det if det > 0 else 1.0)
    wa *= inv
    wb *= inv
    wc *= inv
    wd *= inv
    we *= inv
    wf *= inv
    u0 = wa * e0 + wb * e1 + wc * e2
    u1 = wb * e0 + wd * e1 + we * e2
    u2 = wc * e0 + we * e1 + wf * e2
    return (ok, q0, q1, q2, e0, e1, e2, ma, mb, mc, md, me, mf,
            wa, wb, wc, wd, we, wf, u0, u1, u2)


@_inline
def _pair_gradient(ma, mb, mc, md, me, mf, q0, q1, q2, u0, u1, u2, s):
    """Return u x (q + s m), Eq. (19) / s, and q.u + s u.m, Eq. (21)."""
    m0 = ma * u0 + mb * u1 + mc * u2
    m1 = mb * u0 + md * u1 + me * u2
    m2 = mc * u0 + me * u1 + mf * u2
    y0 = q0 + s * m0
    y1 = q1 + s * m1
    y2 = q2 + s * m2
    return (u1 * y2 - u2 * y1, u2 * y0 - u0 * y2, u0 * y1 - u1 * y0,
            q0 * u0 + q1 * u1 + q2 * u2 + s * (u0 * m0 + u1 * m1 + u2 * m2))


@jit
def _cost_derivatives(rot9, tn3, s, src, tgt, c3, cp3, inv_l, l2, vs, vt,
                      psi, pti, vsi, vti, derivatives):
    # Scalars only inside the loop (R, t, c as tuples, _residual inlined):
    # stores into arrays would make LLVM reload every input after each
    # point (it cannot rule out aliasing).
    s2 = s * s
    cost = wtrace = 0.0
    g0 = g1 = g2 = g3 = g4 = g5 = g6 = 0.0
    # H blocks: ww (6 unique), wt (9), ws (3), tt (6), ts (3), ss (1).
    hw00 = hw01 = hw02 = hw11 = hw12 = hw22 = 0.0
    hx00 = hx01 = hx02 = hx10 = hx11 = hx12 = hx20 = hx21 = hx22 = 0.0
    hs0 = hs1 = hs2 = 0.0
    ht00 = ht01 = ht02 = ht11 = ht12 = ht22 = 0.0
    hq0 = hq1 = hq2 = 0.0
    hss = 0.0
    for p in range(psi.shape[0]):
        (ok, q0, q1, q2, e0, e1, e2, ma, mb, mc, md, me, mf, wa, wb, wc, wd,
         we, wf, u0, u1, u2) = _residual(rot9, s, tn3, c3, cp3, inv_l, l2,
                                         src, tgt, psi[p], pti[p], vs, vt,
                                         vsi[p], vti[p])
        if not ok:
            return p, 0.0, np.zeros(7), np.zeros((7, 7)), 0.0
        cost += e0 * u0 + e1 * u1 + e2 * u2       # Eq. (9), times 2
        wtrace += wa + wd + wf
        if not derivatives:
            continue
        r0, r1, r2, d6 = _pair_gradient(ma, mb, mc, md, me, mf, q0, q1,
                                        q2, u0, u1, u2, s)
        g0 += r0
        g1 += r1
        g2 += r2
        g3 -= u0                                    # Eq. (20)
        g4 -= u1
        g5 -= u2
        g6 -= d6
        # H = sum J^T W J, J = [s A, -I, -q], A = [q]x (Eqs. (23)-(31));
        # X = W A column by column, then A^T X, -X^T, q x Wq, W, Wq, qWq.
        xa0 = wb * q2 - wc * q1
        xa1 = wd * q2 - we * q1
        xa2 = we * q2 - wf * q1
        xb0 = wc * q0 - wa * q2
        xb1 = we * q0 - wb * q2
        xb2 = wf * q0 - wc * q2
        xc0 = wa * q1 - wb * q0
        xc1 = wb * q1 - wd * q0
        xc2 = wc * q1 - we * q0
        hw00 += q2 * xa1 - q1 * xa2
        hw01 += q2 * xb1 - q1 * xb2
        hw02 += q2 * xc1 - q1 * xc2
        hw11 += q0 * xb2 - q2 * xb0
        hw12 += q0 * xc2 - q2 * xc0
        hw22 += q1 * xc0 - q0 * xc1
        hx00 -= xa0
        hx01 -= xa1
        hx02 -= xa2
        hx10 -= xb0
        hx11 -= xb1
        hx12 -= xb2
        hx20 -= xc0
        hx21 -= xc1
        hx22 -= xc2
        k0 = wa * q0 + wb * q1 + wc * q2
        k1 = wb * q0 + wd * q1 + we * q2
        k2 = wc * q0 + we * q1 + wf * q2
        hs0 += q1 * k2 - q2 * k1
        hs1 += q2 * k0 - q0 * k2
        hs2 += q0 * k1 - q1 * k0
        ht00 += wa
        ht01 += wb
        ht02 += wc
        ht11 += wd
        ht12 += we
        ht22 += wf
        hq0 += k0
        hq1 += k1
        hq2 += k2
        hss += q0 * k0 + q1 * k1 + q2 * k2
    grad = np.array([s * g0, s * g1, s * g2, g3, g4, g5, g6])
    h = np.empty((7, 7))
    block = ((hw00, hw01, hw02), (hw01, hw11, hw12), (hw02, hw12, hw22))
    cross = ((hx00, hx01, hx02), (hx10, hx11, hx12), (hx20, hx21, hx22))
    tt = ((ht00, ht01, ht02), (ht01, ht11, ht12), (ht02, ht12, ht22))
    ws = (hs0, hs1, hs2)
    ts = (hq0, hq1, hq2)
    for i in range(3):
        for k in range(3):
            h[i, k] = s2 * block[i][k]
            h[i, 3 + k] = h[3 + k, i] = s * cross[i][k]
            h[3 + i, 3 + k] = tt[i][k]
        h[i, 6] = h[6, i] = s * ws[i]
        h[3 + i, 6] = h[6, 3 + i] = ts[i]
    h[6, 6] = hss
    return -1, 0.5 * cost, grad, h, wtrace


def cost_derivatives(rot, tn, s, src, tgt, c, cp, inv_l, vs, vt, vsi=None,
                     vti=None, derivatives=True, psi=None, pti=None):
    """
    J, its exact gradient, the Gauss-Newton H and sum of tr W, in one pass.

    The points as given, ``src`` and ``tgt`` (N, 3), are normalized on the
    fly, ``r^ = (r - c) inv_l``, ``r'^ = (r' - c') inv_l`` (problem.py
    Problem), and the covariances scaled by ``inv_l^2``: point a has
    ``vs[vsi[a]]`` and ``vt[vti[a]]`` (the pipeline passes whole clouds'
    covariances and its pairs, nothing gathered); without indices ``vs``
    and ``vt`` are (N, 3, 3), one per point, or (1, 3, 3), one for all.  At
    ``(rot, tn, s)`` returns ``(bad, cost, gradient (7,), hessian (7, 7),
    sum_a tr W_a)`` in (w, t^, s).  ``bad`` is -1, or the index of the
    first point whose ``s^2 R V R^T + V'`` is singular (the other values
    are then meaningless).  ``derivatives=False``: J and sum tr W only
    (gradient and H come back zero), 40 % less work.  ``psi``, ``pti``:
    pair a is the points ``src[psi[a]]``, ``tgt[pti[a]]`` of whole clouds
    (None: ``src[a]``, ``tgt[a]``).
    """
    psi, pti, n = _points(psi, pti, src)
    return _cost_derivatives(
        _t9(rot), _t3(tn), float(s), _c(src), _c(tgt), _t3(c), _t3(cp),
        float(inv_l), float(inv_l) ** 2, _c(vs), _c(vt), psi, pti,
        _index(vsi, vs, n), _index(vti, vt, n), bool(derivatives))


@jit
def _weighted_sums(rot9, s, src, tgt, c3, cp3, inv_l, l2, vs, vt, psi, pti,
                   vsi, vti):
    sa = sb = sc = sd = se = sf = 0.0
    h0 = h1 = h2 = 0.0
    zero = (0.0, 0.0, 0.0)          # t^ = 0: e is r'^ - s R r^
    for p in range(psi.shape[0]):
        r = _residual(rot9, s, zero, c3, cp3, inv_l, l2, src, tgt, psi[p],
                      pti[p], vs, vt, vsi[p], vti[p])
        if not r[0]:
            return p, np.zeros(6), np.zeros(3)
        sa += r[13]
        sb += r[14]
        sc += r[15]
        sd += r[16]
        se += r[17]
        sf += r[18]
        h0 += r[19]
        h1 += r[20]
        h2 += r[21]
    return -1, np.array([sa, sb, sc, sd, se, sf]), np.array([h0, h1, h2])


def weighted_sums(rot, s, src, tgt, c, cp, inv_l, vs, vt, vsi=None,
                  vti=None, psi=None, pti=None):
    """
    Return ``(bad, sum W_a as 6 entries, sum W_a (r'^_a - s R r^_a))``.

    ``W_a = (s^2 R V0[r_a] R^T + V0[r'_a])^-1`` in normalized coordinates;
    arguments as for ``cost_derivatives``.  ``bad`` is -1, or the first
    point whose matrix is singular (SINGULAR).
    """
    psi, pti, n = _points(psi, pti, src)
    return _weighted_sums(_t9(rot), float(s), _c(src), _c(tgt), _t3(c),
                          _t3(cp), float(inv_l), float(inv_l) ** 2, _c(vs),
                          _c(vt), psi, pti, _index(vsi, vs, n),
                          _index(vti, vt, n))


def _points(psi, pti, src):
    """Point indices of the pairs (None: pair a is point a) and their count."""
    if psi is None:
        n = len(src)
        a = np.arange(n, dtype=np.int64)
        return a, a, n
    return _ci(psi), _ci(pti), len(psi)


def _index(index, covs, n):
    """Covariance index per point: as given, 0 for a shared one, or a."""
    if index is not None:
        return _ci(index)
    if len(covs) == 1:
        return np.zeros(n, dtype=np.int64)
    return np.arange(n, dtype=np.int64)


def _t9(rot):
    """Return R as nine floats (a kernel keeps a tuple in registers)."""
    r = np.asarray(rot, dtype=np.float64)
    return tuple(float(x) for x in r.ravel())


def _t3(v):
    """Return a 3-vector as a tuple of floats."""
    return tuple(float(x) for x in np.asarray(v, dtype=np.float64))


def _c(x):
    return np.ascontiguousarray(x, dtype=np.float64)


def _ci(x):
    return np.ascontiguousarray(x, dtype=np.int64)


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    t0 = time.perf_counter()
    if numba is None:               # pragma: no cover
        return 0.0
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    c, rot = np.zeros(3), np.eye(3)
    for covs in (np.eye(3)[None], np.tile(np.eye(3), (4, 1, 1))):
        cost_derivatives(rot, c, 1.0, a, b, c, c, 1.0, covs, covs)
        weighted_sums(rot, 1.0, a, b, c, c, 1.0, covs, covs)
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"estimation kernels ready in {warm_up():.2f} s")
