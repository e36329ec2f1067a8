"""
Covariance models: per-point 3x3 covariances for clouds that have none.

Every model maps points (N, 3) in metres to covariances (N, 3, 3) in m^2
(GICP's dimensionless form excepted), vectorized over the points:

* ``isotropic``: ``sigma^2 I``.
* ``range_bearing``: LiDAR / ToF / sonar, a range error along the ray and an
  angular error across it.
* ``stereo``: two calibrated cameras, the first-order covariance of the
  optimally triangulated point, N&K Appendix A, Eqs. (36)-(45).
* ``rectified_stereo``: a rectified pair (baseline, focal length, disparity).
* ``surface``: the spread of the k nearest neighbours (the local shape), or
  GICP's normalized plane-like form.

``model_from_config`` builds one of these from a dict such as
``{"model": "range_bearing", "sigma_range": 0.02}`` (the names are the
function and parameter names below); ``apply_model`` fills the covariances
of a Cloud that has none.  ``regularize`` and ``validate`` clean and check
covariances from any source.  Units: SI (m, rad); pixel noise in pixels.
See similarity.py for the estimator's conventions.
"""

import inspect
import numbers
from typing import Callable, Dict, Mapping, Optional, Union

import numpy as np

from lie_registration.similarity import check_covariances

_EYE = np.eye(3)
_PK = np.diag([1.0, 1.0, 0.0])  # P_k of Eq. (38)


class CovarianceError(ValueError):
    """Bad covariances or a bad covariance model; the message names it."""


# ---------------------------------------------------------------------------
# Parameter and input checks (shared by the functions and model_from_config)
# ---------------------------------------------------------------------------

def _number(name: str, value, positive: bool = False) -> float:
    if (isinstance(value, (bool, np.bool_))
            or not isinstance(value, numbers.Real)
            or not np.isfinite(value)
            or value < 0 or (positive and value == 0)):
        bound = "> 0" if positive else ">= 0"
        raise CovarianceError(f"{name} must be a finite number {bound}, "
                              f"got {value!r}")
    return float(value)


def _sigma(name: str, value) -> float:
    return _number(name, value)


def _positive(name: str, value) -> float:
    return _number(name, value, positive=True)


def _ratio(name: str, value, allow_zero: bool = False) -> float:
    value = _number(name, value, positive=not allow_zero)
    if value > 1.0:
        raise CovarianceError(f"{name} must be at most 1, got {value!r}")
    return value


def _neighbours(name: str, value) -> int:
    integral = (isinstance(value, numbers.Integral)
                or (isinstance(value, float) and value.is_integer()))
    if isinstance(value, (bool, np.bool_)) or not integral or value < 3:
        raise CovarianceError(f"{name} must be an integer >= 3, got "
                              f"{value!r}")
    return int(value)


def _flag(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise CovarianceError(f"{name} must be true or false, got "
                              f"{value!r}")
    return bool(value)


def _vector3(name: str, value) -> np.ndarray:
    try:
        vec = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        vec = None
    if vec is None or vec.shape != (3,) or not np.all(np.isfinite(vec)):
        raise CovarianceError(f"{name} must be 3 finite numbers, got "
                              f"{value!r}")
    return vec


def _camera(name: str, value) -> np.ndarray:
    try:
        cam = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        cam = None
    if cam is None or cam.shape != (3, 4) or not np.all(np.isfinite(cam)):
        shape = None if cam is None else cam.shape
        raise CovarianceError(f"{name} must be a finite 3x4 projection "
                              f"matrix, got shape {shape}")
    sv = np.linalg.svd(cam[:, :3], compute_uv=False)
    if not sv[-1] > 1e-12 * sv[0]:
        raise CovarianceError(f"{name} is not a finite camera (its left "
                              f"3x3 block is singular)")
    return cam


def _points(points) -> np.ndarray:
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise CovarianceError(f"points is not a numeric array: {err}") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        if pts.size == 0:
            return pts.reshape(0, 3)
        raise CovarianceError(f"points must have shape (N, 3), got "
                              f"{pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        i = int(np.argmin(finite))
        raise CovarianceError(f"points[{i}] is not finite: {pts[i].tolist()}")
    return pts


def _first(bad: np.ndarray) -> int:
    return int(np.argmax(bad))


# Validators by parameter name: model_from_config checks a spec with these,
# and the functions check their arguments with the same ones.
_CHECKS: Dict[str, Callable] = {
    "sigma": _sigma, "sigma_range": _sigma, "sigma_angle": _sigma,
    "sigma_px": _sigma, "sigma_disparity": _sigma,
    "baseline": _positive, "focal_px": _positive, "f0": _positive,
    "origin": _vector3, "camera_left": _camera, "camera_right": _camera,
    "k": _neighbours, "min_eigenvalue_ratio": _ratio, "gicp": _flag,
}


# ---------------------------------------------------------------------------
# Checking and regularizing covariances
# ---------------------------------------------------------------------------

def validate(covs, name: str = "covariances",
             n: Optional[int] = None) -> np.ndarray:
    """
    Check covariances and return them as a float64 (N, 3, 3) array.

    Raise CovarianceError unless ``covs`` has shape (N, 3, 3) (N = ``n``
    when given) and every matrix is finite, symmetric and positive
    semi-definite; the message names ``name`` and the first bad index.
    """
    try:
        arr = np.asarray(covs, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise CovarianceError(f"{name} is not a numeric array: {err}") from None
    if arr.ndim != 3 or arr.shape[1:] != (3, 3):
        if arr.size == 0 and n in (None, 0):
            return arr.reshape(0, 3, 3)
        raise CovarianceError(f"{name} must have shape (N, 3, 3), got "
                              f"{arr.shape}")
    if n is not None and len(arr) != n:
        raise CovarianceError(f"{name} has {len(arr)} matrices for {n} "
                              f"points")
    check_covariances(arr, name, error=CovarianceError)
    return arr


def _eigen_clamp(values: np.ndarray, vectors: np.ndarray,
                 floor: np.ndarray) -> np.ndarray:
    """Rebuild V from eigenpairs with the eigenvalues clamped below."""
    values = np.maximum(values, floor[:, None])
    out = (vectors * values[:, None, :]) @ vectors.transpose(0, 2, 1)
    return 0.5 * (out + out.transpose(0, 2, 1))


def regularize(covs, min_eigenvalue: float = 0.0,
               min_eigenvalue_ratio: float = 0.0) -> np.ndarray:
    """
    Symmetrize covariances and clamp their eigenvalues from below.

    Every eigenvalue becomes at least ``max(min_eigenvalue,
    min_eigenvalue_ratio * largest)``, the largest of the same matrix; the
    eigenvectors are kept.  With both bounds 0 this only symmetrizes and
    removes negative eigenvalues (rounding), giving PSD matrices; with
    ``min_eigenvalue > 0`` they are positive definite, and with a positive
    ratio alone so is every matrix whose largest eigenvalue is positive.
    """
    min_eigenvalue = _sigma("min_eigenvalue", min_eigenvalue)
    ratio = _ratio("min_eigenvalue_ratio", min_eigenvalue_ratio,
                   allow_zero=True)
    try:
        arr = np.asarray(covs, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise CovarianceError(f"covariances is not a numeric array: "
                              f"{err}") from None
    if arr.ndim != 3 or arr.shape[1:] != (3, 3):
        if arr.size == 0:
            return arr.reshape(0, 3, 3)
        raise CovarianceError(f"covariances must have shape (N, 3, 3), got "
                              f"{arr.shape}")
    finite = np.isfinite(arr).all(axis=(1, 2))
    if not finite.all():
        i = int(np.argmin(finite))
        raise CovarianceError(f"covariances[{i}] has non-finite entries: "
                              f"{arr[i].tolist()}")
    sym = 0.5 * (arr + arr.transpose(0, 2, 1))
    values, vectors = np.linalg.eigh(sym)
    floor = np.maximum(min_eigenvalue, ratio * np.maximum(values[:, 2], 0.0))
    return _eigen_clamp(values, vectors, floor)


# ---------------------------------------------------------------------------
# Sensor models
# ---------------------------------------------------------------------------

def isotropic(points, sigma) -> np.ndarray:
    """Return ``sigma^2 I`` for every point (sigma in metres, >= 0)."""
    pts = _points(points)
    sigma = _sigma("sigma", sigma)
    return np.broadcast_to(sigma ** 2 * _EYE, (len(pts), 3, 3)).copy()


def range_bearing(points, origin=(0.0, 0.0, 0.0), sigma_range: float = 0.02,
                  sigma_angle: float = 0.002) -> np.ndarray:
    """
    Return the covariance of a range-and-bearing measurement (LiDAR, ToF).

    With ``u`` the unit ray from ``origin`` (the sensor, in the points'
    frame) to the point and ``rho`` the range::

        V = sigma_range^2 u u^T + (rho sigma_angle)^2 (I - u u^T)

    ``sigma_range`` (m) is the range error along the ray; ``sigma_angle``
    (rad) is the angular error in each of two perpendicular directions
    across the ray, so the lateral error grows with distance.  A point at
    the origin (rho = 0 in floating point) has no direction; it gets the
    isotropic ``sigma_range^2 I`` (the lateral part vanishes there).
    """
    pts = _points(points)
    origin = _vector3("origin", origin)
    sigma_range = _sigma("sigma_range", sigma_range)
    sigma_angle = _sigma("sigma_angle", sigma_angle)
    ray = pts - origin
    rho = np.linalg.norm(ray, axis=1)
    at_origin = rho == 0.0
    u = ray / np.where(at_origin, 1.0, rho)[:, None]
    uut = u[:, :, None] * u[:, None, :]
    lateral = (rho * sigma_angle) ** 2
    cov = (sigma_range ** 2 * uut
           + lateral[:, None, None] * (_EYE - uut))
    cov[at_origin] = sigma_range ** 2 * _EYE
    return cov


def rectified_stereo(points, baseline, focal_px, sigma_disparity: float = 0.5,
                     sigma_px: float = 0.5) -> np.ndarray:
    """
    Return the first-order covariance of a point from a rectified stereo pair.

    Points are in the left camera frame (x right, y down, z forward, m);
    ``baseline`` in m, ``focal_px`` in pixels.  The point comes from the
    left-image position (x, y) (pixels from the principal point) and the
    disparity d as ``Z = f b / d``, ``X = x Z / f``, ``Y = y Z / f``; x, y
    have independent noise ``sigma_px`` and d independent noise
    ``sigma_disparity`` (pixels).  Returns ``J diag(sigma_px^2, sigma_px^2,
    sigma_disparity^2) J^T`` with J the Jacobian of (X, Y, Z) with respect
    to (x, y, d).  A point with Z <= 0 raises CovarianceError.

    First order: valid while ``sigma_disparity`` is small against the
    disparity ``f b / Z`` (say below 5 %); beyond that Z = f b / d is
    skewed and heavy-tailed and the real spread is larger than this.
    """
    pts = _points(points)
    b = _positive("baseline", baseline)
    f = _positive("focal_px", focal_px)
    sd = _sigma("sigma_disparity", sigma_disparity)
    sp = _sigma("sigma_px", sigma_px)
    x, y, z = pts.T
    behind = ~(z > 0)
    if behind.any():
        i = _first(behind)
        raise CovarianceError(f"points[{i}] = {pts[i].tolist()} is not in "
                              f"front of the camera (Z must be > 0)")
    # With d = f b / Z: dX/dx = dY/dy = b / d = Z / f,
    # dX/dd = -x b / d^2 = -X Z / (f b), likewise Y, dZ/dd = -Z^2 / (f b).
    lateral = z / f
    along = -z / (f * b)
    jac = np.zeros((len(pts), 3, 3))
    jac[:, 0, 0] = lateral
    jac[:, 1, 1] = lateral
    jac[:, 0, 2] = along * x
    jac[:, 1, 2] = along * y
    jac[:, 2, 2] = along * z
    noise = np.array([sp ** 2, sp ** 2, sd ** 2])
    return (jac * noise) @ jac.transpose(0, 2, 1)


# ---------------------------------------------------------------------------
# Stereo with two general calibrated cameras (N&K Appendix A)
# ---------------------------------------------------------------------------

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
    t = _vector3("translation", translation)
    f = _positive("focal", focal)
    f0 = _positive("f0", f0)
    return np.diag([f / f0, f / f0, 1.0]) @ np.hstack(
        [rot.T, (-rot.T @ t)[:, None]])


def fundamental_matrix(camera_left, camera_right) -> np.ndarray:
    """
    Return F (unit Frobenius norm) with ``(x, F x') = 0``, as N&K use it.

    ``x`` and ``x'`` are the homogeneous images (Eq. (36)) of one point in
    the left and right camera.  With ``P = (M, p)`` and the camera centre
    ``c = -M^-1 p``, the rays ``M^-1 x`` and ``M'^-1 x'`` and the baseline
    ``c' - c`` are coplanar: ``F = M^-T [c' - c]x M'^-1``.
    """
    p1 = _camera("camera_left", camera_left)
    p2 = _camera("camera_right", camera_right)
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
        i = _first(behind)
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
    pts = _points(points)
    p1 = _camera("camera_left", camera_left)
    p2 = _camera("camera_right", camera_right)
    sigma_px = _sigma("sigma_px", sigma_px)
    f0 = _positive("f0", f0)
    fmat = fundamental_matrix(p1, p2)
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
        i = _first(flat)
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
            i = _first(at_epipole)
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
    p1 = _camera("camera_left", camera_left)
    p2 = _camera("camera_right", camera_right)
    f0 = _positive("f0", f0)
    if (isinstance(max_iterations, (bool, np.bool_))
            or not isinstance(max_iterations, numbers.Integral)
            or max_iterations < 1):
        raise CovarianceError(f"max_iterations must be an integer >= 1, got "
                              f"{max_iterations!r}")
    fmat = fundamental_matrix(p1, p2)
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


# ---------------------------------------------------------------------------
# Local surface shape
# ---------------------------------------------------------------------------

def surface(points, k: int = 20, min_eigenvalue_ratio: float = 1e-3,
            gicp: bool = False) -> np.ndarray:
    """
    Return the local-shape covariance of each point's k nearest neighbours.

    The neighbourhoods (the point itself and its k - 1 nearest others; all
    points when N < k) and their covariances (divided by the count) come
    from Open3D.  Eigenvalues are clamped below at ``min_eigenvalue_ratio``
    times the largest, so no matrix is singular (a plane's normal keeps a
    small variance).

    ``gicp=False``: metric (m^2), the neighbourhood's own spread; the
    pipeline uses it for the along-surface error of nearest-neighbour
    pairs.  ``gicp=True``: GICP's normalized form (Segal et al. 2009, as in
    small_gicp), the eigenvalues replaced by ``(epsilon, 1, 1)`` with
    ``epsilon = min_eigenvalue_ratio``: a plane with unit in-plane spread
    (dimensionless, a "normalized" covariance).

    A neighbourhood without spread (k duplicate points) gets an isotropic
    covariance: the median largest eigenvalue of the other points times I
    (metric) or I (gicp).  Fewer than 3 points raise CovarianceError.
    """
    pts = _points(points)
    k = _neighbours("k", k)
    ratio = _ratio("min_eigenvalue_ratio", min_eigenvalue_ratio)
    gicp = _flag("gicp", gicp)
    if len(pts) == 0:
        return np.zeros((0, 3, 3))
    if len(pts) < 3:
        raise CovarianceError(f"the surface model needs at least 3 points, "
                              f"got {len(pts)}")
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(k))
    covs = np.array(pcd.covariances, dtype=np.float64)
    if gicp:
        # Eigenvalues (eps, 1, 1): only the normal (smallest eigenvector)
        # matters, I - (1 - eps) n n^T, so no full eigen-decomposition.
        normal, spread = _smallest_eigenvector(covs)
        if not np.any(spread > 0):
            raise CovarianceError("the surface model needs points that are "
                                  "not all identical")
        out = _EYE - (1.0 - ratio) * normal[:, :, None] * normal[:, None, :]
        out[spread <= 1e-12 * np.median(spread[spread > 0])] = _EYE
        return out
    values, vectors = np.linalg.eigh(covs)          # ascending
    largest = values[:, 2]
    positive = largest[largest > 0]
    if positive.size == 0:
        raise CovarianceError("the surface model needs points that are not "
                              "all identical")
    typical = float(np.median(positive))
    flat = largest <= 1e-12 * typical
    out = _eigen_clamp(values, vectors, ratio * largest)
    out[flat] = typical * _EYE
    return out


def _smallest_eigenvector(covs: np.ndarray):
    """
    Return (unit eigenvector of the smallest eigenvalue, trace) per matrix.

    Vectorized closed form for symmetric 3x3: the smallest eigenvalue by
    the trigonometric solution of the characteristic cubic, the vector as
    the largest cross product of two rows of ``C - lambda I`` (which span
    the plane orthogonal to it).  Where the two smallest eigenvalues
    coincide (a line, or isotropic spread) any vector orthogonal to the
    dominant row is an eigenvector, and one such is returned.
    """
    a = covs
    q = np.trace(a, axis1=1, axis2=2) / 3.0
    off = a[:, 0, 1] ** 2 + a[:, 0, 2] ** 2 + a[:, 1, 2] ** 2
    diag = ((a[:, 0, 0] - q) ** 2 + (a[:, 1, 1] - q) ** 2
            + (a[:, 2, 2] - q) ** 2)
    p = np.sqrt((diag + 2.0 * off) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    b = (a - q[:, None, None] * _EYE) / safe[:, None, None]
    r = np.clip(np.linalg.det(b) / 2.0, -1.0, 1.0)
    smallest = q + 2.0 * p * np.cos(np.arccos(r) / 3.0 + 2.0 * np.pi / 3.0)
    m = a - smallest[:, None, None] * _EYE
    rows = (m[:, 0], m[:, 1], m[:, 2])
    cands = np.stack([np.cross(rows[0], rows[1]), np.cross(rows[0], rows[2]),
                      np.cross(rows[1], rows[2])], axis=1)
    norms = np.linalg.norm(cands, axis=2)
    best = np.argmax(norms, axis=1)
    vec = cands[np.arange(len(a)), best]
    size = norms[np.arange(len(a)), best]
    scale = np.max(np.abs(m.reshape(-1, 9)), axis=1)
    weak = ~(size > 1e-10 * np.maximum(scale, 1e-300) ** 2)
    if np.any(weak):
        # rank(C - lambda I) <= 1: orthogonal to its dominant row.
        mw = m[weak]
        row = mw[np.arange(len(mw)), np.argmax(np.linalg.norm(mw, axis=2),
                                               axis=1)]
        helper = np.where(np.abs(row[:, :1]) < 0.9, [[1.0, 0.0, 0.0]],
                          [[0.0, 1.0, 0.0]])
        alt = np.cross(row, helper)
        alt_norm = np.linalg.norm(alt, axis=1)
        alt = np.where(alt_norm[:, None] > 0, alt, [[0.0, 0.0, 1.0]])
        vec[weak] = alt
    vec /= np.linalg.norm(vec, axis=1, keepdims=True)
    return vec, 3.0 * q


# ---------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------

MODELS: Dict[str, Callable] = {
    "isotropic": isotropic,
    "range_bearing": range_bearing,
    "stereo": stereo,
    "rectified_stereo": rectified_stereo,
    "surface": surface,
}


class CovarianceModel:
    """
    A covariance model with its parameters bound: ``model(points)``.

    ``name`` and ``params`` are the checked spec (parameter values as
    given, after conversion); ``covariance_kind`` is ``"normalized"`` for
    GICP's form and ``"absolute"`` (m^2) otherwise.
    """

    def __init__(self, name: str, params: Mapping):
        """Bind ``params`` (already checked) to the model ``name``."""
        self.name = name
        self.params = dict(params)
        self.covariance_kind = ("normalized" if name == "surface"
                                and self.params.get("gicp", False)
                                else "absolute")

    def __call__(self, points) -> np.ndarray:
        """Return the (N, 3, 3) covariances of ``points``."""
        return MODELS[self.name](points, **self.params)

    def __repr__(self) -> str:
        """Show the spec."""
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"CovarianceModel({self.name!r}, {args})"


def model_from_config(spec: Mapping) -> CovarianceModel:
    """
    Build a covariance model ``f(points) -> (N, 3, 3)`` from a dict.

    ``spec["model"]`` is one of ``isotropic``, ``range_bearing``,
    ``stereo``, ``rectified_stereo``, ``surface``; the other keys are that
    function's parameters by name (e.g. ``{"model": "range_bearing",
    "origin": [0, 0, 0], "sigma_range": 0.02, "sigma_angle": 0.002}``).
    Parameters with defaults may be left out.  An unknown model or
    parameter, a missing one or an invalid value raises CovarianceError
    naming it, here rather than at the first cloud.
    """
    if not isinstance(spec, Mapping):
        raise CovarianceError(f"a covariance model spec must be a dict, got "
                              f"{type(spec).__name__}")
    if "model" not in spec:
        raise CovarianceError(f"covariance model spec has no 'model' (one of "
                              f"{', '.join(MODELS)})")
    name = spec["model"]
    if not isinstance(name, str) or name not in MODELS:
        raise CovarianceError(f"unknown covariance model {name!r} (expected "
                              f"one of {', '.join(MODELS)})")
    signature = inspect.signature(MODELS[name])
    names = [p for p in signature.parameters if p != "points"]
    params = {key: value for key, value in spec.items() if key != "model"}
    unknown = [key for key in params if key not in names]
    if unknown:
        raise CovarianceError(
            f"covariance model {name!r}: unknown parameter "
            f"{', '.join(map(repr, unknown))} (expected {', '.join(names)})")
    missing = [p for p in names if p not in params
               and signature.parameters[p].default is inspect.Parameter.empty]
    if missing:
        raise CovarianceError(f"covariance model {name!r}: missing parameter "
                              f"{', '.join(map(repr, missing))}")
    checked = {}
    for key, value in params.items():
        try:
            checked[key] = _CHECKS[key](key, value)
        except CovarianceError as err:
            raise CovarianceError(f"covariance model {name!r}: {err}") from None
    if name == "stereo":
        try:
            fundamental_matrix(checked["camera_left"], checked["camera_right"])
        except CovarianceError as err:
            raise CovarianceError(f"covariance model {name!r}: {err}") from None
    return CovarianceModel(name, checked)


def apply_model(cloud, spec_or_callable: Union[Mapping, Callable],
                kind: Optional[str] = None):
    """
    Fill a cloud's missing covariances from a covariance model.

    Return ``cloud`` unchanged when it has covariances, else
    ``cloud.with_covariances(model(cloud.points), kind)``.  The model is a
    spec for ``model_from_config`` or a callable ``f(points) -> (N, 3,
    3)``.  ``kind`` (``"absolute"`` or ``"normalized"``) defaults to the
    model's ``covariance_kind`` when it has one, else the cloud's own.
    """
    if cloud.covariances is not None:
        return cloud
    if isinstance(spec_or_callable, Mapping):
        model = model_from_config(spec_or_callable)
    elif callable(spec_or_callable):
        model = spec_or_callable
    else:
        raise CovarianceError(f"a covariance model must be a spec dict or a "
                              f"callable, got {type(spec_or_callable).__name__}")
    covs = validate(model(cloud.points), "model covariances", n=len(cloud))
    if kind is None:
        kind = getattr(model, "covariance_kind", None) or \
            cloud.covariance_kind
    if kind not in ("absolute", "normalized"):
        raise CovarianceError(f"kind must be 'absolute' or 'normalized', got "
                              f"{kind!r}")
    # Checked above: build the cloud without a second validation pass.
    return type(cloud).trusted(
        cloud.points, 0.5 * (covs + covs.transpose(0, 2, 1)),
        frame_id=cloud.frame_id, stamp=cloud.stamp, covariance_kind=kind,
        attributes=cloud.attributes)
