"""
Nearest-neighbour queries on a cloud: one KD-tree.

``NeighbourIndex(points)`` builds the tree once; ``nearest(queries)`` gives
each query's nearest point and squared distance, ``knn(queries, k)`` the k
nearest.  The tree is small_gicp's (``small_gicp.KdTree``, nanoflann-based
C++), the fastest of the trees benchmarks/bench_kdtree.py compares
(scipy's cKDTree, Open3D's tensor NNS) for both queries.  Without
small_gicp installed, scipy's cKDTree serves (same answers up to ties).
No tree is written here.

Threads: 1 unless asked; small_gicp's OpenMP pool costs more than it
gains on small batches of a loaded machine, so ``workers`` applies only to
batches of at least ``PARALLEL_QUERIES`` points.
"""

from typing import Tuple

import numpy as np

try:
    import small_gicp
except ImportError:                 # pragma: no cover - a bench/core extra
    small_gicp = None

# "small_gicp" or "scipy": the library that answers the queries.
BACKEND = "small_gicp" if small_gicp is not None else "scipy"


class NeighbourIndex:
    """A KD-tree over (M, 3) points, built once, queried many times."""

    # Below this many queries a thread pool costs more than it saves.
    PARALLEL_QUERIES = 50000

    def __init__(self, points: np.ndarray, workers: int = 1,
                 backend: str = BACKEND):
        """Index the points; ``workers`` threads for large batches."""
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self.workers = max(1, int(workers))
        self.backend = backend
        if backend == "small_gicp":
            self._tree = small_gicp.KdTree(self.points, 1)
        elif backend == "scipy":
            from scipy.spatial import cKDTree
            self._tree = cKDTree(self.points)
        else:
            raise ValueError(f"backend must be small_gicp or scipy, got "
                             f"{backend!r}")

    def __len__(self) -> int:
        """Return the number of indexed points."""
        return len(self.points)

    def _threads(self, queries: np.ndarray) -> int:
        return self.workers if len(queries) >= self.PARALLEL_QUERIES else 1

    def knn(self, queries: np.ndarray, k: int
            ) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return (indices (Q, k) int64, squared distances (Q, k)), nearest first.

        ``k`` must not exceed the number of indexed points.
        """
        queries = np.ascontiguousarray(queries, dtype=np.float64)
        if not 1 <= k <= len(self):
            raise ValueError(f"k must be in [1, {len(self)}], got {k}")
        if len(queries) == 0:
            return np.zeros((0, k), dtype=np.int64), np.zeros((0, k))
        if self.backend == "small_gicp":
            idx, d2 = self._tree.batch_knn_search(queries, k,
                                                  self._threads(queries))
            return idx.view(np.int64).reshape(len(queries), k), \
                d2.reshape(len(queries), k)
        dist, idx = self._tree.query(queries, k=k,
                                     workers=self._threads(queries))
        return (np.asarray(idx, dtype=np.int64).reshape(len(queries), k),
                np.square(dist).reshape(len(queries), k))

    def nearest(self, queries: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Return (index (Q,) int64, squared distance (Q,)) of the nearest."""
        idx, d2 = self.knn(queries, 1)
        return idx[:, 0], d2[:, 0]
