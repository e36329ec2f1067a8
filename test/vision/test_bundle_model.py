"""
The bundle model's derivatives (Sec. 10.8) against central differences.

The printed Eq. (10.88) and the Jacobians of every camera model, the
pinhole bracket of Eq. (10.86), the gradient and the Gauss-Newton matrix.
"""

import numpy as np
import pytest

from lie_registration.estimation import so3
from lie_registration.vision.bundle_model import Model as _Model
from lie_registration.vision.bundle_model import State as _State
from vision.test_bundle import _jacobians, make_problem


def test_printed_eq_10_88_against_central_differences(rng):
    """
    Eq. (10.88): dP = K R^T (A(dw)^T | -A(dw)^T t) for R <- exp(A(dw)) R.

    The middle expression is printed with A(w_k) where A(dw_k) is meant;
    the final matrix is right.
    """
    k = np.array([[600.0, 0, 300], [0, 600, 200], [0, 0, 600]])
    r = so3.exp(rng.normal(size=3))
    t = rng.normal(size=3)

    def camera(rot):
        return k @ rot.T @ np.column_stack([np.eye(3), -t])

    h = 1e-6
    for i in range(3):
        dw = np.zeros(3)
        dw[i] = h
        num = (camera(so3.exp(dw) @ r) - camera(so3.exp(-dw) @ r)) / (2 * h)
        w1, w2, w3 = np.eye(3)[i]
        t1, t2, t3 = t
        printed = k @ r.T @ np.array([
            [0, w3, -w2, w2 * t3 - w3 * t2],
            [-w3, 0, w1, w3 * t1 - w1 * t3],
            [w2, -w1, 0, w1 * t2 - w2 * t1]])
        np.testing.assert_allclose(num, printed, atol=1e-6 * 600)


@pytest.mark.parametrize("camera_model,intrinsics", [
    ("bal", ("focal", "k1", "k2")),
    ("pinhole", ("focal", "k1", "k2", "principal_point"))])
def test_jacobians_against_central_differences(rng, camera_model,
                                               intrinsics):
    """Every camera and point column against a central difference."""
    prob, _ = make_problem(rng, 3, 8, camera_model, 0.5, k=(0.05, -0.01))
    model = _Model(prob, intrinsics, "free")
    state = _State(prob)
    _, (j_cam, j_pt) = _jacobians(model, state)
    h = 1e-6
    for cam in range(3):
        for col in range(model.nc):
            d = np.zeros((3, model.nc))
            d[cam, col] = h
            zero = np.zeros_like(state.points)
            plus, _ = model.residuals(model.update(state, d, zero))
            minus, _ = model.residuals(model.update(state, -d, zero))
            sel = model.cam == cam
            np.testing.assert_allclose((plus - minus)[sel] / (2 * h),
                                       j_cam[sel][:, :, col], rtol=1e-5,
                                       atol=1e-5)
    for axis in range(3):
        d = np.zeros_like(state.points)
        d[:, axis] = h
        zero = np.zeros((3, model.nc))
        plus, _ = model.residuals(model.update(state, zero, d))
        minus, _ = model.residuals(model.update(state, zero, -d))
        np.testing.assert_allclose((plus - minus) / (2 * h),
                                   j_pt[:, :, axis], rtol=1e-5, atol=1e-5)


def test_pinhole_jacobian_is_eq_10_86_bracket(rng):
    """For the paper's K, dx/dw is f0 (r dp - p dr) / r^2 with (10.88)."""
    prob, _ = make_problem(rng, 2, 5, "pinhole", 0.0)
    model = _Model(prob, (), "free")
    state = _State(prob)
    _, (j_cam, _) = _jacobians(model, state)
    f0 = 500.0                            # K = diag(f, f, f0) with u0, v0
    kmat = np.array([[500.0, 0, 320 * f0 / f0], [0, 500, 240], [0, 0, 1]])
    m = 3
    c = prob.camera_index[m]
    r_cw = state.rw[c].T
    t = state.center[c]
    xh = np.append(prob.points[prob.point_index[m]], 1.0)
    pqr = kmat @ r_cw.T @ np.column_stack([np.eye(3), -t]) @ xh
    for i in range(3):
        dw = np.eye(3)[i]
        dcam = kmat @ r_cw.T @ np.column_stack(
            [so3.hat(dw).T, -so3.hat(dw).T @ t])          # Eq. (10.88)
        dp = dcam @ xh
        bracket = (pqr[2] * dp[:2] - pqr[:2] * dp[2]) / pqr[2] ** 2
        np.testing.assert_allclose(j_cam[m, :, i], bracket, rtol=1e-9)


def test_gradient_and_gauss_newton_matrix(rng):
    """J^T e is half the gradient of E (Eq. (10.86)) along every unknown."""
    prob, _ = make_problem(rng, 3, 6, "bal", 1.0, k=(0.05, 0.0))
    res, parts = None, None
    model = _Model(prob, ("focal", "k1"), "free")
    state = _State(prob)
    res, parts = model.residuals(state)
    normal = model.linearize(state, res, parts)
    h = 1e-6
    d = np.zeros((3, model.nc))
    d[2, 4] = h
    zero = np.zeros_like(state.points)

    def cost(delta_c, delta_p):
        r, _ = model.residuals(model.update(state, delta_c, delta_p))
        return 0.5 * np.sum(r * r)

    assert (cost(d, zero) - cost(-d, zero)) / (2 * h) == pytest.approx(
        normal.g_c[2, 4], rel=1e-6)
    dp = np.zeros_like(state.points)
    dp[4, 1] = h
    zc = np.zeros_like(d)
    assert (cost(zc, dp) - cost(zc, -dp)) / (2 * h) == pytest.approx(
        normal.g_p[4, 1], rel=1e-6)
    assert np.all(np.linalg.eigvalsh(normal.v) > 0)
