"""
Stereo with two general calibrated cameras: N&K Appendix A.

``camera_matrix`` builds P = K [R^T | -R^T t]; ``fundamental_from_cameras``
the F of two such cameras; ``triangulate`` corrects image points optimally
onto the epipolar constraint and intersects the rays; ``stereo`` is the
covariance model: the first-order covariance of the triangulated point,
Eqs. (36)-(45).  Pixel noise in pixels, everything else in SI units.
"""

import numbers

import numpy as np

from lie_registration.clouds.covariance_checks import (camera_arg,
                                                       CovarianceError,
                                                       first_index,
                                                       points_arg,
                                                       positive_arg,
                                                       sigma_arg,
                                                       vector3_arg)

_EYE = np.eye(3)


_PK = np.diag([1.0, 1.0, 0.0])  # P_k of Eq. (38)


def camera_matrix(rotation, translation, focal, f0: float = 600.0
                  ) -> np.ndarray:
    """
    Return the 3x4 projection matrix P of N&K Eq. (37).

    ``P = diag(f/f0, f/f0, 1) (R^T, -R^T t)``: the camera is the reference
    camera (at the world origin, optical axis along Z, image x, y along X,
    Y) rotated by ``rotation`` R and moved to ``translation`` t (its
    centre, m); ``focal`` f is in pixels.  A world point r projects to
    ``x ~ P (r, 1)`` with ``x = (x/f0, y/f0, 1)``, x and y in pixels from
    the principal point, Eq. (36).  Use the same ``f0`` in ``stereo``.

    ``focal`` may instead be a 3x3 intrinsic matrix K (pixels: focal
    lengths, skew, principal point; ``K[2] = (0, 0, 1)``); then
    ``P = diag(1/f0, 1/f0, 1) K (R^T, -R^T t)`` and x, y are the pixel
    coordinates of K's image frame (e.g. from the top-left corner).
    """
    try:
        rot = np.asarray(rotation, dtype=np.float64)
    except (TypeError, ValueError):
        rot = None
    if (rot is None or rot.shape != (3, 3) or not np.all(np.isfinite(rot))
            or not np.allclose(rot.T @ rot, _EYE, atol=1e-9)
            or not np.linalg.det(rot) > 0):
        shown = rotation if rot is None else rot.tolist()
        raise CovarianceError(f"rotation must be a 3x3 rotation matrix, got "
                              f"{shown!r}")
    t = vector3_arg("translation", translation)
    f0 = positive_arg("f0", f0)
    if np.ndim(focal) == 2:
        k = intrinsics_arg("focal", focal)
    else:
        f = positive_arg("focal", focal)
        k = np.diag([f, f, 1.0])
    return np.diag([1.0 / f0, 1.0 / f0, 1.0]) @ k @ np.hstack(
        [rot.T, (-rot.T @ t)[:, None]])


def intrinsics_arg(name: str, value) -> np.ndarray:
    """Return a checked 3x3 intrinsic matrix K (pixels) or raise."""
    try:
        k = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        k = None
    if (k is None or k.shape != (3, 3) or not np.all(np.isfinite(k))
            or not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0
            or not (k[0, 0] > 0 and k[1, 1] > 0)):
        shown = value if k is None else k.tolist()
        raise CovarianceError(f"{name} must be an intrinsic matrix "
                              f"[[fx, s, cx], [0, fy, cy], [0, 0, 1]] with "
                              f"fx, fy > 0, got {shown!r}")
    return k


def fundamental_from_cameras(camera_left, camera_right) -> np.ndarray:
    """
    Return F (unit Frobenius norm) with ``(x, F x') = 0``, as N&K use it.

    ``x`` and ``x'`` are the homogeneous images (Eq. (36)) of one point in
    the left and right camera.  With ``P = (M, p)`` and the camera centre
    ``c = -M^-1 p``, the rays ``M^-1 x`` and ``M'^-1 x'`` and the baseline
    ``c' - c`` are coplanar: ``F = M^-T [c' - c]x M'^-1``.
    """
    p1 = camera_arg("camera_left", camera_left)
    p2 = camera_arg("camera_right", camera_right)
    m1_inv = np.linalg.inv(p1[:, :3])
    m2_inv = np.linalg.inv(p2[:, :3])
    base = -m2_inv @ p2[:, 3] + m1_inv @ p1[:, 3]
    scale = np.linalg.norm(m1_inv @ p1[:, 3]) + np.linalg.norm(m2_inv @ p2[:, 3])
    if not np.linalg.norm(base) > 1e-12 * max(scale, 1.0):
        raise CovarianceError("camera_left and camera_right have the same "
                              "centre (no baseline)")
    cross = np.array([[0.0, -base[2], base[1]],
                      [base[2], 0.0, -base[0]],
                      [-base[1], base[0], 0.0]])
    fmat = m1_inv.T @ cross @ m2_inv
    return fmat / np.linalg.norm(fmat)


def _project(cam: np.ndarray, pts: np.ndarray, name: str):
    """Return (P X, x-hat = P X / its third component), checking depth."""
    q = pts @ cam[:, :3].T + cam[:, 3]
    behind = ~(q[:, 2] > 0)
    if behind.any():
        i = first_index(behind)
        raise CovarianceError(f"points[{i}] = {pts[i].tolist()} is not in "
                              f"front of {name}")
    return q, q / q[:, 2:3]


def _corrected_covariance(fmat: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                          f0: float) -> np.ndarray:
    """Return the (N, 6, 6) normalized covariance of (x-hat, x-hat'), Eq. (38)."""
    n1 = (x2 @ fmat.T) * [1.0, 1.0, 0.0]     # P_k F x-hat'
    n2 = (x1 @ fmat) * [1.0, 1.0, 0.0]       # P_k F^T x-hat
    nrm = np.concatenate([n1, n2], axis=1)
    denom = np.sum(nrm ** 2, axis=1)
    v0 = np.zeros((len(x1), 6, 6))
    v0[:, :3, :3] = _PK
    v0[:, 3:, 3:] = _PK
    v0 -= nrm[:, :, None] * nrm[:, None, :] / denom[:, None, None]
    return v0 / f0 ** 2


def _ray_system(cam: np.ndarray, x: np.ndarray):
    """Return ``M^T (|x|^2 I - x x^T)``, the camera's part of Eqs. (39), (42)."""
    proj = (np.sum(x ** 2, axis=1)[:, None, None] * _EYE
            - x[:, :, None] * x[:, None, :])   # ||x||^2 P_N[x], Eq. (43)
    return cam[:, :3].T @ proj


def stereo(points, camera_left, camera_right, sigma_px: float = 1.0,
           f0: float = 600.0) -> np.ndarray:
    """
    Return the first-order covariance of stereo-triangulated points (m^2).

    N&K Appendix A: two calibrated cameras with 3x4 projection matrices
    ``camera_left`` P and ``camera_right`` P' of the form of Eq. (37)
    (``camera_matrix`` builds them; world coordinates in m), and image
    points with independent isotropic Gaussian noise of ``sigma_px``
    pixels in x and y, optimally corrected to satisfy the epipolar
    constraint and triangulated (``triangulate``).  For each point r the
    corrected images x-hat, x-hat' are its projections, and the result is
    ``sigma_px^2 V0[r-hat]`` of Eq. (45) in m^2; with the default
    ``sigma_px = 1`` it is V0[r-hat] itself, in m^2 per pixel^2.

    ``f0`` is the paper's scale constant: image vectors are
    ``(x/f0, y/f0, 1)`` (Eq. (36)), and it must be the f0 the projection
    matrices were built with.  A projection matrix P_px in pixel units
    (any image origin) converts as ``diag(1/f0, 1/f0, 1) @ P_px``.
    Points behind either camera or on the baseline (no parallax) raise
    CovarianceError.  The covariance is strongly elongated along the
    viewing direction: depth is the least accurate coordinate.
    """
    pts = points_arg(points)
    p1 = camera_arg("camera_left", camera_left)
    p2 = camera_arg("camera_right", camera_right)
    sigma_px = sigma_arg("sigma_px", sigma_px)
    f0 = positive_arg("f0", f0)
    fmat = fundamental_from_cameras(p1, p2)
    if len(pts) == 0:
        return np.zeros((0, 3, 3))
    q1, x1 = _project(p1, pts, "camera_left")
    q2, x2 = _project(p2, pts, "camera_right")
    # No parallax: the two rays to the point are parallel (point on the
    # baseline), Eq. (41) cannot be solved for the depth.
    c1 = -np.linalg.solve(p1[:, :3], p1[:, 3])
    c2 = -np.linalg.solve(p2[:, :3], p2[:, 3])
    r1, r2 = pts - c1, pts - c2
    sin_parallax = (np.linalg.norm(np.cross(r1, r2), axis=1)
                    / (np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1)))
    flat = ~(sin_parallax > 1e-9)
    if flat.any():
        i = first_index(flat)
        raise CovarianceError(f"points[{i}] = {pts[i].tolist()} lies on the "
                              f"stereo baseline (no parallax, depth "
                              f"unobservable)")
    v0x = _corrected_covariance(fmat, x1, x2, f0)             # Eq. (38)
    # Eq. (42): A = ||x||^2 P~^T P_N[x] P~ + (same for x'),
    # B = (P~^T ((x, P X) I - (P X) x^T), P~'^T ((x', P' X) I - ...)).
    a_mat = _ray_system(p1, x1) @ p1[:, :3] + _ray_system(p2, x2) @ p2[:, :3]
    b_mat = np.concatenate([
        p1[:, :3].T @ (np.sum(x1 * q1, axis=1)[:, None, None] * _EYE
                       - q1[:, :, None] * x1[:, None, :]),
        p2[:, :3].T @ (np.sum(x2 * q2, axis=1)[:, None, None] * _EYE
                       - q2[:, :, None] * x2[:, None, :]),
    ], axis=2)
    gain = np.linalg.solve(a_mat, b_mat)                         # A^-1 B
    cov = gain @ v0x @ gain.transpose(0, 2, 1)                   # Eq. (45)
    return sigma_px ** 2 * 0.5 * (cov + cov.transpose(0, 2, 1))


def _optimal_correction(fmat: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                        max_iterations: int = 20):
    """
    Correct image vectors (N, 3) to satisfy ``(x, F x') = 0`` optimally.

    Kanatani, Sugaya and Niitsuma (BMVC 2008): iterate the first-order
    correction about the current estimate until it no longer changes;
    the vectors are ``(x/f0, y/f0, 1)``, Eq. (36).
    """
    hat1, hat2 = x1.copy(), x2.copy()
    til1 = np.zeros_like(x1)
    til2 = np.zeros_like(x2)
    for _ in range(max_iterations):
        n1 = (hat2 @ fmat.T) * [1.0, 1.0, 0.0]   # P_k F x-hat'
        n2 = (hat1 @ fmat) * [1.0, 1.0, 0.0]     # P_k F^T x-hat
        denom = np.sum(n1 ** 2, axis=1) + np.sum(n2 ** 2, axis=1)
        at_epipole = ~(denom > 0)
        if at_epipole.any():
            i = first_index(at_epipole)
            raise CovarianceError(f"image pair {i} is at the epipoles (a "
                                  f"point on the baseline)")
        err = (np.einsum("ni,ij,nj->n", hat1, fmat, hat2)
               + np.sum(n1 * til1, axis=1) + np.sum(n2 * til2, axis=1))
        new1 = (err / denom)[:, None] * n1
        new2 = (err / denom)[:, None] * n2
        step = np.max(np.abs(new1 - til1) + np.abs(new2 - til2), initial=0.0)
        til1, til2 = new1, new2
        hat1, hat2 = x1 - til1, x2 - til2
        if step < 1e-15:
            break
    return hat1, hat2


def triangulate(camera_left, camera_right, x_left, x_right,
                f0: float = 600.0, max_iterations: int = 20) -> np.ndarray:
    """
    Return the optimally triangulated 3-D points (N, 3) of image pairs.

    ``x_left``, ``x_right`` (N, 2) are image points in pixels (the units of
    the projection matrices times f0, Eq. (36)).  They are first corrected
    to the nearest pair (in the sum of squared pixel distances) that
    satisfies the epipolar constraint ``(x, F x') = 0``, by the iterative
    optimal correction of Kanatani, Sugaya and Niitsuma (BMVC 2008, N&K
    ref. [17]); the rays of the corrected pair meet, and the point is the
    solution of Eq. (39).  This is the maximum-likelihood triangulation
    for isotropic pixel noise; ``stereo`` gives its covariance.
    """
    p1 = camera_arg("camera_left", camera_left)
    p2 = camera_arg("camera_right", camera_right)
    f0 = positive_arg("f0", f0)
    if (isinstance(max_iterations, (bool, np.bool_))
            or not isinstance(max_iterations, numbers.Integral)
            or max_iterations < 1):
        raise CovarianceError(f"max_iterations must be an integer >= 1, got "
                              f"{max_iterations!r}")
    fmat = fundamental_from_cameras(p1, p2)
    u1 = np.asarray(x_left, dtype=np.float64)
    u2 = np.asarray(x_right, dtype=np.float64)
    for name, u in (("x_left", u1), ("x_right", u2)):
        if u.ndim != 2 or u.shape[1] != 2 or not np.all(np.isfinite(u)):
            raise CovarianceError(f"{name} must be finite (N, 2) pixel "
                                  f"coordinates, got shape {u.shape}")
    if u1.shape != u2.shape:
        raise CovarianceError(f"x_left has {len(u1)} points, x_right "
                              f"{len(u2)}")
    ones = np.ones((len(u1), 1))
    x1 = np.hstack([u1 / f0, ones])
    x2 = np.hstack([u2 / f0, ones])
    hat1, hat2 = _optimal_correction(fmat, x1, x2, max_iterations)
    # Eq. (39) in least squares: sum over both cameras of
    # M^T ||x||^2 P_N[x] (M r + p) = 0.
    s1, s2 = _ray_system(p1, hat1), _ray_system(p2, hat2)
    a_mat = s1 @ p1[:, :3] + s2 @ p2[:, :3]
    rhs = -(s1 @ p1[:, 3] + s2 @ p2[:, 3])
    return np.linalg.solve(a_mat, rhs[:, :, None])[:, :, 0]
