"""
The rotation group SO(3) and its Lie algebra so(3).

Conventions (stated once for the whole package; everything else points here)
---------------------------------------------------------------------------
* A rotation vector ``w = Omega * l`` (unit axis ``l``, angle ``Omega`` in
  radians) is the Lie-algebra coordinate of the rotation ``exp([w]x)``
  (Kanatani, Eqs. (10.15)-(10.18)).
* ``[w]x = hat(w)`` is the antisymmetric matrix of Eq. (10.27), so that
  ``hat(w) @ v == cross(w, v)`` (Eq. (10.31)).
* Updates are the papers' **left (world-frame) perturbation**::

      R <- exp([w]x) R                         # Eq. (10.37), N&K Eq. (33)

  A small change of R is ``dR = [w]x R`` (N&K Eq. (11)); gradients with
  respect to rotation are gradients in ``w`` at ``w = 0``.
* Errors between an estimate and the truth are measured on the same side:
  ``log(R_est @ R_true.T)``.

Every function accepts a single vector or matrix, or a stack of them
(leading batch dimensions).  Small angles use Taylor branches below
``SMALL_ANGLE``; angles near pi use the symmetric part of R, so ``log`` is
accurate for every angle in [0, pi].
"""

from typing import Tuple

import math

import numpy as np

# Below this angle (rad) exp and log use Taylor series; their truncation
# error there is below 1e-24, far under double precision.
SMALL_ANGLE = 1e-4


def hat(w: np.ndarray) -> np.ndarray:
    """
    Return the antisymmetric matrix [w]x of Eq. (10.27).

    Identities: ``hat(w) @ v == cross(w, v)``; ``vee(hat(w)) == w``;
    ``hat(w).T == -hat(w)``.
    """
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def vee(m: np.ndarray) -> np.ndarray:
    """
    Return the vector of the antisymmetric part of m; inverse of hat.

    Identity: ``vee(hat(w)) == w``.  For a non-antisymmetric m the
    antisymmetric part ``(m - m.T) / 2`` is used.
    """
    m = np.asarray(m, dtype=float)
    return 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2],
                           m[..., 0, 2] - m[..., 2, 0],
                           m[..., 1, 0] - m[..., 0, 1]], axis=-1)


def exp(w: np.ndarray) -> np.ndarray:
    """
    Return the rotation of the vector w by the Rodrigues formula (10.14).

    ``exp(w) = I + a [w]x + b [w]x^2`` with ``a = sin(t)/t`` and
    ``b = (1 - cos(t))/t^2 = 2 sin^2(t/2)/t^2`` (no cancellation),
    ``t = |w|``.  Inverse: ``log``; identity ``log(exp(w)) == w`` for
    ``|w| < pi``.
    """
    w = np.asarray(w, dtype=float)
    if w.shape == (3,):
        return _exp_one(w)
    theta2 = np.sum(w * w, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0,
                 np.sin(safe) / safe)
    half = np.sin(0.5 * safe) / safe
    b = np.where(small, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0,
                 2.0 * half * half)
    k = hat(w)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def _exp_one(w: np.ndarray) -> np.ndarray:
    """``exp`` of one 3-vector in scalar arithmetic (10x less overhead)."""
    return np.array(exp_entries(float(w[0]), float(w[1]), float(w[2]))
                    ).reshape(3, 3)


def exp_entries(x: float, y: float, z: float):
    """
    Return the 9 entries of exp((x, y, z)), row by row, in scalar arithmetic.

    The formula and small-angle branch of ``exp``; plain arithmetic, so
    compiled kernels (vision/kernels.py) compile this very function.
    """
    theta2 = x * x + y * y + z * z
    theta = math.sqrt(theta2)
    if theta < SMALL_ANGLE:
        a = 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0
        b = 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0
    else:
        a = math.sin(theta) / theta
        half = math.sin(0.5 * theta) / theta
        b = 2.0 * half * half
    # I + a [w]x + b [w]x^2, with [w]x^2 = w w^T - theta^2 I.
    return (1.0 + b * (x * x - theta2), b * x * y - a * z, b * x * z + a * y,
            b * x * y + a * z, 1.0 + b * (y * y - theta2), b * y * z - a * x,
            b * x * z - a * y, b * y * z + a * x, 1.0 + b * (z * z - theta2))


def log(r: np.ndarray) -> np.ndarray:
    """
    Return the rotation vector w with exp([w]x) == r, |w| in [0, pi].

    The angle is ``atan2(|v|, (tr r - 1)/2)`` with ``v = vee(r)`` (that is
    ``sin(angle) * axis``), accurate at every angle.  Away from pi,
    ``w = angle / sin(angle) * v``.  When ``cos(angle) < 0`` the axis is read
    from the symmetric part ``(r + r.T)/2 - cos I = (1 - cos) l l^T``, which
    is well conditioned there, and its sign from v.  Inverse: ``exp``.
    """
    r = np.asarray(r, dtype=float)
    v = vee(r)
    sin_t = np.linalg.norm(v, axis=-1)
    cos_t = 0.5 * (np.trace(r, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(sin_t, cos_t)
    small = theta < SMALL_ANGLE
    t2 = theta * theta
    # theta / sin(theta), with its Taylor series at small angles.
    ratio = np.where(small, 1.0 + t2 / 6.0 + 7.0 * t2 * t2 / 360.0,
                     theta / np.where(small, 1.0, sin_t + (sin_t == 0)))
    w = ratio[..., None] * v
    obtuse = cos_t < 0.0
    if np.any(obtuse):
        sym = 0.5 * (r + np.swapaxes(r, -1, -2))
        sym = sym - cos_t[..., None, None] * np.eye(3)
        diag = np.diagonal(sym, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        col = np.take_along_axis(sym, k[..., None, None], axis=-1)[..., 0]
        axis = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sign = np.where(np.sum(axis * v, axis=-1) < 0.0, -1.0, 1.0)
        w_obtuse = (sign * theta)[..., None] * axis
        w = np.where(obtuse[..., None], w_obtuse, w)
    return w


def axis_angle(r: np.ndarray) -> Tuple[np.ndarray, float]:
    """
    Return (unit axis, angle in rad) of a single rotation matrix.

    The axis of the identity is reported as (0, 0, 1) with angle 0.
    """
    w = log(r)
    angle = float(np.linalg.norm(w))
    if angle == 0.0:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return w / angle, angle


def angle(r: np.ndarray) -> np.ndarray:
    """
    Return the rotation angle |log(r)| in rad (batched).

    One matrix takes the scalar path ``atan2(|vee(r)|, (tr r - 1) / 2)``,
    the angle that ``log`` computes, without its vectorized overhead.
    """
    r = np.asarray(r, dtype=float)
    if r.shape == (3, 3):
        x = 0.5 * (r[2, 1] - r[1, 2])
        y = 0.5 * (r[0, 2] - r[2, 0])
        z = 0.5 * (r[1, 0] - r[0, 1])
        return math.atan2(math.sqrt(x * x + y * y + z * z),
                          0.5 * (r[0, 0] + r[1, 1] + r[2, 2] - 1.0))
    return np.linalg.norm(log(r), axis=-1)


def project(m: np.ndarray) -> np.ndarray:
    """
    Return the rotation nearest to m in the Frobenius norm (via SVD).

    Used to clean up matrices that are rotations up to rounding (read from
    files or messages); a reflection is mapped to the nearest rotation as
    in N&K Eq. (48).
    """
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=float))
    d = np.sign(np.linalg.det(u @ vt))
    return (u * np.concatenate([np.ones(np.shape(d) + (2,)),
                                np.asarray(d)[..., None]], axis=-1)
            [..., None, :]) @ vt


def to_quaternion(r: np.ndarray) -> np.ndarray:
    """
    Return the unit quaternion (x, y, z, w), w >= 0, of a rotation matrix.

    Shepperd's method: the largest of the four squared components is taken
    from the diagonal, the others from off-diagonal sums, so no branch
    divides by a small number.  Inverse: ``from_quaternion``.
    """
    m = np.asarray(r, dtype=float)
    tr = np.trace(m)
    diag = np.array([m[0, 0], m[1, 1], m[2, 2], tr])
    k = int(np.argmax(diag))
    if k == 3:
        w = 0.5 * np.sqrt(1.0 + tr)
        q = np.array([(m[2, 1] - m[1, 2]) / (4 * w),
                      (m[0, 2] - m[2, 0]) / (4 * w),
                      (m[1, 0] - m[0, 1]) / (4 * w), w])
    else:
        i, j, h = k, (k + 1) % 3, (k + 2) % 3
        v = np.zeros(3)
        v[i] = 0.5 * np.sqrt(1.0 + 2 * m[i, i] - tr)
        v[j] = (m[j, i] + m[i, j]) / (4 * v[i])
        v[h] = (m[h, i] + m[i, h]) / (4 * v[i])
        w = (m[h, j] - m[j, h]) / (4 * v[i])
        q = np.array([v[0], v[1], v[2], w])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def from_quaternion(q) -> np.ndarray:
    """Return the rotation matrix of a quaternion (x, y, z, w), normalized."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
