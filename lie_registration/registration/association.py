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
keeps each query's K nearest points from its last look-up in the tree
(clouds/neighbours.py) and answers from them while it can prove the
answer exact: a query that moved by delta from where it was looked up is
at least ``reach - delta`` from every point outside its candidates
(``reach``: the distance of the K-th), so the nearest candidate is the
nearest point when it lies within that (registration/kernels.py,
nearest_among).  Only the queries it cannot prove go back to the tree.
The answers are those of a tree query of every point (up to exact ties).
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

    def nearest(self, positions: np.ndarray, rows=None,
                max_distance: float = np.inf):
        """
        Return (index, squared distance) of each query's nearest point.

        ``positions`` (Q, 3) are the queries ``rows`` (None: all, in order)
        where they are now.  Exact where the distance is within
        ``max_distance``; beyond it, only the fact is (kernels.py).
        """
        sel = slice(None) if rows is None else rows
        points = self.index.points
        run = (kernels.nearest_among if kernels.enabled()
               else kernels.nearest_among_numpy)
        idx, d2, ok = run(positions, self.base[sel], self.candidates[sel],
                          self.reach[sel], points, max_distance)
        bad = np.flatnonzero(~ok)
        if len(bad):
            nbr, dd = self.index.knn(positions[bad], self.k)
            where = bad if rows is None else np.asarray(rows)[bad]
            self.base[where] = positions[bad]
            self.candidates[where] = nbr
            self.reach[where] = (np.sqrt(dd[:, -1]) if self.k < len(points)
                                 else np.inf)
            idx[bad] = nbr[:, 0]
            d2[bad] = dd[:, 0]
            self.lookups += len(bad)
        return idx, d2


class Associator:
    """Nearest-neighbour pairs of moving queries into one cloud's tree."""

    def __init__(self, index: NeighbourIndex, num_queries: int):
        """Pair queries 0..num_queries-1 with the points of ``index``."""
        self.index = index
        self.points = index.points
        self.cache = NearestCache(index, num_queries)

    def nearest(self, mapped: np.ndarray, max_distance: float, rows=None
                ) -> Pairs:
        """
        Return the pairs whose nearest point lies within max_distance.

        ``mapped`` are the queries ``rows`` (None: all) where they are now;
        the pairs' first indices count positions in ``mapped``.
        """
        idx, d2 = self.cache.nearest(mapped, rows, max_distance)
        ok = np.flatnonzero(d2 <= max_distance * max_distance)
        return Pairs(ok, idx[ok])


class SymmetricAssociator:
    """
    Nearest-neighbour pairs in both directions, pooled (module doc).

    ``pairs(estimate, max_distance)``: the forward pairs (mapped source ->
    nearest target within max_distance) and the reverse pairs (target ->
    nearest source within max_distance / s in the source frame, the same
    distance in the target frame): the forward pairs first, then the
    reverse pairs that are not already among them (mutual nearest
    neighbours appear once).  ``mapped`` is the source already mapped by
    ``estimate`` when the caller has it.
    """

    def __init__(self, source_index: NeighbourIndex,
                 target_index: NeighbourIndex):
        """Pair two clouds through their trees (built by the caller once)."""
        self.forward = Associator(target_index, len(source_index))
        self.reverse = Associator(source_index, len(target_index))
        self.num_target = len(target_index)

    def pairs(self, estimate: SimilarityEstimate, max_distance: float,
              mapped: Optional[np.ndarray] = None, source_subset=None,
              target_subset=None) -> Pairs:
        """
        Return the pooled pairs under ``estimate``.

        ``source_subset`` / ``target_subset`` (sorted index arrays)
        restrict the queries of each direction to those points (a random
        subsample for a cheaper estimate of how the pairs move,
        uncertainty.py).
        """
        src_pts = self.reverse.points
        tgt_pts = self.forward.points
        src_q = source_subset
        tgt_q = target_subset
        if mapped is None:
            mapped = estimate.apply(src_pts if src_q is None
                                    else src_pts[src_q])
        elif src_q is not None:
            mapped = mapped[src_q]
        fwd = self.forward.nearest(mapped, max_distance, src_q)
        back = _unmap(estimate, tgt_pts if tgt_q is None else tgt_pts[tgt_q])
        rev = self.reverse.nearest(back, max_distance / estimate.scale,
                                   tgt_q)
        # A reverse pair duplicates a forward one when the two points are
        # each other's nearest neighbours: drop those (O(n), no sort).
        src_fwd = fwd.source if src_q is None else src_q[fwd.source]
        partner = np.full(len(src_pts), -1, dtype=np.int64)
        partner[src_fwd] = fwd.target
        rev_src = rev.target
        rev_tgt = rev.source if tgt_q is None else tgt_q[rev.source]
        new = partner[rev_src] != rev_tgt
        return Pairs(np.concatenate([src_fwd, rev_src[new]]),
                     np.concatenate([fwd.target, rev_tgt[new]]))


def _unmap(estimate: SimilarityEstimate, points: np.ndarray) -> np.ndarray:
    """Map target points into the source frame: R^T (r' - t) / s."""
    return (points - estimate.translation) @ estimate.rotation \
        / estimate.scale
