"""
Sec. 10.7's printed equations against central differences.

What holds as printed: Eqs. (10.67)-(10.71) (with Delta V = A(w_V) V), the
Gauss-Newton matrix (10.75)/(10.77) at noise-free data.  What does not:
Eq. (10.66) writes Delta V = A(w_V) U; Eq. (10.62)'s second denominator
term has x' for x; Eq. (10.74) is not the gradient of Eq. (10.62) (it
drops the denominator's derivative), so we use the exact one.
"""

import numpy as np
import pytest

from lie_registration.estimation import so3
from lie_registration.vision.hartley import compose, rank_two
from lie_registration.vision.epipolar_lm import svd_jacobian
from lie_registration.vision.matches import ImageFrame
from lie_registration.vision.sampson import epipolar_values, sampson
from lie_registration.vision.simulate import two_view_scene

H = 1e-6


@pytest.fixture
def problem(rng):
    """Return internal-frame vectors (noisy), F (true, internal), f0."""
    scene = two_view_scene(rng, n=30, depth=6.0, angle_deg=20.0)
    y1, y2 = scene.noisy(rng, 1.0)
    frame = ImageFrame.of(y1, y2)
    f_int = frame.fundamental_to_internal(scene.fundamental)
    z1, z2 = frame.to_internal(y1, y2)
    t1, t2 = frame.to_internal(scene.x1, scene.x2)
    return z1, z2, t1, t2, f_int / np.linalg.norm(f_int), frame.f0


def _cost(fmat, z1, z2, f0):
    return sampson(fmat, z1, z2, f0).cost


def _numeric_gradient(fun, x0):
    grad = np.zeros(x0.size)
    for k in range(x0.size):
        d = np.zeros(x0.size)
        d[k] = H
        grad[k] = (fun(x0 + d) - fun(x0 - d)) / (2 * H)
    return grad


def test_denominator_is_the_variance_of_the_epipolar_value(problem):
    """||grad_pixels (x, F x')||^2 f0^2 = ||P_k F x'||^2 + ||P_k F^T x||^2."""
    z1, z2, _, _, fmat, f0 = problem

    def value(pix, a):     # (x_a, F x'_a) as a function of 4 pixel values
        x = np.array([pix[0] / f0, pix[1] / f0, 1.0])
        xp = np.array([pix[2] / f0, pix[3] / f0, 1.0])
        return x @ fmat @ xp

    _, n1, n2, denom = epipolar_values(fmat, z1, z2)
    printed = np.sum(n1 ** 2, axis=1) + np.sum(
        ((z2 @ fmat) * [1, 1, 0]) ** 2, axis=1)        # P_k F^T x', Eq. 10.62
    for a in range(5):
        pix = np.concatenate([z1[a, :2], z2[a, :2]]) * f0
        g = _numeric_gradient(lambda p: value(p, a), pix)
        assert f0 ** 2 * g @ g == pytest.approx(denom[a], rel=1e-7)
    # As printed it is another number wherever x' differs from x.
    assert np.max(np.abs(printed / denom - 1.0)) > 0.01


def test_residual_jacobian_matches_central_differences(problem):
    """dr_a / dvec(F), the denominator's derivative included."""
    z1, z2, _, _, fmat, f0 = problem
    jac = sampson(fmat, z1, z2, f0).jacobian
    for a in (0, 7, 19):
        num = _numeric_gradient(
            lambda v: sampson(v.reshape(3, 3), z1[a:a + 1], z2[a:a + 1],
                              f0).residuals[0], fmat.ravel())
        np.testing.assert_allclose(jac[a], num, rtol=1e-6, atol=1e-6)


def test_exact_gradient_is_that_of_j_and_eq_10_74_is_not(problem):
    """Eq. (10.74) drops a term of the order of the residuals."""
    z1, z2, t1, t2, fmat, f0 = problem
    s = sampson(fmat, z1, z2, f0)
    exact = s.jacobian.T @ s.residuals
    num = _numeric_gradient(lambda v: _cost(v.reshape(3, 3), z1, z2, f0),
                            fmat.ravel())
    np.testing.assert_allclose(exact, num, rtol=1e-6,
                               atol=1e-6 * np.abs(num).max())
    e, _, _, denom = epipolar_values(fmat, z1, z2)
    xi = (z1[:, :, None] * z2[:, None, :]).reshape(-1, 9)
    printed = f0 ** 2 * xi.T @ (e / denom)                # Eq. (10.74)
    assert np.linalg.norm(printed - num) > 1e-3 * np.linalg.norm(num)
    # On noise-free points (x, F x') = 0 and the two agree.
    s0 = sampson(fmat, t1, t2, f0)
    e0, _, _, d0 = epipolar_values(fmat, t1, t2)
    xi0 = (t1[:, :, None] * t2[:, None, :]).reshape(-1, 9)
    np.testing.assert_allclose(s0.jacobian.T @ s0.residuals,
                               f0 ** 2 * xi0.T @ (e0 / d0),
                               atol=1e-9 * np.abs(num).max())


def _printed_fu_fv_theta(u, v, phi):
    """Eqs. (10.70) and (10.71), transcribed entry by entry."""
    f = compose(u, phi, v)
    (f11, f12, f13), (f21, f22, f23), (f31, f32, f33) = f
    fu = np.array([[0, f31, -f21], [0, f32, -f22], [0, f33, -f23],
                   [-f31, 0, f11], [-f32, 0, f12], [-f33, 0, f13],
                   [f21, -f11, 0], [f22, -f12, 0], [f23, -f13, 0]])
    fv = np.array([[0, f13, -f12], [-f13, 0, f11], [f12, -f11, 0],
                   [0, f23, -f22], [-f23, 0, f21], [f22, -f21, 0],
                   [0, f33, -f32], [-f33, 0, f31], [f32, -f31, 0]])
    s1, s2 = np.cos(phi), np.sin(phi)
    theta = np.array([s1 * u[i, 1] * v[j, 1] - s2 * u[i, 0] * v[j, 0]
                      for i in range(3) for j in range(3)])
    return np.column_stack([fu, fv, theta])


def test_svd_jacobian_is_eq_10_70_and_central_differences(rng):
    """dF/d(w_U, w_V, phi) with U <- exp(w_U) U, V <- exp(w_V) V."""
    for case in range(4):
        u, phi, v = rank_two(rng.normal(size=(3, 3)))
        if case == 1:
            v[:, 2] *= -1.0             # det V = -1: orthogonal, not a rotation
        if case == 2:
            phi = np.pi / 4             # equal singular values
        g = svd_jacobian(u, v, phi)
        np.testing.assert_allclose(g, _printed_fu_fv_theta(u, v, phi),
                                   atol=1e-15)

        def fvec(p):
            return compose(so3.exp(p[:3]) @ u, phi + p[6],
                           so3.exp(p[3:6]) @ v).ravel()

        num = np.column_stack([
            (fvec(np.eye(7)[k] * H) - fvec(-np.eye(7)[k] * H)) / (2 * H)
            for k in range(7)])
        np.testing.assert_allclose(g, num, atol=1e-9)


def test_eq_10_66_as_printed_is_a_different_derivative(rng):
    """Delta V = A(w_V) U (as printed) is not what Eq. (10.70) differentiates."""
    u, phi, v = rank_two(rng.normal(size=(3, 3)))
    g = svd_jacobian(u, v, phi)
    for k in range(3):
        w = np.eye(3)[k] * H
        plus = compose(u, phi, v + so3.hat(w) @ u)
        minus = compose(u, phi, v - so3.hat(w) @ u)
        printed = ((plus - minus) / (2 * H)).ravel()
        assert np.linalg.norm(printed - g[:, 3 + k]) > 1e-3


def test_gauss_newton_matrix_is_the_hessian_on_noise_free_data(problem):
    """Eq. (10.77) = the Hessian of J in (w_U, w_V, phi) where J = 0."""
    _, _, t1, t2, fmat, f0 = problem
    u, phi, v = rank_two(fmat)
    s = sampson(compose(u, phi, v), t1, t2, f0)
    g = svd_jacobian(u, v, phi)
    gn = g.T @ s.jacobian.T @ s.jacobian @ g

    def cost(p):
        return _cost(compose(so3.exp(p[:3]) @ u, phi + p[6],
                             so3.exp(p[3:6]) @ v), t1, t2, f0)

    h = 1e-4
    num = np.zeros((7, 7))
    for i in range(7):
        for j in range(7):
            di, dj = np.eye(7)[i] * h, np.eye(7)[j] * h
            num[i, j] = (cost(di + dj) - cost(di - dj) - cost(dj - di)
                         + cost(-di - dj)) / (4 * h * h)
    np.testing.assert_allclose(gn, num, rtol=1e-4, atol=1e-6 * np.abs(
        num).max())
