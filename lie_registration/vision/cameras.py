"""
Camera models and their first derivatives for bundle adjustment (Sec. 10.8).

The unknowns of camera kappa are those of Eq. (10.82), ``P_k = K_k R_k^T
(I | -t_k)``: the rotation ``R_k`` (camera to world), the lens centre
``t_k`` and the intrinsics of ``K_k``.  Rotations are updated on the Lie
algebra, ``R_k <- exp([dw]x) R_k`` (Eq. (10.37), so3.py's left
perturbation), so a camera's parameter vector is::

    (dw1, dw2, dw3, dt1, dt2, dt3, intrinsics...)

with the intrinsics a chosen subset of ``INTRINSICS`` in that order.  With
``Rw = R_k^T`` (world to camera, the file convention of formats.py) the
point in the camera frame is ``P = Rw (X - t)`` and

    dP/dw = Rw [X - t]x,   dP/dt = -Rw,   dP/dX = Rw,

which is Eq. (10.88) applied to ``(X, 1)``: ``-A(dw)^T (X - t) = dw x
(X - t)``, premultiplied by ``R^T``.  The image point is
``x = f (1 + k1 r^2 + k2 r^4) p + c``, ``p = s P[:2] / P[2]`` with s = -1
for the "bal" model (camera looking down -z) and +1 for "pinhole"
(formats.py).  For the pinhole model without distortion ``x / f0`` is
``(p/r, q/r)`` of Eq. (10.84); its Jacobian is the bracket of Eqs.
(10.86)-(10.87) divided by ``r^2``.
"""

from typing import Sequence, Tuple

import numpy as np

from lie_registration.estimation import so3

# Intrinsic unknowns, in parameter order; principal_point is two numbers.
INTRINSICS = ("focal", "k1", "k2", "principal_point")
DEFAULT_INTRINSICS = {"bal": ("focal", "k1", "k2"), "pinhole": ()}


def intrinsic_size(names: Sequence[str]) -> int:
    """Return how many numbers the named intrinsics hold."""
    return sum(2 if n == "principal_point" else 1 for n in names)


def model_sign(camera_model: str) -> float:
    """Return s of ``p = s P[:2] / P[2]``: -1 for "bal", +1 for "pinhole"."""
    return -1.0 if camera_model == "bal" else 1.0


def project(rw: np.ndarray, center: np.ndarray, focal: np.ndarray,
            k1: np.ndarray, k2: np.ndarray, pp: np.ndarray,
            points: np.ndarray, sign: float, offsets=None
            ) -> Tuple[np.ndarray, dict]:
    """
    Return the image points (M, 2) and the intermediates for Jacobians.

    Every argument is per observation: ``rw`` (M, 3, 3) world to camera,
    ``center`` (M, 3), ``focal``, ``k1``, ``k2`` (M,), ``pp`` (M, 2),
    ``points`` (M, 3); ``offsets`` (M, 3) or None: a rigidly attached
    camera's offset in the camera frame (``P = Rw (X - t) + offset``; the
    derivatives above are unchanged).
    """
    d = points - center
    cam = np.einsum("mij,mj->mi", rw, d)
    if offsets is not None:
        cam = cam + offsets
    inv_z = 1.0 / cam[:, 2]
    p = sign * cam[:, :2] * inv_z[:, None]
    r2 = np.einsum("mi,mi->m", p, p)
    radial = 1.0 + r2 * (k1 + k2 * r2)
    x = (focal * radial)[:, None] * p + pp
    return x, dict(d=d, cam=cam, inv_z=inv_z, p=p, r2=r2, radial=radial)


def jacobians(rw: np.ndarray, focal: np.ndarray, k1: np.ndarray,
              k2: np.ndarray, sign: float, parts: dict,
              intrinsics: Sequence[str]) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return d x / d(camera parameters) (M, 2, 6 + n) and d x / dX (M, 2, 3).

    ``parts`` is the second value ``project`` returned for the same
    observations; ``intrinsics`` names the free intrinsics in order.
    """
    p, r2, radial, inv_z, cam = (parts["p"], parts["r2"], parts["radial"],
                                 parts["inv_z"], parts["cam"])
    m = len(p)
    # dx/dp = f (radial I + 2 (k1 + 2 k2 r2) p p^T).
    slope = 2.0 * (k1 + 2.0 * k2 * r2)
    dx_dp = (focal * slope)[:, None, None] * p[:, :, None] * p[:, None, :]
    dx_dp[:, 0, 0] += focal * radial
    dx_dp[:, 1, 1] += focal * radial
    # dp/dP = s / Z [[1, 0, -X/Z], [0, 1, -Y/Z]].
    dp_dcam = np.zeros((m, 2, 3))
    dp_dcam[:, 0, 0] = sign * inv_z
    dp_dcam[:, 1, 1] = sign * inv_z
    dp_dcam[:, :, 2] = -sign * cam[:, :2] * (inv_z * inv_z)[:, None]
    dx_dcam = dx_dp @ dp_dcam
    j_point = dx_dcam @ rw                                   # dP/dX = Rw
    j_cam = np.empty((m, 2, 6 + intrinsic_size(intrinsics)))
    # dP/dw = Rw [X - t]x, so dx/dw = (dx/dX) [X - t]x.
    j_cam[:, :, 0:3] = j_point @ so3.hat(parts["d"])
    j_cam[:, :, 3:6] = -j_point                              # dP/dt = -Rw
    col = 6
    for name in intrinsics:
        if name == "focal":
            j_cam[:, :, col] = radial[:, None] * p
        elif name == "k1":
            j_cam[:, :, col] = (focal * r2)[:, None] * p
        elif name == "k2":
            j_cam[:, :, col] = (focal * r2 * r2)[:, None] * p
        else:                                   # principal_point (u0, v0)
            j_cam[:, :, col:col + 2] = np.eye(2)
            col += 1
        col += 1
    return j_cam, j_point


def check_intrinsics(names, camera_model: str) -> Tuple[str, ...]:
    """Return the intrinsic names in parameter order, or raise ValueError."""
    if names is None:
        return DEFAULT_INTRINSICS[camera_model]
    if isinstance(names, str):
        names = (names,)
    unknown = [n for n in names if n not in INTRINSICS]
    if unknown:
        raise ValueError(f"intrinsics: unknown name(s) {unknown}; choose "
                         f"from {INTRINSICS}")
    return tuple(n for n in INTRINSICS if n in names)
