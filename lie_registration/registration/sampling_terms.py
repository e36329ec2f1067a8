"""
What a sparse sampling adds to a registration's error: the sandwich's blind spots.

The pair model (correspondence.surface_covariances) gives each point the
plane of its PAIR_K nearest neighbours: loose along it, tight along its
normal.  Two things it leaves out matter where the clouds are sampled
sparsely and unevenly (the rings of a spinning LiDAR, seen from two places):

1. **The pull of the along-surface offsets** (``along_gradient``).  A
   query's nearest neighbour on another scan's rings is offset along the
   surface by up to half the ring spacing, and the offsets of two ring
   patterns taken from different places do not average out: their weight
   (the plane's in-plane variance is finite) pulls the estimate the same
   way in every trial (pitch and forward translation on 16-beam street
   scans, with a noise-free scan too).  No spread of the gradient shows a
   bias, but the pull is measured: ``F = sum_a J_a^T W_a P_a r_a``, the
   gradient of the residuals' along-surface parts (``P_a = I - n n^T``,
   the target's normal; nothing on a line, one ring alone, whose surface
   the pair model does not know).
   The normal residuals hold the estimate against it with the stiffness
   ``A - H_in`` (A the fixed point's, H_in the along-surface parts' own,
   at least HELD_FLOOR of A's), so the estimate is displaced by ``b =
   (A - H_in)^-1 F``.  Its square ``b b^T`` is added to the covariance:
   the mean squared error of a biased estimate.
2. **The tilt of the fitted normals** (``tilt_meat``).  A normal fitted to
   k noisy points is tilted by ``dn`` of covariance ``l0 S^-1`` (``S = k
   C`` the in-plane scatter of the neighbourhood, ``l0`` its spread along
   the normal), so a pair offset by ``u`` along the plane carries a
   normal residual ``dn . u`` of variance ``l0 (u . e1)^2 / (k l1) + l0
   (u . e2)^2 / (k l2)``, the prediction variance of a fitted plane, which
   no noise model of the points contains.  It is small where the nearest
   neighbour is within the neighbourhood (dense sampling) and a full
   noise's worth where the query falls between two rings.  Pairs whose
   normals are fitted to overlapping neighbourhoods share the tilt: the
   gradient it causes is summed in cells of TILT_CELL voxels and added to
   the sandwich's meat, once for each cloud's normals.  Lines have no
   normal in the pair model and no such term.

The planes are those the pair model fitted when the clouds were prepared
(each normal and ``l0 S^+ / k`` from the same eigenvalues: Planes), so no
neighbourhood is searched again.  F, a sum whose parts cancel, is taken on
all pairs; ``H_in`` (a stiffness, like A) and the tilt's meat on a random
subsample of the stiffness's size, scaled to all pairs (the meat less
what the subsampling adds to it: ``tilt_meat``).

b is left out of what the verdict judges (``Uncertainty.spread``,
verdict.py): it is a pull the fit cannot see, not a spread of poses that
fit equally well.
"""

from typing import Callable, Optional, Tuple

import numpy as np

from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.sandwich import pair_gradients

# The normals' tilt is taken as shared within cells of this many voxels:
# about the width of a PAIR_K neighbourhood of centroids a voxel apart.
TILT_CELL = 4.0
# The along-surface parts' share of a direction's stiffness counts at most
# up to 1 - HELD_FLOOR (held_displacement).
HELD_FLOOR = 0.5


# (rows, tilts=True) -> the planes a cloud's pair model fitted at those
# points, (normals, tilt covariances) as correspondence.surface_covariances
# gives them (zero for lines), or the normals alone.
Planes = Callable[..., object]


def array_planes(planes: Optional[Tuple[np.ndarray, np.ndarray]]
                 ) -> Optional[Planes]:
    """Return the Planes of a cloud's (normals, tilts) arrays (None: None)."""
    if planes is None:
        return None
    normals, tilts = planes

    def read(rows, with_tilts=True):
        return (normals[rows], np.take(tilts, rows, axis=0)) if with_tilts \
            else normals[rows]
    return read


def tilt_sd(tilts: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """
    Return the sd of ``dn . u`` (module doc, 2.): zero for lines.

    ``tilts``: the covariances of the normals' tilt (Planes);
    ``offsets`` (n, 3): each pair's offset ``u`` in their frame and units.
    """
    var = np.sum((tilts @ offsets[:, :, None])[:, :, 0] * offsets, axis=1)
    return np.sqrt(np.maximum(var, 0.0))


class SamplingTerms:
    """The pairs of a fixed point with their planes: the two terms."""

    def __init__(self, source, target, source_cov, target_cov,
                 estimate: SimilarityEstimate, pairs,
                 planes: Tuple[Optional[Planes], Optional[Planes]]):
        """
        Gather the pairs (source rows, target rows) and the target normals.

        ``planes``: the (source, target) Planes of their pair models; None
        for a cloud without one (no fitted normal: no tilt; no target
        planes: no along-surface pull either).
        """
        self.est = estimate
        self.clouds = (source, target)
        self.covs = (source_cov, target_cov)
        self.planes = planes
        self._pairs(tuple(np.asarray(p) for p in pairs))

    def _pairs(self, rows) -> None:
        self.rows = rows
        self.surface = None
        if self.planes[1] is not None:
            # The pairs whose target has a plane; a line (no surface known,
            # n = 0) has no along-surface part.
            normals = self.planes[1](rows[1], False)
            plane = normals.any(axis=1)
            on = tuple(r[plane] for r in rows)
            self.surface = (self.clouds[0][on[0]], self.clouds[1][on[1]],
                            normals[plane], on)

    def subset(self, rows: np.ndarray) -> "SamplingTerms":
        """Return the terms of the pairs ``rows`` alone."""
        out = object.__new__(SamplingTerms)
        out.est, out.clouds, out.covs, out.planes = (
            self.est, self.clouds, self.covs, self.planes)
        out._pairs(tuple(r[rows] for r in self.rows))
        return out

    def _along(self, est: SimilarityEstimate):
        """Return the plane pairs' (along-surface residuals, gradient)."""
        p, q, n, rows = self.surface
        r = q - (est.scale * p @ est.rotation.T + est.translation)
        across = n * np.sum(n * r, axis=1)[:, None]
        # Moving q by -n (n . r) leaves r's along-surface part P r.
        return r - across, pair_gradients(
            p, q - across, *self.covs, est, None,
            np.zeros(len(p), dtype=np.int64), 1, cov_pairs=rows)[:, 0]

    def along_gradient(self, est: SimilarityEstimate) -> np.ndarray:
        """Return (7,) the gradient of the residuals' along-surface parts."""
        if self.surface is None or not len(self.surface[0]):
            return np.zeros(7)
        return self._along(est)[1]

    def pull(self):
        """
        Return (F, b's bound) at the estimate.

        F: along_gradient; the bound: the plane pairs' RMS along-surface
        offset (m).
        """
        if self.surface is None or not len(self.surface[0]):
            return np.zeros(7), 0.0
        along, force = self._along(self.est)
        return force, float(np.sqrt(np.mean(np.sum(along ** 2, axis=1))))

    def tilt_meat(self, labels: np.ndarray, count: int,
                  fraction: float = 1.0) -> np.ndarray:
        """
        Return the (7, 7) meat of the normals' tilt (module doc, 2.).

        ``labels``: each pair's cell of TILT_CELL voxels (of ``count``).
        ``fraction``: these pairs' share of all, drawn at random: the
        cells' sums are scaled to all pairs and the part their sampling
        adds, ``(1/f) (1/f - 1) sum_a d_a d_a^T`` for pairs' responses
        d_a, taken off (the meat of all pairs, in expectation).
        """
        est = self.est
        r, s = est.rotation, est.scale
        p, q = (c[i] for c, i in zip(self.clouds, self.rows))
        resid = q - (s * p @ r.T + est.translation)
        meat = np.zeros((7, 7))
        # The target's normal error moves r by n_t (dn_t . u), the
        # source's by s R (dn_s . u_s) n_s: as a shift of the target
        # point, which the gradient is linear in.  Each cloud's normals
        # tilt independently of the other's.
        for side, offsets, lift in ((1, resid, lambda n: n),
                                    (0, resid @ r / s,
                                     lambda n: s * n @ r.T)):
            if self.planes[side] is None:
                continue
            normal, tilts = self.planes[side](self.rows[side])
            shift = lift(normal) * tilt_sd(tilts, offsets)[:, None]
            plus, minus = (pair_gradients(p, q + sign * shift,
                                          *self.covs, est,
                                          cov_pairs=self.rows)
                           for sign in (1.0, -1.0))
            each = 0.5 * (plus - minus)
            cells = np.stack([np.bincount(labels, weights=row,
                                          minlength=count)
                              for row in each]) / fraction
            meat += cells @ cells.T - (each @ each.T) * (
                (1.0 / fraction - 1.0) / fraction)
        values, vectors = np.linalg.eigh(0.5 * (meat + meat.T))
        meat = (vectors * np.maximum(values, 0.0)) @ vectors.T
        return meat * (count / max(count - 1.0, 1.0))


def held_displacement(stiffness: np.ndarray, along: np.ndarray,
                      force: np.ndarray) -> np.ndarray:
    """
    Return b = (A - H_in)^-1 F (module doc, 1.).

    ``stiffness`` A, ``along`` H_in (the along-surface gradient's slope,
    pairs fixed) and ``force`` F on the free parameters.  In A's metric
    the held fraction of each direction's stiffness is kept within
    [HELD_FLOOR, 1]: where the along-surface parts carry most of the
    stiffness the linear hold is no longer a measure of the pull.
    """
    chol = np.linalg.cholesky(stiffness)
    inv = np.linalg.inv(chol)
    held = inv @ (stiffness - 0.5 * (along + along.T)) @ inv.T
    values, vectors = np.linalg.eigh(0.5 * (held + held.T))
    values = np.clip(values, HELD_FLOOR, 1.0)
    whitened = (vectors / values) @ vectors.T
    return inv.T @ whitened @ (inv @ force)
