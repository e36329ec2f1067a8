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
``RADIUS`` voxels, at most ``K``) to the height at itself of the quadric
``c + a u + b v + p u^2 + q u v + r v^2`` fitted to the neighbours'
normal offsets, in tangent coordinates ``(u, v)``, by least squares
weighted by the inverse normal variances ``1 / n^T V_k n`` (for voxel
means ``V / n``: each centroid counts by the points it stands for, so the
fit is that of the points, whatever their density).  A plane, the mean
offset alone, would leave every centroid below a convex surface by the
sag of its neighbourhood, ``E[rho^2] / (2 R)``: ``RADIUS^2 voxel^2 /
(4 R)``, 3 % of the size of the scanned object of
benchmarks/trust_scans.py at extent / 30, whose tubes and spheres are one
to three voxels in radius.  Two clouds shrunk alike leave the scale
alone, but theirs was not alike: the denser cloud's neighbourhoods hold
more centroids off to its side, and 3 % of shrinkage, a thirtieth of it
unequal, was -0.1 % of scale at s = 0.5, 1 and 2 alike (the pipeline is
scale-equivariant, the bias was not one of s); the sag grows as
voxel^2 / R, so extent / 60 kept a quarter of it.  The quadric's height
carries no sag to second order (0.9 % of shrinkage left at extent / 30,
where the features are as small as the neighbourhood).  It needs
MIN_QUADRIC neighbours spread around the centroid: where the height's
variance exceeds POORLY_SPREAD times the plane mean's (neighbours bunched
to one side), the mean offset stands.  The covariance is kept: the
height's variance would hold for independent neighbours, but
neighbouring centroids share their neighbours, and a registration
covariance built on it comes out about twice too small in d^2 on the
object and the room (bench_trust.py calibration).  Both clouds then
sample the same thin surface (the source at ``voxel / s``: the
neighbourhood is the same part of the scene), and nearest neighbours on
it have no side to prefer.  RADIUS reaches across a shell as thick as the
noise allows at the coarse voxels users set (1.5 voxels left -0.07 % to
-0.10 %).
Neighbourhoods of fewer than MIN_NEIGHBOURS centroids and lines (one ring
of a spinning LiDAR: ``l2 < LINE_RATIO l1``) stay where they are; a cloud
whose shell is thinner than THIN voxels (a LiDAR scan at its voxel: its
noise is centimetres, its voxel decimetres) is returned as it is.

A crease moves no farther than its points' noise.  An edge is not a noisy
shell: moving its centroids onto the surface fitted across it rounds it
inward by a fraction of a voxel however little noise there is, by an
amount that depends on how the voxel grid cuts the edge.  On the simulated
box object at a coarse voxel (16 across it, the boxes 3-4 voxels tall)
85 % of the neighbourhoods are creases, and moving them shrank each cloud
by 0.21-0.24 voxel (3.4-3.8 % of its mean radius); the source's boxes
parallel to its grid, the target's turned, the two shrank unequally and
the scale came out 0.19 % low (5 seeds; 0.03 % with neither grid
parallel).  Left where they are, a noisy crease keeps its shell and its
bias (-0.27 % at extent / 30 on the scanned object); moved at most the
noise ``sqrt(count n^T V n)`` of its own points, it sheds the shell and
is rounded by no more than that.  A crease is a neighbourhood (i) spread
along its normal beyond CREASE times the noise of its points (``n^T V n``
of a voxel mean times its count: the points' own noise, the same in a
dense cloud and a sparse one; plus a tenth of a voxel squared, what
sampling a curved patch leaves) and (ii) whose centroids' normals
disagree with its own (mean ``|n_j^T n|`` below COHERENT).  (i) alone
would keep the two faces of a thin slab apart (a floor 0.75 voxel thick,
both faces sampled, which the grid merges in some voxels and not in
others); their normals agree, and they merge onto the mid-plane in both
clouds alike.  A rule on the centroids' own variances ``V / n`` instead
of the points' would keep more of the denser cloud's shell than of the
sparser one's, the very bias this step removes (-0.7 % of scale on the
scanned object at its derived voxel).
"""

from typing import Optional, Tuple

import numpy as np

from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.registration import kernels, surface_kernels
from lie_registration.registration.correspondence import LINE_RATIO

RADIUS = 2.5          # voxels: the neighbourhood a centroid is moved within
K = 60                # at most this many neighbours
MIN_NEIGHBOURS = 6    # fewer: the normal is not known well enough
CREASE = 4.0          # spread beyond this many times the points' noise
COHERENT = 0.95       # mean |cos| of the normals of one surface or a slab
THIN = 0.15           # a shell thinner than this many voxels stays
PROBE = 400           # points whose neighbourhoods measure the shell
MIN_QUADRIC = 12      # fewer neighbours: the plane's mean offset, no quadric
POORLY_SPREAD = 20.0  # the quadric's height this much less sure: the plane
RIDGE = 1e-12         # relative diagonal load of the quadric's normal equations


def surface_positions(points: np.ndarray, covariances: np.ndarray,
                      voxel: float, index: Optional[NeighbourIndex] = None,
                      counts: Optional[np.ndarray] = None
                      ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return (points moved onto the surface, their covariances) (module doc).

    ``covariances`` (N, 3, 3) of the points, returned as they are;
    ``index`` a NeighbourIndex over the points to reuse; ``counts`` per
    point the number of measured points a voxel mean stands for (None:
    one each), so that ``counts * covariances`` is the points' noise.
    Inputs are not modified; a cloud whose shell is thinner than THIN
    voxels (``shell_thickness``) is returned itself.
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
    counts = (np.ones(len(pts)) if counts is None
              else np.asarray(counts, dtype=float))
    moved, _ = run(pts, covs, counts, nbr, d2, (RADIUS * voxel) ** 2,
                   MIN_NEIGHBOURS, LINE_RATIO, CREASE, (0.1 * voxel) ** 2,
                   COHERENT, (MIN_QUADRIC, POORLY_SPREAD, RIDGE))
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
    run = (surface_kernels.plane_spreads if kernels.enabled()
           else plane_spreads_numpy)
    spread = run(points, nbr, d2, (RADIUS * voxel) ** 2, MIN_NEIGHBOURS,
                 LINE_RATIO)
    if not len(spread):
        return 0.0
    return float(np.sqrt(max(np.median(spread), 0.0)))


def plane_spreads_numpy(points, neighbours, d2, radius2: float,
                        min_count: int, line_ratio: float) -> np.ndarray:
    """
    Return the smallest eigenvalue of each neighbourhood that is a plane.

    The neighbourhood of row i: its ``neighbours`` within ``radius2``; a
    plane has ``min_count`` points or more and is not a line.  Twin of
    surface_kernels.plane_spreads.
    """
    inside = d2 <= radius2
    count = inside.sum(axis=1)
    w = inside.astype(float)[:, :, None]
    near = points[neighbours]
    # Batched matrix products (BLAS), not einsum: the same sums, 5x faster.
    mean = np.sum(w * near, axis=1) / np.maximum(count, 1)[:, None]
    dev = (near - mean[:, None, :]) * w
    values = np.linalg.eigvalsh(np.matmul(dev.transpose(0, 2, 1), dev)
                                / np.maximum(count, 1)[:, None, None])
    plane = (count >= min_count) & (values[:, 1] >= line_ratio * values[:, 2])
    return values[plane, 0]


def surface_positions_numpy(points, covs, counts, neighbours, d2,
                            radius2: float, min_count: int,
                            line_ratio: float, crease: float, floor2: float,
                            coherent: float, quadric=None):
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
    known = count >= min_count
    normal = np.where(known[:, None], vectors[:, :, 0], 0.0)
    var = np.maximum(np.einsum("ni,nkij,nj->nk", normal, covs[neighbours],
                               normal), 1e-300)
    w = w0 / var
    wsum = np.maximum(w.sum(axis=1), 1e-300)
    noise = np.einsum("nk,nk->n", w0, var * counts[neighbours]) / \
        np.maximum(count, 1)
    told = w0 * known[neighbours]
    agree = np.einsum("nk,nk->n", told, np.abs(np.einsum(
        "nki,ni->nk", normal[neighbours], normal)))
    crease_ = ((values[:, 0] > crease * (noise + floor2))
               & (agree < coherent * told.sum(axis=1)))
    plane = known & ~(values[:, 1] < line_ratio * values[:, 2])
    rel = near - points[:, None, :]
    offset = np.einsum("nki,ni->nk", rel, normal)
    delta = np.where(plane, np.einsum("nk,nk->n", w, offset) / wsum, 0.0)
    if quadric is not None:
        fewest, poorly, ridge = quadric
        delta = np.where(plane & (count >= fewest), _quadric_offsets(
            rel, normal, offset, w, wsum, delta, radius2, poorly, ridge),
            delta)
    reach = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", normal, covs,
                                         normal), 0.0) * counts)
    delta = np.where(crease_, np.clip(delta, -reach, reach), delta)
    moved = points + delta[:, None] * normal
    return moved, plane & ~crease_


def tangent_basis(normal: np.ndarray):
    """
    Return two unit vectors (N, 3) that complete each unit normal (N, 3).

    ``t1 = n x e / |n x e|`` with ``e`` the axis least aligned with ``n``,
    ``t2 = n x t1``: any basis of the tangent plane serves the quadric
    (its quadratic terms span every rotation of the plane).
    """
    axis = np.eye(3)[np.argmin(np.abs(normal), axis=1)]
    t1 = np.cross(normal, axis)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-300)
    return t1, np.cross(normal, t1)


def _quadric_offsets(rel, normal, offset, w, wsum, plane_delta,
                     radius2: float, poorly: float, ridge: float
                     ) -> np.ndarray:
    """
    Per point: the height at itself of the quadric fitted to its neighbours.

    Weighted least squares (weights ``w``, zero outside the neighbourhood)
    of the neighbours' normal offsets on ``c + a u + b v + p u^2 + q u v
    + r v^2`` in tangent coordinates scaled by the radius; returns ``c``,
    or ``plane_delta`` where ``c``'s variance exceeds ``poorly`` times
    the plane mean's ``1 / wsum`` (neighbours too bunched to fit a
    curvature); ``ridge`` loads the normal equations' diagonal relative to
    their first entry.  The kernel does the same in _surface_positions.
    """
    t1, t2 = tangent_basis(normal)
    scale = 1.0 / np.sqrt(radius2)
    u = np.einsum("nki,ni->nk", rel, t1) * scale
    v = np.einsum("nki,ni->nk", rel, t2) * scale
    design = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=2)
    normal_eq = np.einsum("nk,nka,nkb->nab", w, design, design)
    normal_eq += np.eye(6) * (ridge * normal_eq[:, :1, :1])
    rhs = np.stack([np.einsum("nk,nka,nk->na", w, design, offset),
                    np.broadcast_to(np.eye(6)[0], (len(w), 6))], axis=2)
    sol = np.linalg.solve(normal_eq, rhs)
    good = sol[:, 0, 1] * wsum <= poorly
    return np.where(good, sol[:, 0, 0], plane_delta)
