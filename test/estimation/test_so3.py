"""so3: identities over hand-picked hard angles, and derivatives."""

import numpy as np
import pytest

from lie_registration.estimation import so3

# Angles where naive formulas fail: zero, tiny, the Taylor switch-over,
# ordinary, just below pi and pi itself.
HARD_ANGLES = [0.0, 1e-12, 1e-8, 1e-6, so3.SMALL_ANGLE * 0.999,
               so3.SMALL_ANGLE * 1.001, 1e-2, 0.5, 1.0, np.pi / 2,
               2.0, 3.0, np.pi - 1e-4, np.pi - 1e-6, np.pi - 1e-8, np.pi]
AXES = [np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0]),
        np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0),
        np.array([-0.3, 0.9, 0.1]) / np.linalg.norm([-0.3, 0.9, 0.1])]


def _rodrigues_reference(axis, angle):
    """Eq. (10.14) written out element by element (the reference)."""
    l1, l2, l3 = axis
    c, s = np.cos(angle), np.sin(angle)
    v = 1.0 - c
    return np.array([
        [c + l1 * l1 * v, l1 * l2 * v - l3 * s, l1 * l3 * v + l2 * s],
        [l2 * l1 * v + l3 * s, c + l2 * l2 * v, l2 * l3 * v - l1 * s],
        [l3 * l1 * v - l2 * s, l3 * l2 * v + l1 * s, c + l3 * l3 * v]])


def test_hat_is_cross_product_and_vee_inverts_it(rng):
    """hat(w) @ v == w x v, hat is antisymmetric, vee(hat(w)) == w."""
    for _ in range(20):
        w, v = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(so3.hat(w) @ v, np.cross(w, v),
                                   atol=1e-14)
        np.testing.assert_array_equal(so3.hat(w).T, -so3.hat(w))
        np.testing.assert_array_equal(so3.vee(so3.hat(w)), w)


def test_basis_commutators_eq_10_25():
    """[A2, A3] = A1, [A3, A1] = A2, [A1, A2] = A3 (Eq. (10.25))."""
    a = [so3.hat(e) for e in np.eye(3)]
    for i, j, k in [(1, 2, 0), (2, 0, 1), (0, 1, 2)]:
        np.testing.assert_array_equal(a[i] @ a[j] - a[j] @ a[i], a[k])


@pytest.mark.parametrize("angle", HARD_ANGLES)
def test_exp_matches_rodrigues_and_is_a_rotation(angle):
    """Exp agrees with Eq. (10.14) and gives R^T R = I, det R = 1."""
    for axis in AXES:
        r = so3.exp(angle * axis)
        np.testing.assert_allclose(r, _rodrigues_reference(axis, angle),
                                   atol=4e-16)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-15)
        assert abs(np.linalg.det(r) - 1.0) < 4e-15


@pytest.mark.parametrize("angle", HARD_ANGLES)
def test_log_inverts_exp_at_hard_angles(angle):
    """log(exp(w)) == w to rounding, relative to |w|, for |w| in [0, pi]."""
    for axis in AXES:
        w = angle * axis
        back = so3.log(so3.exp(w))
        if angle == np.pi:
            # At exactly pi, w and -w are the same rotation.
            assert (np.allclose(back, w, atol=1e-15)
                    or np.allclose(back, -w, atol=1e-15))
        else:
            np.testing.assert_allclose(back, w, rtol=0,
                                       atol=2e-16 * max(angle, 1.0)
                                       if angle > 1e-4 else 1e-17 +
                                       1e-15 * angle)


def test_log_near_pi_keeps_precision():
    """Near pi the angle is recovered to ~1e-15, not to sqrt(eps)."""
    axis = AXES[2]
    for delta in [1e-3, 1e-6, 1e-9, 1e-12]:
        angle = np.pi - delta
        back = so3.log(so3.exp(angle * axis))
        assert abs(np.linalg.norm(back) - angle) < 2e-15
        np.testing.assert_allclose(back / np.linalg.norm(back), axis,
                                   atol=2e-15)


def test_exp_of_log_is_identity_for_random_rotations(rng):
    """exp(log(R)) == R for random rotations, batched and one by one."""
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w = 2.0 * np.arccos(np.abs(q[:, :1])) * q[:, 1:] / np.linalg.norm(
        q[:, 1:], axis=1, keepdims=True)
    r = so3.exp(w)
    np.testing.assert_allclose(so3.exp(so3.log(r)), r, atol=2e-15)
    np.testing.assert_allclose(so3.log(r[7]), so3.log(r)[7], atol=1e-15)


def test_exp_derivative_at_zero_is_the_generator():
    """d/de exp(e a) at 0 equals hat(a), by central differences (Eq. 10.10)."""
    h = 1e-6
    for a in AXES:
        num = (so3.exp(h * a) - so3.exp(-h * a)) / (2 * h)
        np.testing.assert_allclose(num, so3.hat(a), atol=1e-10)


def test_left_perturbation_convention(rng):
    """d/de exp(e w) R at 0 is [w]x R (N&K Eq. (11)), the left side."""
    r = so3.exp(rng.normal(size=3))
    w = rng.normal(size=3)
    h = 1e-6
    num = (so3.exp(h * w) @ r - so3.exp(-h * w) @ r) / (2 * h)
    np.testing.assert_allclose(num, so3.hat(w) @ r, atol=1e-9)


def test_adjoint_identity(rng):
    """R exp(w) R^T == exp(R w): moving a perturbation across R."""
    r = so3.exp(rng.normal(size=3))
    w = rng.normal(size=3)
    np.testing.assert_allclose(r @ so3.exp(w) @ r.T, so3.exp(r @ w),
                               atol=1e-14)


def test_axis_angle_and_project(rng):
    """axis_angle reads axis and angle; project cleans a noisy rotation."""
    axis, angle = so3.axis_angle(so3.exp(0.7 * AXES[3]))
    np.testing.assert_allclose(axis, AXES[3], atol=1e-15)
    assert abs(angle - 0.7) < 1e-15
    assert so3.axis_angle(np.eye(3))[1] == 0.0
    r = so3.exp(rng.normal(size=3))
    noisy = r + 1e-7 * rng.normal(size=(3, 3))
    np.testing.assert_allclose(so3.project(noisy), r, atol=1e-6)
    clean = so3.project(noisy)
    np.testing.assert_allclose(clean.T @ clean, np.eye(3), atol=1e-15)
    flip = so3.project(-np.eye(3))
    assert np.linalg.det(flip) > 0


def test_quaternion_round_trip_at_hard_angles(rng):
    """from_quaternion(to_quaternion(R)) == R, w >= 0, every branch."""
    for angle in HARD_ANGLES:
        for axis in AXES:
            r = so3.exp(angle * axis)
            q = so3.to_quaternion(r)
            assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-15
            np.testing.assert_allclose(so3.from_quaternion(q), r, atol=1e-15)
            np.testing.assert_allclose(
                q[:3], np.sin(angle / 2) * axis * np.sign(q[3] or 1),
                atol=1e-15 if angle < np.pi else 1.0)
