"""
What the relative pose's error adds to the covariance of two-view points.

N&K's Appendix A (clouds/stereo.py) gives a triangulated point's
covariance when the two cameras are known.  In a two-view reconstruction
the cameras come from the same matches, through F: to first order each
point moves as

    dr_a = G_a dx_a + Q_a dtheta,       dtheta = L dF,
    dF = -W sum_b j_b n_b^T dx_b

with ``dx_a`` the four pixel errors of match a, ``G_a = (A^T A)^-1 A^T``
and ``Q_a = -(A^T A)^-1 A^T B_a`` the ML triangulation's sensitivities (A
the 4x3 Jacobian of both projections with respect to the point, B_a the
4x5 one of camera 2's projection with respect to the pose), theta the
pose (rotation ``R <- exp([w]x) R`` and the translation direction, 2
parameters, |t| = 1), L the first-order map F -> E = K1^T F K2 -> theta
(projection onto the essential matrices' tangent space), and
``W = T (T^T M T)^-1 T^T`` the F fit's normalized covariance
(epipolar_covariance.py) with Sampson residual derivatives j_b (w.r.t. F)
and n_b (w.r.t. the pixels).  Hence, with pixel noise sigma,

    V[r_a] = V_A[r_a] + Q_a L V[F] L^T Q_a^T
             - sigma^2 (G_a n_a j_a^T W L^T Q_a^T + its transpose)

where ``V_A = sigma^2 G G^T`` is Appendix A's and the second term the
pose's error, common to all points (their errors are correlated through
it).  The last term, the point's own share in the pose, vanishes:
``G_a n_a = 0``, because the optimal correction removes exactly the part
of the pixel error along n_a (off the epipolar constraint), and that is
the only part that moves F.  (A Monte Carlo with it computed agreed to
1e-6.)
"""

import numpy as np

from lie_registration.estimation import so3
from lie_registration.vision.epipolar_covariance import (
    covariance_from_jacobian)
from lie_registration.vision.matches import ImageFrame
from lie_registration.vision.sampson import sampson


def projection_jacobian(k: np.ndarray, xcam: np.ndarray) -> np.ndarray:
    """Return d(pixel)/d(camera coordinates) (N, 2, 3) of ``K X``."""
    q = xcam @ k.T
    px = q[:, :2] / q[:, 2:3]
    return (k[None, :2, :] - px[:, :, None] * k[None, 2:3, :]) \
        / q[:, 2, None, None]


def essential_jacobian(rotation: np.ndarray, t: np.ndarray):
    """
    Return (d vec(E) / d(w, beta) (9x5), the 3x2 basis of beta).

    ``E = [t]x R``; ``R <- exp([w]x) R`` gives ``dE = [t]x [w]x R`` and
    ``t <- t + B beta`` (B orthonormal, orthogonal to t) ``dE = [B beta]x R``.
    """
    q, _ = np.linalg.qr(np.column_stack([t, np.eye(3)]))
    basis = q[:, 1:3]
    cols = [(so3.hat(t) @ so3.hat(e) @ rotation).ravel() for e in np.eye(3)]
    cols += [(so3.hat(b) @ rotation).ravel() for b in basis.T]
    return np.column_stack(cols), basis


def pose_from_fundamental(fmat: np.ndarray, k1: np.ndarray, k2: np.ndarray,
                          rotation: np.ndarray, t: np.ndarray) -> np.ndarray:
    """
    Return L (5x9): d theta / d vec(F) at the reconstruction's pose.

    ``E_F = sqrt(2) N[K1^T F K2]`` (the sign of ``[t]x R``), projected onto
    the tangent space of the essential matrices by least squares.
    """
    y = k1.T @ fmat @ k2
    ess = so3.hat(t) @ rotation
    norm = np.linalg.norm(y)
    sign = 1.0 if np.sum(y * ess) >= 0 else -1.0
    yv = (y / norm).ravel()
    lin = np.kron(k1.T, k2.T)       # row-major vec(K1^T F K2)
    d_ess = sign * np.sqrt(2.0) * (np.eye(9) - np.outer(yv, yv)) @ lin / norm
    jac, _ = essential_jacobian(rotation, t)
    return np.linalg.lstsq(jac, d_ess, rcond=None)[0]


def point_pose_jacobian(points, rotation, t, k1, k2) -> np.ndarray:
    """
    Return Q (N, 3, 5): d r_a / d theta of the ML triangulation.

    ``Q = -(A^T A)^-1 A^T B`` with A (N, 4, 3) the Jacobian of both
    projections with respect to the point and B (N, 4, 5) that of camera
    2's projection with respect to the pose: ``X2 = R^T (r - t)`` moves by
    ``R^T [r - t]x w`` for ``R <- exp([w]x) R`` and by ``-R^T B beta``.
    """
    x2cam = (points - t) @ rotation                             # R^T (r - t)
    d1 = projection_jacobian(k1, points)
    d2 = projection_jacobian(k2, x2cam) @ rotation.T            # d pi2 / d r
    a = np.concatenate([d1, d2], axis=1)                        # (N, 4, 3)
    _, basis = essential_jacobian(rotation, t)
    b = np.zeros((len(points), 4, 5))
    b[:, 2:, :3] = d2 @ so3.hat(points - t)                     # d/dw
    b[:, 2:, 3:] = -(d2 @ basis)                                # d/dbeta
    at = a.transpose(0, 2, 1)
    return -np.linalg.solve(at @ a, at @ b)


def pose_covariance_terms(points, rotation, t, k1, k2, fmat, x1_fit, x2_fit,
                          sigma: float):
    """
    Return the pose's share of V[r_a] (N, 3, 3), Q (N, 3, 5) and V[theta].

    ``points`` (N, 3) are the triangulated points in camera 1's frame,
    ``fmat`` F in pixels fitted to the matches ``x1_fit``, ``x2_fit`` (M,
    2), which determine V[F]; V[theta] = sigma^2 L W L^T (5x5).
    """
    frame = ImageFrame.of(x1_fit, x2_fit)
    z1, z2 = frame.to_internal(x1_fit, x2_fit)
    f_int = frame.fundamental_to_internal(fmat)
    f_int /= np.linalg.norm(f_int)
    jac_f = sampson(f_int, z1, z2, frame.f0).jacobian           # j_b (M, 9)
    w_mat = covariance_from_jacobian(f_int, jac_f, 1.0)         # W
    # Work with F in the internal frame: E = (t1 K1)^T F_int (t2 K2).
    lmap = pose_from_fundamental(f_int, frame.t1 @ k1, frame.t2 @ k2,
                                 rotation, t)                   # (5, 9)
    q = point_pose_jacobian(points, rotation, t, k1, k2)        # (N, 3, 5)
    v_pose = sigma ** 2 * lmap @ w_mat @ lmap.T
    v_pose = 0.5 * (v_pose + v_pose.T)
    out = q @ v_pose @ q.transpose(0, 2, 1)
    return 0.5 * (out + out.transpose(0, 2, 1)), q, v_pose


def similarity_covariance(estimate, points, source_cov, target_cov,
                          independent_cov, pose_jacobians,
                          pose_covariance) -> np.ndarray:
    """
    Return the 7x7 covariance of (w, t, s) of a two-view cloud's registration.

    ``estimate`` (a SimilarityEstimate) maps the two-view ``points`` (N, 3),
    given to the estimator with ``source_cov``, onto a target measured with
    ``target_cov`` (absolute covariances).  The cloud's real errors are
    ``dr_a = (independent, covariance independent_cov[a]) + Q_a dtheta``,
    with the relative pose's error dtheta (``pose_covariance``, 5x5) common
    to all points and ``Q_a = pose_jacobians[a]``.  To first order, with
    ``e_a = r'_a - s R r_a - t``, ``B_a = de_a / d(w, t, s) = (s [R r_a]x,
    -I, -R r_a)``, the estimator's weights ``W_a = (s^2 R V0[r_a] R^T +
    V0[r'_a])^-1`` and ``H = sum B^T W B``::

        V = H^-1 (sum_a B_a^T W_a (s^2 R V_a R^T + V'_a) W_a B_a) H^-1
            + A V[theta] A^T,        A = H^-1 sum_a B_a^T W_a s R Q_a

    The first term is the estimator's own H^-1 when its weights match the
    independent errors; the second is what the common pose error adds,
    which no per-point covariance can express.
    """
    rot, s = estimate.rotation, estimate.scale
    rr = points @ rot.T
    b = np.zeros((len(points), 3, 7))
    b[:, :, :3] = s * so3.hat(rr)
    b[:, :, 3:6] = -np.eye(3)
    b[:, :, 6] = -rr
    w = np.linalg.inv(s * s * rot @ source_cov @ rot.T + target_cov)
    bt_w = b.transpose(0, 2, 1) @ w
    h_inv = np.linalg.inv(np.sum(bt_w @ b, axis=0))
    real = s * s * rot @ independent_cov @ rot.T + target_cov
    meat = np.sum(bt_w @ real @ bt_w.transpose(0, 2, 1), axis=0)
    a = h_inv @ np.sum(bt_w @ (s * rot @ pose_jacobians), axis=0)
    out = h_inv @ meat @ h_inv + a @ pose_covariance @ a.T
    return 0.5 * (out + out.T)
