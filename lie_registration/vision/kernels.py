"""
Compiled kernels of bundle adjustment (numba), each with a numpy twin.

Each LM step of bundle.py is a few passes over the observations; numpy
makes each pass a dozen calls on (M, 2, 9) temporaries, and on small
problems (3-30 cameras) the calls' overhead, not the arithmetic, is the
time.  Each kernel fuses one pass:

* ``residuals``: predicted minus observed pixels; twin:
  ``cameras.project`` (bundle_model.Model.residuals).
* ``normal_equations``: the Jacobians of cameras.py with the gauge's
  column maps, and their products ``U = sum J_c^T J_c``, ``V``,
  ``W_m = J_c^T J_p``, ``g_c``, ``g_p`` (Eqs. (10.86)-(10.87)); twin:
  ``cameras.jacobians`` + ``schur.normal_equations``.
* ``update_state``: rotations ``Rw <- Rw exp(-[dw]x)`` (so3.exp's
  formula and small-angle branch, so3.exp_entries compiled), centres,
  intrinsics and points; twin: ``bundle_model.Model.update``.

schur_kernels.py holds the reduced camera system's kernels.
As in estimation/kernels.py: cached on disk, ``warm_up()`` compiles or
loads them, ``LIE_REGISTRATION_KERNELS=numpy`` selects the twins, and
test/vision/test_kernels.py compares each kernel with its twin.
"""

import time

import numpy as np

from lie_registration.estimation import kernels as _estimation_kernels
from lie_registration.estimation.kernels import jit
from lie_registration.estimation.so3 import exp_entries

_exp_entries = jit(exp_entries)


def enabled() -> bool:
    """Return whether the compiled kernels run (one switch for the package)."""
    return _estimation_kernels.ENABLED


@jit
def _camera_point(rw, center, points, offsets, c, p, m):
    """Return P = Rw (X - t) + offset of observation m."""
    dx = points[p, 0] - center[c, 0]
    dy = points[p, 1] - center[c, 1]
    dz = points[p, 2] - center[c, 2]
    px = rw[c, 0, 0] * dx + rw[c, 0, 1] * dy + rw[c, 0, 2] * dz
    py = rw[c, 1, 0] * dx + rw[c, 1, 1] * dy + rw[c, 1, 2] * dz
    pz = rw[c, 2, 0] * dx + rw[c, 2, 1] * dy + rw[c, 2, 2] * dz
    if offsets.shape[0]:
        px += offsets[m, 0]
        py += offsets[m, 1]
        pz += offsets[m, 2]
    return px, py, pz, dx, dy, dz


@jit
def residuals(rw, center, intr, points, cam, pt, obs, sign, offsets, out):
    """Write predicted minus observed pixels into out (M, 2)."""
    m_obs = cam.shape[0]
    for m in range(m_obs):
        c, p = cam[m], pt[m]
        px, py, pz, _, _, _ = _camera_point(rw, center, points, offsets,
                                            c, p, m)
        inv_z = 1.0 / pz
        u = sign * px * inv_z
        v = sign * py * inv_z
        r2 = u * u + v * v
        scale = intr[c, 0] * (1.0 + r2 * (intr[c, 1] + intr[c, 2] * r2))
        out[m, 0] = scale * u + intr[c, 3] - obs[m, 0]
        out[m, 1] = scale * v + intr[c, 4] - obs[m, 1]


@jit
def normal_equations(rw, center, intr, points, cam, pt, res, sign, offsets,
                     columns, tmap, free, u, v, w, g_c, g_p):
    """
    Add U, V, W, g_c, g_p (schur.Normal's fields; zeros given) in one pass.

    ``columns``: the intrinsic unknowns as columns of ``intr`` (0 focal,
    1 k1, 2 k2, 3 and 4 the principal point); ``tmap`` (C, 3, 3): each
    camera's translation unknowns to its centre (the paper gauge's tangent
    basis for camera 1, else I); ``free`` (C, nc): 0 where the gauge holds
    an unknown (its Jacobian column is zeroed).
    """
    n_cam, nc = free.shape
    n_pts = v.shape[0]
    m_obs = cam.shape[0]
    jc = np.empty((2, nc))
    jp = np.empty((2, 3))
    jt = np.empty((2, 3))
    for m in range(m_obs):
        c, p = cam[m], pt[m]
        px, py, pz, dx, dy, dz = _camera_point(rw, center, points, offsets,
                                               c, p, m)
        f, k1, k2 = intr[c, 0], intr[c, 1], intr[c, 2]
        inv_z = 1.0 / pz
        uu = sign * px * inv_z
        vv = sign * py * inv_z
        r2 = uu * uu + vv * vv
        radial = 1.0 + r2 * (k1 + k2 * r2)
        slope = f * 2.0 * (k1 + 2.0 * k2 * r2)
        # dx/dp = f radial I + f slope p p^T; dp/dP = s / Z [I, -p_xy/Z].
        a00 = slope * uu * uu + f * radial
        a01 = slope * uu * vv
        a11 = slope * vv * vv + f * radial
        sz = sign * inv_z
        cz0 = -sign * px * inv_z * inv_z
        cz1 = -sign * py * inv_z * inv_z
        b00, b01, b02 = a00 * sz, a01 * sz, a00 * cz0 + a01 * cz1
        b10, b11, b12 = a01 * sz, a11 * sz, a01 * cz0 + a11 * cz1
        for i in range(3):                     # dx/dX = (dx/dP) Rw
            jp[0, i] = b00 * rw[c, 0, i] + b01 * rw[c, 1, i] + \
                b02 * rw[c, 2, i]
            jp[1, i] = b10 * rw[c, 0, i] + b11 * rw[c, 1, i] + \
                b12 * rw[c, 2, i]
        for r in range(2):                     # dx/dw = (dx/dX) [X - t]x
            jc[r, 0] = jp[r, 1] * dz - jp[r, 2] * dy
            jc[r, 1] = jp[r, 2] * dx - jp[r, 0] * dz
            jc[r, 2] = jp[r, 0] * dy - jp[r, 1] * dx
            for i in range(3):                 # dx/dt = -dx/dX, mapped
                jt[r, i] = -jp[r, i]
            for i in range(3):
                jc[r, 3 + i] = jt[r, 0] * tmap[c, 0, i] + \
                    jt[r, 1] * tmap[c, 1, i] + jt[r, 2] * tmap[c, 2, i]
        for k in range(columns.shape[0]):
            col = columns[k]
            if col == 0:
                jc[0, 6 + k] = radial * uu
                jc[1, 6 + k] = radial * vv
            elif col == 1:
                jc[0, 6 + k] = f * r2 * uu
                jc[1, 6 + k] = f * r2 * vv
            elif col == 2:
                jc[0, 6 + k] = f * r2 * r2 * uu
                jc[1, 6 + k] = f * r2 * r2 * vv
            else:
                jc[0, 6 + k] = 1.0 if col == 3 else 0.0
                jc[1, 6 + k] = 0.0 if col == 3 else 1.0
        for i in range(nc):
            jc[0, i] *= free[c, i]
            jc[1, i] *= free[c, i]
        e0, e1 = res[m, 0], res[m, 1]
        for i in range(nc):
            g_c[c, i] += jc[0, i] * e0 + jc[1, i] * e1
            for j in range(i, nc):
                u[c, i, j] += jc[0, i] * jc[0, j] + jc[1, i] * jc[1, j]
            for j in range(3):
                w[m, i, j] = jc[0, i] * jp[0, j] + jc[1, i] * jp[1, j]
        for i in range(3):
            g_p[p, i] += jp[0, i] * e0 + jp[1, i] * e1
            for j in range(i, 3):
                v[p, i, j] += jp[0, i] * jp[0, j] + jp[1, i] * jp[1, j]
    for c in range(n_cam):
        for i in range(nc):
            for j in range(i):
                u[c, i, j] = u[c, j, i]
    for p in range(n_pts):
        for i in range(3):
            for j in range(i):
                v[p, i, j] = v[p, j, i]


@jit
def update_state(rw, center, intr, points, d_cam, d_pt, columns, tmap,
                 new_rw, new_center, new_intr, new_points):
    """Write (Rw, centres, intrinsics, points) moved by a step."""
    n_cam = rw.shape[0]
    e = np.empty((3, 3))
    for c in range(n_cam):
        # exp(-[dw]x): so3.exp's Rodrigues formula and branch, compiled.
        (e[0, 0], e[0, 1], e[0, 2], e[1, 0], e[1, 1], e[1, 2], e[2, 0],
         e[2, 1], e[2, 2]) = _exp_entries(-d_cam[c, 0], -d_cam[c, 1],
                                          -d_cam[c, 2])
        for i in range(3):
            for j in range(3):
                new_rw[c, i, j] = rw[c, i, 0] * e[0, j] + \
                    rw[c, i, 1] * e[1, j] + rw[c, i, 2] * e[2, j]
            new_center[c, i] = center[c, i] + tmap[c, i, 0] * d_cam[c, 3] \
                + tmap[c, i, 1] * d_cam[c, 4] + tmap[c, i, 2] * d_cam[c, 5]
        for k in range(intr.shape[1]):
            new_intr[c, k] = intr[c, k]
        for k in range(columns.shape[0]):
            new_intr[c, columns[k]] += d_cam[c, 6 + k]
    for p in range(points.shape[0]):
        for i in range(3):
            new_points[p, i] = points[p, i] + d_pt[p, i]


def toy_problem():
    """Return two cameras, two points, four observations: for warm-ups."""
    rw = np.tile(np.eye(3), (2, 1, 1))
    center = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    intr = np.tile([500.0, 0.0, 0.0, 0.0, 0.0], (2, 1))
    points = np.array([[0.1, 0.2, -5.0], [-0.3, 0.1, -6.0]])
    return rw, center, intr, points, np.array([0, 1, 0, 1]), \
        np.array([0, 0, 1, 1])


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    t0 = time.perf_counter()
    rw, center, intr, points, cam, pt = toy_problem()
    res = np.zeros((4, 2))
    for offsets in (np.zeros((0, 3)), np.zeros((4, 3))):
        residuals(rw, center, intr, points, cam, pt, res.copy(), -1.0,
                  offsets, res)
        for columns in (np.array([0, 1, 2]), np.array([], np.int64)):
            nc = 6 + len(columns)
            normal_equations(rw, center, intr, points, cam, pt, res, -1.0,
                             offsets, columns, rw.copy(), np.ones((2, nc)),
                             np.zeros((2, nc, nc)), np.zeros((2, 3, 3)),
                             np.empty((4, nc, 3)), np.zeros((2, nc)),
                             np.zeros((2, 3)))
            update_state(rw, center, intr, points, np.zeros((2, nc)),
                         np.zeros((2, 3)), columns, rw.copy(),
                         np.empty_like(rw), np.empty_like(center),
                         np.empty_like(intr), np.empty_like(points))
    return time.perf_counter() - t0


if __name__ == "__main__":
    print(f"camera kernels ready in {warm_up():.2f} s")
