"""
The surface a noisy voxel cloud samples: each centroid moved onto it.

Nearest neighbours between two noisy samplings of a curved surface are
biased: the nearest noisy point of the other cloud lies on the side where
that cloud's points are densest, and how far it reaches for it depends on
the cloud's density.  Pooling both directions cancels the two biases only
when the clouds are equally dense; a range scan subsampled to 70 % and
50 % (or two scans from different distances) is not, and the fixed point
of the association amplifies what is left by H / A (uncertainty.py):
-0.24 % of scale at noise 1 % of the extent and an explicit voxel of
extent / 60 on a scanned object, +0.15 % with the densities swapped,
nothing at noise 0.1 %.  The voxel grid adds its own share: a cloud
voxelized at a step finer than its noise fills a shell of off-surface
voxels, more of them the denser it is, and on a convex surface the outer
shell holds more voxels than the inner one.

``surface_positions`` removes the cause, the noisy shell: each centroid
moves along the normal of its neighbourhood (the centroids within
``RADIUS`` voxels, at most ``K``) to the neighbourhood's mean offset
weighted by the inverse normal variances ``1 / n^T V_k n`` (for voxel means
``V / n``: each centroid counts by the points it stands for, so the mean is
that of the points, whatever their density).  Its covariance is kept: the
mean's variance along the normal, ``1 / sum w``, would hold for independent
neighbours, but neighbouring centroids share their neighbours, and a
registration covariance built on it comes out about twice too small in d^2
on the object and the room (bench_trust.py calibration).
Both clouds then sample the same thin surface (the source at ``voxel / s``:
the neighbourhood is the same part of the scene), and nearest neighbours
on it have no side to prefer: +0.02 %, -0.06 %, +0.02 % at s = 0.5, 1, 2
on that scan.  RADIUS reaches across a shell as thick as the noise allows
at the coarse voxels users set (1.5 voxels left -0.07 % to -0.10 %).
Neighbourhoods of fewer than MIN_NEIGHBOURS centroids and lines (one ring
of a spinning LiDAR: ``l2 < LINE_RATIO l1``) stay where they are; a cloud
whose shell is thinner than THIN voxels (a LiDAR scan at its voxel: its
noise is centimetres, its voxel decimetres) is returned as it is.  Every
other neighbourhood moves, whatever its spread along the normal (an
edge, a curved patch, two faces of a thin slab within reach): a rule that
left the widely spread ones alone would decide by the centroids' own
variances ``V / n``, which shrink with the density, so the denser cloud
would keep more of its shell than the sparser one, the very bias this
step removes (-0.5 % of scale on the scanned object at a voxel of
extent / 40, where the noise's shell is a voxel thick; +0.08 % moving
every neighbourhood), and the slab of a floor, its faces merged or not by
where the voxel grid cuts them, would stay as the grid left it.
"""

from typing import Optional, Tuple

import numpy as np

from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.registration import kernels, surface_kernels
from lie_registration.registration.correspondence import LINE_RATIO

RADIUS = 2.5          # voxels: the neighbourhood a centroid is moved within
K = 60                # at most this many neighbours
MIN_NEIGHBOURS = 6    # fewer: the normal is not known well enough
THIN = 0.15           # a shell thinner than this many voxels stays
PROBE = 400           # points whose neighbourhoods measure the shell


def surface_positions(points: np.ndarray, covariances: np.ndarray,
                      voxel: float, index: Optional[NeighbourIndex] = None
                      ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return (points moved onto the surface, their covariances) (module doc).

    ``covariances`` (N, 3, 3) of the points (absolute or normalized: only
    their ratios weigh), returned as they are; ``index`` a NeighbourIndex over the points to
    reuse.  Inputs are not modified; a cloud whose shell is thinner than
    THIN voxels (``shell_thickness``) is returned itself.
    """
    pts, covs = _floats(points), _floats(covariances)
    if len(pts) < MIN_NEIGHBOURS:
        return pts, covs
    index = index if index is not None else NeighbourIndex(pts)
    if shell_thickness(pts, index, voxel) < THIN * voxel:
        return pts, covs
    nbr, d2 = index.knn(pts, min(K, len(pts)))
    run = (surface_kernels.surface_positions if kernels.enabled()
           else surface_positions_numpy)
    moved, _ = run(pts, covs, nbr, d2, (RADIUS * voxel) ** 2,
                   MIN_NEIGHBOURS, LINE_RATIO)
    return moved, covs


def _floats(values) -> np.ndarray:
    """
    Return ``values`` as a float64 array: the array itself when it is one.

    ``np.asarray(a, dtype=float)`` returns a new view of a float64 array
    whose dtype object is not numpy's own (arrays from numba kernels), and
    the caller tells an unmoved cloud by identity (prepared.py).
    """
    if isinstance(values, np.ndarray) and values.dtype == np.float64:
        return values
    return np.asarray(values, dtype=float)


def shell_thickness(points: np.ndarray, index: NeighbourIndex,
                    voxel: float) -> float:
    """
    Return the median normal spread of the cloud's surface neighbourhoods.

    On PROBE points (every k-th): the square root of the smallest
    eigenvalue of the scatter of the centroids within RADIUS voxels, over
    the neighbourhoods that are planes (not lines, MIN_NEIGHBOURS or
    more); 0 when there are none.  A LiDAR scan at its voxel measures a few
    hundredths of a voxel, a cloud voxelized finer than its noise half a
    voxel and more.
    """
    probe = points[::max(1, len(points) // PROBE)]
    nbr, d2 = index.knn(probe, min(K, len(points)))
    inside = d2 <= (RADIUS * voxel) ** 2
    count = inside.sum(axis=1)
    w = inside.astype(float)[:, :, None]
    near = points[nbr]
    # Batched matrix products (BLAS), not einsum: the same sums, 5x faster.
    mean = np.sum(w * near, axis=1) / count[:, None]
    dev = (near - mean[:, None, :]) * w
    values = np.linalg.eigvalsh(np.matmul(dev.transpose(0, 2, 1), dev)
                                / count[:, None, None])
    plane = (count >= MIN_NEIGHBOURS) & (values[:, 1] >=
                                         LINE_RATIO * values[:, 2])
    if not plane.any():
        return 0.0
    return float(np.sqrt(max(np.median(values[plane, 0]), 0.0)))


def surface_positions_numpy(points, covs, neighbours, d2, radius2: float,
                            min_count: int, line_ratio: float):
    """Numpy twin of surface_kernels.surface_positions: (points, moved)."""
    inside = d2 <= radius2
    w0 = inside.astype(float)
    count = inside.sum(axis=1)
    near = points[neighbours]                          # (N, K, 3)
    mean = np.einsum("nk,nki->ni", w0, near) / np.maximum(count, 1)[:, None]
    dev = (near - mean[:, None, :]) * w0[:, :, None]
    scatter = np.einsum("nki,nkj->nij", dev, dev) / \
        np.maximum(count, 1)[:, None, None]
    values, vectors = np.linalg.eigh(scatter)          # ascending
    normal = vectors[:, :, 0]
    var = np.maximum(np.einsum("ni,nkij,nj->nk", normal, covs[neighbours],
                               normal), 1e-300)
    w = w0 / var
    wsum = np.maximum(w.sum(axis=1), 1e-300)
    shell = ((count >= min_count)
             & ~(values[:, 1] < line_ratio * values[:, 2]))
    offset = np.einsum("nki,ni->nk", near - points[:, None, :], normal)
    delta = np.where(shell, np.einsum("nk,nk->n", w, offset) / wsum, 0.0)
    moved = points + delta[:, None] * normal
    return moved, shell
