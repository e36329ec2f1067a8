"""
Deskewing: a spinning sensor's sweep mapped to one instant.

A LiDAR sweep takes as long as the frame (0.1 s at 10 Hz); a sensor moving
at 10 m/s moves 1 m during it, so the raw cloud is a smeared picture of the
scene.  With each point's time ``tau_i`` relative to the reference instant
(the cloud's stamp) and the sensor's motion over the sweep, every point is
mapped into the sensor frame at the reference instant:

    p_ref = T(tau_i) p_i,    T(tau) = exp((tau / dt) log(M))

with M the motion of the last step (previous <- current over dt seconds,
constant velocity) and exp/log those of SE(3) (motion.py): ``T(tau)``
rotates by ``exp((tau/dt) w)`` and translates by ``V((tau/dt) w) (tau/dt)
v``.  Every point shares the axis of w, so Rodrigues' formula is evaluated
per point without a (N, 3, 3) array.

Times (``point_times``) come from the first per-point field named ``t``,
``time``, ``timestamp`` or ``offset_time`` (Ouster, Velodyne, Hesai,
Livox).  Integer fields are nanoseconds; float fields are seconds unless
their span exceeds MAX_SWEEP_S (then nanoseconds: no sweep lasts that
long).  Times far larger than any sweep (MIN_ABSOLUTE_S, i.e. since an
epoch) are absolute: relative to the stamp when the cloud has one, else to
the last point.  Relative times are offsets from the stamp (zero: the
stamp's instant).  The pose of a deskewed cloud refers to that instant,
so the odometry stamps it with the cloud's stamp.
"""

from typing import Optional

import numpy as np

from lie_registration.errors import LieRegistrationError
from lie_registration.estimation import kernels as _switch
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import map_kernels as kernels
from lie_registration.registration.motion import SMALL_ANGLE, twist

TIME_FIELDS = ("t", "time", "timestamp", "offset_time")
# A float time field spanning more than this is in nanoseconds.
MAX_SWEEP_S = 10.0
# Times beyond this many seconds count from an epoch, not from the stamp.
MIN_ABSOLUTE_S = 1e6


class TimeFieldError(LieRegistrationError, ValueError):
    """A per-point time field cannot be read as times."""


def time_field(cloud) -> Optional[str]:
    """Return the name of the cloud's per-point time field, or None."""
    for name in TIME_FIELDS:
        values = cloud.attributes.get(name)
        if values is not None and values.ndim == 1:
            return name
    return None


def without_times(cloud):
    """
    Return the cloud without its per-point time fields (not deskewed).

    The odometry deskews every sweep that carries times; a sensor whose
    time field is wrong is registered as it is once the field is gone.
    """
    return cloud._derive(attributes={
        k: v for k, v in cloud.attributes.items() if k not in TIME_FIELDS})


def point_times(cloud, stamp_ns: Optional[int] = None) -> Optional[np.ndarray]:
    """
    Return each point's time in seconds relative to the reference, or None.

    The reference is ``stamp_ns`` (the cloud's stamp when None); see the
    module docstring for units and absolute times.  None when the cloud
    has no time field.  Raises TimeFieldError for non-finite times.
    """
    name = time_field(cloud)
    if name is None:
        return None
    return seconds(cloud.attributes[name],
                   cloud.stamp if stamp_ns is None else stamp_ns, name)


def seconds(values: np.ndarray, stamp_ns: Optional[int],
            name: str = "time") -> np.ndarray:
    """Return a time field's values as seconds from the reference instant."""
    values = np.asarray(values)
    if not len(values):
        return np.zeros(0)
    if np.issubdtype(values.dtype, np.integer):
        lo = int(values.min())
        rel = (values - lo).astype(np.float64) * 1e-9
        offset = lo * 1e-9
        nanoseconds = True
    else:
        v = values.astype(np.float64)
        if not np.all(np.isfinite(v)):
            raise TimeFieldError(f"per-point field {name!r} has non-finite "
                                 f"times")
        nanoseconds = float(v.max() - v.min()) > MAX_SWEEP_S
        lo = float(v.min())
        rel = (v - lo) * (1e-9 if nanoseconds else 1.0)
        offset = lo * (1e-9 if nanoseconds else 1.0)
    if abs(offset) < MIN_ABSOLUTE_S:
        return rel + offset                 # already from the stamp
    if stamp_ns is None:                    # absolute: from the last point
        return rel - rel.max()
    # Absolute: from the stamp, keeping nanoseconds exact in integers.
    if nanoseconds and np.issubdtype(values.dtype, np.integer):
        return rel + (lo - int(stamp_ns)) * 1e-9
    return rel + (offset - int(stamp_ns) * 1e-9)


def deskew(points: np.ndarray, times: np.ndarray, motion: SimilarityEstimate,
           dt: float) -> np.ndarray:
    """
    Return the points mapped to the reference instant (module docstring).

    :param points: (N, 3) in the sensor frame at each point's time.
    :param times: (N,) seconds from the reference (negative: before it).
    :param motion: the constant-velocity motion over ``dt`` (previous <-
        current, rigid part used).
    :param dt: seconds the motion spans (> 0).
    """
    a = np.asarray(times, dtype=np.float64) / float(dt)
    w, v = twist(motion)
    p = np.asarray(points, dtype=np.float64)
    if _switch.ENABLED and float(np.linalg.norm(w)) >= SMALL_ANGLE:
        return kernels.deskew(p, a, w, v)
    return deskew_numpy(p, a, w, v)


def deskew_numpy(p: np.ndarray, a: np.ndarray, w: np.ndarray,
                 v: np.ndarray) -> np.ndarray:
    """Twin of kernels.deskew: ``exp(a_i (w, v)) p_i`` for every point."""
    theta = float(np.linalg.norm(w))
    if theta < SMALL_ANGLE:
        # R = I + a [w]x, t = a v + a^2 / 2 w x v (first order in w).
        wxv = np.cross(w, v)
        return (p + a[:, None] * np.cross(w, p) + a[:, None] * v
                + 0.5 * (a * a)[:, None] * wxv)
    axis = w / theta
    phi = a * theta
    c, s = np.cos(phi), np.sin(phi)
    # Rodrigues per point about the shared axis.
    kxp = np.cross(axis, p)
    kdp = p @ axis
    rotated = (p * c[:, None] + kxp * s[:, None]
               + np.outer(kdp * (1.0 - c), axis))
    # V(a w) a v = a v + (1 - cos phi) / theta^2 w x v
    #              + (phi - sin phi) / theta^3 w x (w x v).
    wxv = np.cross(w, v)
    wxwxv = np.cross(w, wxv)
    shift = (a[:, None] * v + ((1.0 - c) / theta ** 2)[:, None] * wxv
             + ((phi - s) / theta ** 3)[:, None] * wxwxv)
    return rotated + shift


def deskew_covariance(terms, estimate: SimilarityEstimate, tau: np.ndarray,
                      dt: float, stiffness: np.ndarray,
                      motion_cov: np.ndarray) -> np.ndarray:
    """
    Return the (7, 7) covariance a sweep's unknown motion leaves in its pose.

    Deskewing assumes the last step's velocity; the sweep's own differs by
    ``delta`` (covariance ``motion_cov``, 6x6 of (w, v) per frame), which
    moves point i by ``a_i [-[p_i]x, I] delta`` (``a_i = tau_i / dt``, its
    time from the sweep's middle in frames).  To first order the fixed
    point of the registration moves by ``A^-1 G delta`` with

        G = sum_i a_i J_i^T W_i s R [-[p_i]x, I]

    (the change of the gradient of J over the pairs; J_i, W_i the pair's
    Jacobian and weight, scan_to_map.pair_terms) and A the stiffness of
    association (uncertainty.py), so the pose gains ``A^-1 G Q G^T
    A^-T``.  All points move together, so this is no noise the sandwich of
    the residuals could see.

    :param tau: (N,) each scan point's time from the sweep's middle (s).
    :param stiffness: (7, 7) A, regularized, of the estimate.
    """
    from lie_registration.estimation import so3
    p = terms.points
    move = np.concatenate([-so3.hat(p), np.broadcast_to(np.eye(3),
                                                        p.shape + (3,))], 2)
    rm = np.einsum("ij,njk->nik", estimate.scale * estimate.rotation, move)
    a = tau[terms.source] / dt
    jw = np.matmul(terms.jacobian.transpose(0, 2, 1), terms.weight)
    g = terms.scale * np.einsum("n,nil->il", a, np.matmul(jw, rm))
    idx = np.flatnonzero(np.diag(stiffness))
    resp = np.linalg.inv(stiffness[np.ix_(idx, idx)]) @ g[idx]
    out = np.zeros((7, 7))
    out[np.ix_(idx, idx)] = resp @ motion_cov @ resp.T
    return 0.5 * (out + out.T)
