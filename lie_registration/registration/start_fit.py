"""
How much of the source a candidate start puts on the target, and its polish.

The global start (features.py) finds candidate poses from feature matches
and judges them on the whole clouds, not on the features, which repeat on
walls and floors: ``Fitness(source, target, distance)(estimate)`` is the
fraction of (a sample of) the source points that land within ``distance``
of a target point; ``refine`` tightens a candidate by trimmed ICP on the
feature voxel centroids.  Both use the clouds' one KD-tree wrapper
(clouds/neighbours.py).
"""

import copy

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.estimation.checks import EstimationInputError
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.similarity import estimate_similarity

MIN_PAIRS = 10           # refine stops when fewer pairs form


class Fitness:
    """Fraction of (a sample of) source points near the target under S."""

    def __init__(self, source: Cloud, target: Cloud, distance: float,
                 sample: int = 3000):
        """Sample every k-th source point (about ``sample``); tree on use."""
        step = max(1, len(source) // sample)
        self.points = source.points[::step]
        self.target = target.points
        self.distance = distance
        self._tree = None

    def __call__(self, est: SimilarityEstimate) -> float:
        """Return the fraction of the sample within ``distance`` under est."""
        if self._tree is None:
            self._tree = NeighbourIndex(self.target)
        _, d2 = self._tree.nearest(est.apply(self.points))
        return float(np.mean(d2 < self.distance ** 2))


def refine(est: SimilarityEstimate, source: Cloud, target: Cloud,
           voxel: float, model: str, rounds: int = 10) -> SimilarityEstimate:
    """
    Tighten a start by trimmed ICP on the feature voxel centroids.

    Nearest target centroid of each mapped source centroid within a
    distance that starts at 3 feature voxels and shrinks by 0.7 per round
    down to one voxel; ML (isotropic) on those pairs.  Pairs beyond the
    distance are left out, so the parts outside a partial overlap do not
    pull (the robust start is good to a few degrees on the room fragment;
    this brings it to a fraction of one, which the local stage then
    keeps).  Returns ``est`` unchanged when too few pairs form.
    """
    src, _ = source.voxel_downsample(voxel, "mean", return_index=True)
    tgt, _ = target.voxel_downsample(voxel, "mean", return_index=True)
    tree = NeighbourIndex(tgt.points)
    limit = 3.0 * voxel
    current = est
    for _ in range(rounds):
        j, d2 = tree.nearest(current.apply(src.points))
        ok = d2 < limit ** 2
        if ok.sum() < MIN_PAIRS:
            break
        try:
            current = estimate_similarity(src.points[ok], tgt.points[j[ok]],
                                          model=model, initial=current,
                                          max_iterations=20,
                                          statistics=False)
        except EstimationInputError:
            break
        limit = max(voxel, 0.7 * limit)
    out = copy.copy(est)
    out.rotation, out.translation = current.rotation, current.translation
    out.scale = current.scale
    return out
