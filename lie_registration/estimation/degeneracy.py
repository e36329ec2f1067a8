"""
Points on a line: the rotation about the line is not determined.

A rigid or similarity estimate from points on one line fixes the line's
image but not the rotation about it: any angle fits the data as well.
When the points are exactly collinear the Hessian is singular and the
pseudo-inverse (problem.inverse_on) leaves that direction out, as if it
were known exactly; when they are collinear within their noise the
Hessian's curvature about the line comes from the noise alone, and the
linearized covariance is as meaningless.  Either way a standard deviation
of a fraction of a degree about an axis nothing determines would be
reported.

``on_a_line`` reads it from the Hessian: the curvature of J about a
rotation axis through the centroid (the Schur complement of the rotation
block, translation and scale eliminated) is ``kappa = sum_a |rho_a|^2_W``,
rho_a the distance of the mapped source point from the axis, measured in
its covariance W^-1.  With the noise sigma_hat^2 W^-1, ``kappa / (N
sigma_hat^2)`` is the mean squared distance from the axis in units of the
noise (both directions across it): the points are on a line when it is
below ``2 ACROSS_SIGMAS^2`` (an RMS spread across the line, per
direction, below ``ACROSS_SIGMAS`` times the noise), or when kappa is
numerically zero; and the points must be elongated, the curvature below
``ELONGATED`` times the largest (about twice the squared ratio of the
spreads across and along the line: a cloud that fits nowhere, its noise as
large as its extent, is not "on a line").  ``unknown_rotation`` is then the covariance of an
angle about the line that is uniform on the circle, variance pi^2 / 3 (a
standard deviation of 104 deg), along the direction that turns the mapped
line about itself::

    w = a,   t = (s R c) x a,   s: 0

(``a`` the axis in the target frame, ``s R c`` the mapped centroid): then
``r' = s R r + t`` does not move to first order for points on the line,
``d(r') = w x (s R r) + dt = 0``.  Both cost a 7x7 eigen-decomposition.
"""

from typing import Optional, Tuple

import numpy as np

ACROSS_SIGMAS = 3.0
UNIFORM_ANGLE_VARIANCE = np.pi ** 2 / 3.0
EXACT = 1e-12                 # relative curvature of exactly collinear points
ELONGATED = 0.1               # at most this relative curvature on a line


def on_a_line(h_norm: np.ndarray, idx: np.ndarray, n: int, sigma2: float
              ) -> Optional[Tuple[np.ndarray, str]]:
    """
    Return (rotation axis in the target frame, reason) for points on a line.

    ``h_norm``: the Gauss-Newton Hessian in normalized coordinates,
    ``idx`` the model's free parameters (rotation first), ``n`` the number
    of pairs, ``sigma2`` sigma_hat^2.  None when the points span more.
    """
    if n < 2 or len(idx) < 4 or list(idx[:3]) != [0, 1, 2]:
        return None                     # translation fixed: not this case
    sub = h_norm[np.ix_(idx, idx)]
    rest = sub[3:, 3:]
    try:
        schur = sub[:3, :3] - sub[:3, 3:] @ np.linalg.solve(rest,
                                                            sub[3:, :3])
    except np.linalg.LinAlgError:
        return None
    kappa, axes = np.linalg.eigh(0.5 * (schur + schur.T))
    scale = max(float(kappa[-1]), np.finfo(float).tiny)
    exact = kappa[0] <= EXACT * scale
    ratio = float(kappa[0]) / (n * sigma2) if sigma2 > 0 else np.inf
    if not exact and (ratio >= 2.0 * ACROSS_SIGMAS ** 2
                      or kappa[0] >= ELONGATED * scale):
        return None
    axis = axes[:, 0]
    within = "" if exact else (
        f" within their noise (RMS spread across the line "
        f"{np.sqrt(max(ratio, 0.0) / 2.0):.2g} times the noise)")
    return axis, (f"the points are collinear{within}: the rotation about "
                  f"their line (axis [{axis[0]:+.4f} {axis[1]:+.4f} "
                  f"{axis[2]:+.4f}] in the target frame) is unobservable")


def unknown_rotation(axis: np.ndarray, mapped_centroid: np.ndarray
                     ) -> np.ndarray:
    """Return the 7x7 covariance of a uniform angle about the mapped line."""
    v = np.zeros(7)
    v[:3] = axis
    v[3:6] = np.cross(mapped_centroid, axis)
    return UNIFORM_ANGLE_VARIANCE * np.outer(v, v)
