"""
Image matches: input checks and the internal image frame (the scale f0).

``check_matches`` turns two (N, 2) pixel arrays into float64 arrays or
raises ``EpipolarInputError`` (a ValueError) naming the argument, the shape
or the row at fault.  ``ImageFrame`` is the internal coordinate change of
Sec. 10.7: the paper writes image points as ``x = (x/f0, y/f0, 1)``
(Eq. (10.61)) with an arbitrary scale constant f0 "for numerical
stability".  We also move each image's origin to the centroid of its
points (Hartley's normalization, ref. [8]) and take one f0 for both
images, the RMS distance of the points from their centroids.  A common f0
keeps the Sampson error exact: in pixels it is f0 times its value in the
internal frame (the f0^2 of Eq. (10.62)), and translations leave it alone.
"""

from dataclasses import dataclass

import numpy as np

from lie_registration.errors import LieRegistrationError

Pixels = np.ndarray   # (N, 2)
Homogeneous = np.ndarray   # (N, 3): (x/f0, y/f0, 1)


class EpipolarInputError(LieRegistrationError, ValueError):
    """Image matches or a matrix are malformed; the message names what."""


MIN_MATCHES = 8


def check_matches(x1, x2, minimum: int = MIN_MATCHES):
    """
    Return x1, x2 as float64 (N, 2) arrays, or raise EpipolarInputError.

    Both must be finite (N, 2) pixel coordinates of the same length N, with
    N >= ``minimum`` (8 for F: it has 7 degrees of freedom, and the
    8-point start needs 8).
    """
    out = []
    for name, x in (("x1", x1), ("x2", x2)):
        try:
            a = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise EpipolarInputError(f"{name} is not numeric: {err}") \
                from None
        if a.ndim != 2 or a.shape[1] != 2:
            raise EpipolarInputError(f"{name} must have shape (N, 2) (pixel "
                                     f"x, y), got {a.shape}")
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            row = int(np.argmax(bad))
            raise EpipolarInputError(
                f"{name} has {int(bad.sum())} non-finite rows (first: row "
                f"{row} = {a[row].tolist()})")
        out.append(a)
    if len(out[0]) != len(out[1]):
        raise EpipolarInputError(f"x1 has {len(out[0])} points and x2 "
                                 f"{len(out[1])}: matches come in pairs")
    if len(out[0]) < minimum:
        raise EpipolarInputError(f"{len(out[0])} matches given, at least "
                                 f"{minimum} are needed")
    return out[0], out[1]


def check_matrix(matrix, name: str = "matrix") -> np.ndarray:
    """Return a finite, non-zero 3x3 float64 matrix or raise."""
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise EpipolarInputError(f"{name} is not numeric: {err}") from None
    if m.shape != (3, 3) or not np.all(np.isfinite(m)) or not m.any():
        raise EpipolarInputError(f"{name} must be a finite non-zero 3x3 "
                                 f"matrix, got {m.tolist()}")
    return m


@dataclass(frozen=True)
class ImageFrame:
    """
    The internal frame ``x = ((u - c1) / f0, (v - c1') / f0, 1)``.

    ``t1``, ``t2`` are the 3x3 maps from homogeneous pixels ``(u, v, 1)``
    of image 1 and 2 to the internal vectors; F in pixels is
    ``t1^T F_internal t2`` up to scale.
    """

    f0: float
    t1: np.ndarray
    t2: np.ndarray

    @classmethod
    def of(cls, x1: Pixels, x2: Pixels) -> "ImageFrame":
        """Return the frame of two point sets (centroids, common RMS f0)."""
        c1, c2 = x1.mean(axis=0), x2.mean(axis=0)
        spread = np.sqrt(0.5 * (np.mean(np.sum((x1 - c1) ** 2, axis=1))
                                + np.mean(np.sum((x2 - c2) ** 2, axis=1))))
        # sqrt(2): each coordinate is of order 1, as in Hartley's [8].
        f0 = float(spread / np.sqrt(2.0)) if spread > 0 else 1.0
        return cls(f0, _affine(c1, f0), _affine(c2, f0))

    def to_internal(self, x1: Pixels, x2: Pixels):
        """Return the (N, 3) internal vectors of both images."""
        return _apply(self.t1, x1), _apply(self.t2, x2)

    def fundamental_to_pixels(self, f_internal: np.ndarray) -> np.ndarray:
        """Return ``t1^T F t2`` (not normalized)."""
        return self.t1.T @ f_internal @ self.t2

    def fundamental_to_internal(self, f_pixels: np.ndarray) -> np.ndarray:
        """Return ``t1^-T F t2^-1`` (not normalized)."""
        return np.linalg.solve(self.t1.T, f_pixels) @ np.linalg.inv(self.t2)


def _affine(centre: np.ndarray, f0: float) -> np.ndarray:
    return np.array([[1.0 / f0, 0.0, -centre[0] / f0],
                     [0.0, 1.0 / f0, -centre[1] / f0],
                     [0.0, 0.0, 1.0]])


def _apply(t: np.ndarray, x: Pixels) -> Homogeneous:
    return np.column_stack([x @ t[:2, :2].T + t[:2, 2], np.ones(len(x))])
