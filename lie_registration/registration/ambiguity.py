"""
A second pose that explains the clouds nearly as well: symmetric scenes.

Every local test of a registration (overlap, residuals, the covariance)
passes alike at each pose that a symmetry of the scene maps onto itself:
a room turned by 180 deg matches its walls, floor and ceiling, and only
the furniture disagrees.  ``alternative(...)`` tries the poses such a
symmetry would give and returns the best one that fits nearly as well as
the estimate:

1. the *overlap*: the source points (a fixed sample of ``SAMPLE``) that
   land within ``FIT_VOXELS`` of the target under the estimate; its
   principal axes and its centre (the middle of its 1st-99th percentile
   box along those axes, which furniture moves less than the centroid);
2. the *turns*: 180 deg about each principal axis, and 90 deg both ways
   about an axis whose two other spreads are within ``SQUARE`` of each
   other (a square floor);
3. each turned pose is scored by its *fit*, the fraction of the sample
   within ``FIT_VOXELS`` of the target, after a short trimmed rigid ICP
   (the symmetry is approximate: a turned room sits a little off) on
   ``ICP_SAMPLE`` of the points, and kept when that fit is at least
   ``AMBIGUOUS`` times the estimate's; the best one kept is polished by
   the ICP on the whole sample and named.

A turn that the ICP brings back to the estimate is not distinct (it must
end more than ``DISTINCT`` away).  The returned ``Alternative`` names the
turn and carries the alternative pose itself.
"""

from dataclasses import dataclass
from typing import Iterator, Optional, Tuple

import numpy as np

from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.estimation import so3
from lie_registration.estimation.closed_form import svd_rotation
from lie_registration.estimation.estimate import SimilarityEstimate

SAMPLE = 1500               # source points scored
ICP_SAMPLE = 300            # of them, the ones the ICP pairs
FIT_VOXELS = 2.0            # a point fits within this many voxels
# An alternative that fits at least this fraction of what the estimate
# fits makes the result ambiguous.
AMBIGUOUS = 0.97
# Before its ICP, a turned pose must fit this fraction of the estimate's
# fit within the loose distance (cheap: most turns of an asymmetric scene
# stop here).
SCREEN = 0.5
LOOSE_VOXELS = 6.0          # the ICP's first pair distance, in voxels
ROUNDS = 6                  # ICP rounds from the loose distance down
SQUARE = 0.25               # spreads within this ratio: a 90-deg turn too
DISTINCT = np.radians(10.0)  # an alternative's rotation from the estimate


@dataclass
class Alternative:
    """A second pose and how well it fits beside the estimate."""

    estimate: SimilarityEstimate     # the alternative S_target_source
    angle: float                     # the turn (rad) ...
    axis: np.ndarray                 # ... about this unit axis ...
    centre: np.ndarray               # ... through this point (target frame)
    fit: float                       # its fraction of points within reach
    own_fit: float                   # the estimate's

    @property
    def ratio(self) -> float:
        """Return the alternative's fit over the estimate's."""
        return self.fit / self.own_fit

    def reason(self) -> str:
        """Return the verdict's sentence that names the alternative."""
        ax = self.axis
        return (f"ambiguous: a second pose, this one turned "
                f"{np.degrees(self.angle):.0f} deg about the axis "
                f"({ax[0]:.2f}, {ax[1]:.2f}, {ax[2]:.2f}) through the "
                f"overlap's centre (result.alternative), fits "
                f"{100 * self.ratio:.0f} % as many points "
                f"({100 * self.fit:.0f} % of the source within "
                f"{FIT_VOXELS:g} voxels of the target, against "
                f"{100 * self.own_fit:.0f} %): the scene is symmetric up to "
                "a small part of it")


def alternative(source: np.ndarray, target: NeighbourIndex,
                est: SimilarityEstimate, voxel: float
                ) -> Tuple[Optional[Alternative], float]:
    """
    Return (the best ambiguous alternative or None, its fit ratio).

    ``source``: the source points; ``target``: a NeighbourIndex over the
    target points; ``voxel``: the registration's voxel (target units).
    The ratio is that of the best distinct turn tried (0.0 when none got
    past the screen), whether or not it reaches ``AMBIGUOUS``.
    """
    step = max(1, len(source) // SAMPLE)
    mapped = est.apply(np.asarray(source)[::step])
    reach = FIT_VOXELS * voxel
    _, d2 = target.nearest(mapped)
    inside = d2 <= reach * reach
    own = float(np.mean(inside))
    if inside.sum() < 10:
        return None, 0.0
    best, best_ratio = None, 0.0
    loose = LOOSE_VOXELS * voxel
    few = max(1, len(mapped) // ICP_SAMPLE)
    for angle, axis, centre in turns(mapped[inside]):
        q = so3.exp(angle * axis)
        moved = (mapped - centre) @ q.T + centre
        _, d2 = target.nearest(moved[::few])
        if np.mean(d2 <= loose * loose) < SCREEN * own:
            continue
        r, t = _icp(moved[::few], target, loose, reach)
        if so3.angle(r @ q) < DISTINCT:
            continue                 # the ICP went back to the estimate
        _, d2 = target.nearest(moved @ r.T + t)
        fit = float(np.mean(d2 <= reach * reach))
        if fit / own > best_ratio:
            best_ratio = fit / own
            best = (angle, axis, centre, q, r, t)
    if best is None or best_ratio < AMBIGUOUS:
        return None, best_ratio
    angle, axis, centre, q, r, t = best
    # the named pose: the ICP once more, on the whole sample
    moved = (mapped - centre) @ q.T + centre
    dr, dt = _icp(moved @ r.T + t, target, 2.0 * reach, reach)
    r, t = dr @ r, dr @ t + dt
    _, d2 = target.nearest(moved @ r.T + t)
    turn = r @ q
    pose = SimilarityEstimate(
        rotation=turn @ est.rotation,
        translation=r @ (q @ (est.translation - centre) + centre) + t,
        scale=est.scale, model=est.model)
    fit = float(np.mean(d2 <= reach * reach))
    return Alternative(pose, angle, axis, centre, fit, own), fit / own


def turns(points: np.ndarray) -> Iterator[Tuple[float, np.ndarray,
                                                np.ndarray]]:
    """
    Yield (angle, unit axis, centre) of the turns a symmetry would allow.

    180 deg about each principal axis of the points; 90 deg both ways about
    an axis whose other two spreads (standard deviations) are within
    SQUARE of each other.  The centre is the middle of the points' 1st-99th
    percentile box in the principal frame.
    """
    mean = points.mean(axis=0)
    values, vectors = np.linalg.eigh(np.cov((points - mean).T))
    local = (points - mean) @ vectors
    lo, hi = np.percentile(local, [1.0, 99.0], axis=0)
    centre = mean + vectors @ (0.5 * (lo + hi))
    sd = np.sqrt(np.maximum(values, 0.0))
    for k in range(3):
        yield np.pi, vectors[:, k], centre
    for k in range(3):
        a, b = sd[(k + 1) % 3], sd[(k + 2) % 3]
        if min(a, b) >= (1.0 - SQUARE) * max(a, b):
            yield 0.5 * np.pi, vectors[:, k], centre
            yield -0.5 * np.pi, vectors[:, k], centre


def _icp(points: np.ndarray, target: NeighbourIndex, loose: float,
         reach: float) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return (R, t): trimmed rigid ICP of points onto the target.

    Pairs within a distance that shrinks geometrically from ``loose`` to
    ``reach`` over ROUNDS rounds; each round the least-squares rotation
    (N&K Appendix B) and translation of the pairs.
    """
    r, t = np.eye(3), np.zeros(3)
    tgt = target.points
    for k in range(ROUNDS):
        limit = loose * (reach / loose) ** (k / max(ROUNDS - 1, 1))
        moved = points @ r.T + t
        j, d2 = target.nearest(moved)
        ok = d2 <= limit * limit
        if ok.sum() < 3:
            break
        a, b = moved[ok], tgt[j[ok]]
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        dr = svd_rotation(a - ca, b - cb)
        r, t = dr @ r, dr @ (t - ca) + cb
    return r, t
