"""
What a sparse sampling adds to a registration's error: the sandwich's blind spots.

The pair model (correspondence.surface_covariances) gives each point the
plane of its PAIR_K nearest neighbours: loose along it, tight along its
normal.  Two things it leaves out matter where the clouds are sampled
sparsely and unevenly (the rings of a spinning LiDAR, seen from two places):

1. **The pull of the along-surface offsets** (``association_bias``).  A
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
"""

import numpy as np

from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.sandwich import pair_gradients
from lie_registration.registration.correspondence import LINE_RATIO, PAIR_K
from lie_registration.registration.degeneracy import local_shapes

# The normals' tilt is taken as shared within cells of this many voxels:
# about the width of a PAIR_K neighbourhood of centroids a voxel apart.
TILT_CELL = 4.0
# The along-surface parts' share of a direction's stiffness counts at most
# up to 1 - HELD_FLOOR (held_displacement).
HELD_FLOOR = 0.5


def plane_shapes(points: np.ndarray, rows: np.ndarray):
    """
    Return the pair model's planes at ``points[rows]``.

    :returns: (eigenvalues (n, 3) ascending, eigenvectors (n, 3, 3) as
        columns, (n,) True where the neighbourhood is a plane, not a line)
        of the PAIR_K-neighbourhood covariances.
    """
    unique, inverse = np.unique(rows, return_inverse=True)
    values, vectors = np.linalg.eigh(local_shapes(points, unique, PAIR_K))
    values, vectors = values[inverse], vectors[inverse]
    return values, vectors, values[:, 1] >= LINE_RATIO * values[:, 2]


def tilt_sd(values: np.ndarray, vectors: np.ndarray, plane: np.ndarray,
            offsets: np.ndarray, k: int = PAIR_K) -> np.ndarray:
    """
    Return the sd of ``dn . u`` (module doc, 2.): zero for lines.

    ``values``, ``vectors``, ``plane``: plane_shapes of the points whose
    normals tilt; ``offsets`` (n, 3): each pair's offset ``u`` in their
    frame and units; ``k``: the points the normals were fitted to.
    """
    var = np.zeros(len(offsets))
    for j in (1, 2):
        along = np.einsum("ni,ni->n", offsets, vectors[:, :, j])
        var += along ** 2 / (k * np.maximum(values[:, j], 1e-300))
    return np.where(plane, np.sqrt(np.maximum(values[:, 0], 0.0) * var),
                    0.0)


class SamplingTerms:
    """The pairs of a fixed point with their planes: the two terms."""

    def __init__(self, source, target, source_cov, target_cov,
                 estimate: SimilarityEstimate, pairs):
        """Gather the pairs (source rows, target rows) and their planes."""
        si, ti = (np.asarray(p) for p in pairs)
        self.est = estimate
        self.p, self.q = source[si], target[ti]
        self.vs, self.vt = source_cov[si], target_cov[ti]
        self.target_planes = plane_shapes(target, ti)
        self.source_planes = plane_shapes(source, si)

    def residuals(self, est: SimilarityEstimate) -> np.ndarray:
        """Return q - (s R p + t) of every pair at ``est``."""
        return self.q - (est.scale * self.p @ est.rotation.T
                         + est.translation)

    def _gradient(self, est, target, labels=None, count=1) -> np.ndarray:
        if labels is None:
            labels = np.zeros(len(target), dtype=np.int64)
        return pair_gradients(self.p, target, self.vs, self.vt, est, None,
                              labels, count)

    def along_gradient(self, est: SimilarityEstimate) -> np.ndarray:
        """Return (7,) the gradient of the residuals' along-surface parts."""
        _, vectors, plane = self.target_planes
        n = vectors[:, :, 0]
        r = self.residuals(est)
        # Moving q by -n (n . r) leaves r's along-surface part P r; a line
        # (no surface known) keeps none.
        across = np.where(plane[:, None],
                          n * np.einsum("ni,ni->n", n, r)[:, None], r)
        return self._gradient(est, self.q - across)[:, 0]

    def along_rms(self) -> float:
        """Return the RMS along-surface offset of the plane pairs (m)."""
        _, vectors, plane = self.target_planes
        n = vectors[plane, :, 0]
        r = self.residuals(self.est)[plane]
        along = r - n * np.einsum("ni,ni->n", n, r)[:, None]
        return float(np.sqrt(np.mean(np.sum(along ** 2, axis=1)))) \
            if len(r) else 0.0

    def tilt_meat(self, labels: np.ndarray, count: int) -> np.ndarray:
        """
        Return the (7, 7) meat of the normals' tilt (module doc, 2.).

        ``labels``: each pair's cell of TILT_CELL voxels (of ``count``).
        """
        est = self.est
        r, s = est.rotation, est.scale
        resid = self.residuals(est)
        vt, et, pt = self.target_planes
        vs, es, ps = self.source_planes
        sd_t = tilt_sd(vt, et, pt, resid)
        sd_s = tilt_sd(vs, es, ps, resid @ r / s)
        # The source's normal error moves r by s R (dn_s . u_s) n_s: as a
        # shift of the target point, which the gradient is linear in.
        shifts = (et[:, :, 0] * sd_t[:, None],
                  (es[:, :, 0] @ r.T) * (s * sd_s)[:, None])
        meat = np.zeros((7, 7))
        for shift in shifts:
            plus, minus = (self._gradient(est, self.q + sign * shift,
                                          labels, count)
                           for sign in (1.0, -1.0))
            cells = 0.5 * (plus - minus)
            meat += cells @ cells.T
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
