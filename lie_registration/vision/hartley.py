"""
Hartley's normalized 8-point method: the start of the LM of Sec. 10.7.

Least squares of the epipolar equation (10.61) without the denominator of
Eq. (10.62): the unit vector theta = vec(F) minimizing
``sum_a (xi_a, theta)^2`` with ``xi_a = vec(x_a x'_a^T)`` is the last right
singular vector of the N x 9 matrix of the xi_a; the rank constraint is
then imposed by zeroing the smallest singular value of F (Kanatani's
description at the end of Sec. 10.7, Hartley ref. [8]).  Computed in the
internal frame of matches.py (centred, scaled by f0), which is Hartley's
normalization.
"""

from dataclasses import dataclass

import numpy as np

from lie_registration.vision.matches import check_matches, ImageFrame

# The 8th singular value of the N x 9 design matrix below this fraction of
# the largest: the matches give fewer than 8 independent equations and F
# is not unique (a line, a plane seen by a pure rotation, a conic...).
RANK_TOLERANCE = 1e-9


@dataclass
class EightPoint:
    """F (internal frame, unit norm, rank 2) and the design's spectrum."""

    matrix: np.ndarray
    singular_values: np.ndarray

    @property
    def underdetermined(self) -> bool:
        """Return True when the matches leave F undetermined (rank <= 7)."""
        s = self.singular_values
        return not s[7] > RANK_TOLERANCE * s[0]


def rank_two(fmat: np.ndarray):
    """Return (U, phi, V) of the nearest rank-2 unit F, Eqs. (10.64)-(10.65)."""
    u, s, vt = np.linalg.svd(fmat)
    return u, float(np.arctan2(s[1], s[0])), vt.T


def compose(u: np.ndarray, phi: float, v: np.ndarray) -> np.ndarray:
    """Return ``U diag(cos phi, sin phi, 0) V^T``, Eq. (10.80)."""
    return (u[:, :2] * [np.cos(phi), np.sin(phi)]) @ v[:, :2].T


def eight_point_internal(x1: np.ndarray, x2: np.ndarray) -> EightPoint:
    """Return the 8-point F of (N, 3) internal image vectors."""
    xi = (x1[:, :, None] * x2[:, None, :]).reshape(-1, 9)
    if len(xi) < 9:     # pad: the SVD of N x 9 needs N >= 9 for 9 values
        xi = np.vstack([xi, np.zeros((9 - len(xi), 9))])
    _, sv, vt = np.linalg.svd(xi, full_matrices=False)
    u, phi, v = rank_two(vt[-1].reshape(3, 3))
    return EightPoint(compose(u, phi, v), sv)


def eight_point(x1, x2) -> np.ndarray:
    """
    Return Hartley's normalized 8-point F in pixels (unit norm, rank 2).

    Convention of Eq. (10.61): ``(x1, y1, 1) F (x2, y2, 1)^T = 0`` (OpenCV's
    F is the transpose).  No outlier rejection; the LM of
    ``fundamental_matrix`` starts here.
    """
    x1, x2 = check_matches(x1, x2)
    frame = ImageFrame.of(x1, x2)
    est = eight_point_internal(*frame.to_internal(x1, x2))
    return normalized(frame.fundamental_to_pixels(est.matrix))


def normalized(fmat: np.ndarray) -> np.ndarray:
    """Return F / ||F|| with its largest-magnitude entry positive."""
    fmat = fmat / np.linalg.norm(fmat)
    k = np.argmax(np.abs(fmat))
    return fmat if fmat.flat[k] > 0 else -fmat
