"""
Nearest-neighbour pairs between two clouds, each cloud's tree built once.

Pairs are formed in both directions (``SymmetricAssociator``): every
mapped source point with its nearest target point and every target point
with its nearest source point.  One-sided nearest neighbours on noisy
curved surfaces are biased: the nearest of the noisy target points lies
on the denser, concave side, which shrinks the target towards the source
(measured: scale -0.45 % from source to target, +0.41 % from target to
source, at noise 1 % of a 0.35 m object); pooled, the two biases cancel
to first order (-0.02 %).

A registration asks for the nearest neighbours of the same points many
times, each time moved a little (an outer iteration, a step of the
stiffness's finite differences, the verdict's overlap).  ``NearestCache``
keeps K candidates of each query from its last look-up in the tree
(clouds/neighbours.py) and answers from them while it can prove the
answer exact: a query that moved by delta from where it was looked up is
at least ``reach - delta`` from every point outside its candidates, so
the nearest candidate is the nearest point when it lies within that
(registration/kernels.py, nearest_among).  Only the queries it cannot
prove go back to the tree.  The answers are those of a tree query of every
point (up to exact ties).
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np

from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import kernels

# Candidates kept per query: enough that a query can move by about a
# voxel before it goes back to the tree.
CANDIDATES = 6


@dataclass
class Pairs:
    """Index pairs (source, target)."""

    source: np.ndarray          # (M,) indices into the source
    target: np.ndarray          # (M,) indices into the target
    # (sum W, sum W e) at the estimate that gated them, when the gate had
    # them (correspondence.gate): the best translation at its R and s.
    translation_sums: Optional[tuple] = None

    def select(self, mask: np.ndarray) -> "Pairs":
        """Return the pairs where ``mask`` is true."""
        return Pairs(self.source[mask], self.target[mask])


class NearestCache:
    """Exact nearest neighbours of moving queries (module doc)."""

    def __init__(self, index: NeighbourIndex, num_queries: int,
                 k: int = CANDIDATES):
        """Cache for queries 0..num_queries-1 into ``index``'s points."""
        self.index = index
        self.k = max(1, min(int(k), len(index)))
        self.base = np.full((num_queries, 3), np.nan)
        self.candidates = np.zeros((num_queries, self.k), dtype=np.int64)
        self.reach = np.full(num_queries, -1.0)
        self.lookups = 0                # queries answered by the tree

    def nearest(self, points: np.ndarray, a=None, b=None, rows=None,
                max_distance: float = np.inf):
        """
        Return (index, squared distance, position) of each query's nearest.

        The queries are ``a @ points[rows[q]] + b`` (``a`` None: the
        identity; ``b`` None: zero; ``rows`` None: all, in order), their
        positions the last array.  Exact where the distance is within
        ``max_distance``; beyond it, only the fact is (kernels.py).
        """
        rows = (np.arange(len(points)) if rows is None
                else np.asarray(rows, dtype=np.int64))
        a = np.eye(3) if a is None else a
        b = np.zeros(3) if b is None else b
        run = (kernels.nearest_among if kernels.enabled()
               else kernels.nearest_among_numpy)
        idx, d2, ok, pos = run(points, rows, a, b, self.base,
                               self.candidates, self.reach,
                               self.index.points, max_distance)
        bad = np.flatnonzero(~ok)
        if len(bad):
            where = rows[bad]
            nbr, dd = self.index.knn(pos[bad], self.k)
            self.base[where] = pos[bad]
            self.candidates[where] = nbr
            self.reach[where] = (np.sqrt(dd[:, -1]) if self.k < len(
                self.index) else np.inf)
            idx[bad] = nbr[:, 0]
            d2[bad] = dd[:, 0]
            self.lookups += len(bad)
        return idx, d2, pos


class SymmetricAssociator:
    """
    Nearest-neighbour pairs in both directions, pooled (module doc).

    ``pairs(estimate, max_distance)``: the forward pairs (mapped source ->
    nearest target within max_distance) and the reverse pairs (target ->
    nearest source within max_distance / s in the source frame, the same
    distance in the target frame): the forward pairs first, then the
    reverse pairs that are not already among them (mutual nearest
    neighbours appear once).  ``mapped`` then holds the forward queries'
    positions: the source points (the queried rows) mapped by the
    estimate.
    """

    def __init__(self, source_index: NeighbourIndex,
                 target_index: NeighbourIndex):
        """Pair two clouds through their trees (built by the caller once)."""
        self.forward = NearestCache(target_index, len(source_index))
        self.reverse = NearestCache(source_index, len(target_index))
        self.source = source_index.points
        self.target = target_index.points
        self.mapped = None

    def pairs(self, estimate: SimilarityEstimate, max_distance: float,
              source_subset=None, target_subset=None) -> Pairs:
        """
        Return the pooled pairs under ``estimate``.

        ``source_subset`` / ``target_subset`` (sorted index arrays)
        restrict the queries of each direction to those points (a random
        subsample for a cheaper estimate of how the pairs move,
        uncertainty.py).
        """
        s = estimate.scale
        fwd, back = maps(estimate)
        f_idx, f_d2, self.mapped = self.forward.nearest(
            self.source, *fwd, source_subset, max_distance)
        r_idx, r_d2, _ = self.reverse.nearest(
            self.target, *back, target_subset, max_distance / s)
        f_rows = (np.arange(len(self.source)) if source_subset is None
                  else source_subset)
        r_rows = (np.arange(len(self.target)) if target_subset is None
                  else target_subset)
        pool = (kernels.pool_pairs if kernels.enabled()
                else kernels.pool_pairs_numpy)
        back_distance = max_distance / s
        si, ti = pool((f_rows, f_idx, f_d2, max_distance * max_distance),
                      (r_rows, r_idx, r_d2, back_distance * back_distance),
                      len(self.source))
        return Pairs(si, ti)


def maps(estimate: SimilarityEstimate):
    """
    Return ((A, b), (A', b')): the estimate and its inverse as affine maps.

    ``A r + b = s R r + t`` maps source into target coordinates, ``A' r' +
    b' = R^T (r' - t) / s`` back.
    """
    r, t, s = estimate.rotation, estimate.translation, estimate.scale
    back = r.T / s
    return (s * r, t), (back, -back @ t)
