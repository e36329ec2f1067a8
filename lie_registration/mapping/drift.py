"""
The odometry's systematic drift: one unknown rate per drive.

Registrations of consecutive scans err by more than their noise: the same
small rotation per metre of travel and the same stretch of the step, step
after step (on ray-cast HDL-64 drives a pitch of about 1e-5 rad/m and a
path 0.01-0.05 % too long, each a quarter to half a standard deviation a
step, of one sign).  Independent edges cannot represent it: its error
grows with the path, not with its square root, and loop closures do not
see all of it.  A constant body-frame pitch rate ``b`` on a level drive tilts the pose
at position p (from the drive's start) by ``b |p|`` about the horizontal
normal to p and lifts it by ``b |p|^2 / 2``: a function of the position
alone, the same at every visit of a place, so a closure between two
visits measures no misclosure (the roll and yaw parts are seen, through
the area and the heading swept).  What the closures cannot correct, the
covariances must carry.

A stretch of every step by the same share scales the whole map, and a
scaled loop still closes.  So each drive (a part of the graph joined by
odometry edges, graph.py) gets an unknown ``b = (b_w, b_s)``: a rotation
rate (rad/m, body frame) and a stretch, with a zero-mean prior of sigma
DRIFT_SIGMA, and each of its odometry edges ``Z`` (rotation R, translation
t, length ``l = |t|``) says ``Z = X_i^-1 X_j Exp(L b)``, ``L = [[l I, 0],
[0, R^T t]]``: its error is::

    e = Log(Z^-1 X_i^-1 X_j) + L b

to first order in the small ``L b`` (``biased_between``, a
gtsam.CustomFactor with the exact Jacobians of the first term and ``L``
for b).  Where the closures observe b it is estimated and
removed; where they do not, the marginals hold its prior.  Only rigid
graphs carry it (GTSAM's Python Similarity3 has no Jacobians).
"""

import numpy as np

# Prior sigmas of the drift: rotation per metre (rad/m, 3) and stretch.
DRIFT_SIGMA = np.array([1e-5, 1e-5, 1e-5, 5e-4])


def key(part: int) -> int:
    """Return the GTSAM key of a drive's drift (apart from pose keys)."""
    import gtsam
    return gtsam.symbol("d", int(part))


def biased_between(target: int, source: int, part: int, measured,
                   noise):
    """Return the factor of an odometry edge with its drive's drift."""
    import gtsam
    t = np.asarray(measured.translation(), dtype=float)
    lifted = np.zeros((6, 4))
    lifted[:3, :3] = np.linalg.norm(t) * np.eye(3)
    lifted[3:, 3] = measured.rotation().matrix().T @ t

    def error(this, values, jacobians):
        xi = values.atPose3(this.keys()[0])
        xj = values.atPose3(this.keys()[1])
        b = values.atVector(this.keys()[2])
        hi, hj, hz, hh, hl = (np.zeros((6, 6), order="F") for _ in range(5))
        h = xi.between(xj, hi, hj)
        d = measured.between(h, hz, hh)
        e = gtsam.Pose3.Logmap(d, hl) + lifted @ b
        if jacobians is not None:
            jh = hl @ hh
            jacobians[0] = jh @ hi
            jacobians[1] = jh @ hj
            jacobians[2] = lifted
        return e
    return gtsam.CustomFactor(noise, [target, source, key(part)], error)


def prior(part: int):
    """Return the zero-mean prior of a drive's drift (DRIFT_SIGMA)."""
    import gtsam
    return gtsam.PriorFactorVector(
        key(part), np.zeros(len(DRIFT_SIGMA)),
        gtsam.noiseModel.Diagonal.Sigmas(DRIFT_SIGMA))
