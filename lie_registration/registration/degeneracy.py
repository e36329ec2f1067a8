"""
Degenerate frames: directions the scan does not constrain, and what fills them.

In a tunnel or a corridor every surface runs along the road, so no point
pair resists a slide along it: the registration's covariance is many times
wider along that direction than along the others, and its estimate there
is noise (or the start, where the Hessian has no information at all).

``weak_directions`` finds them in ``geometric_covariance``, the inverse of
what the surfaces under the pairs constrain (each pair only across the
directions its scan neighbourhood extends along: the grid's pull along a
surface is no information), in a
metric where every parameter is a displacement in metres (rotation times
the scan's RMS range, scale times that range): an eigen-direction whose
standard deviation exceeds WEAK_RATIO times the median one is weak.

``fuse`` then combines, along the weak directions only, the registration
with a prediction that carries its own covariance (the constant-velocity
guess with CONSTANT_VELOCITY's spread, or an external prior such as an IMU
or wheel odometry with the covariance its source gives), as the product of
the two Gaussians restricted to that subspace:

    f = C (C + Q)^-1 d,    C_f = (C^-1 + Q^-1)^-1

with C, Q the two covariances and d the prediction's offset from the
estimate, all in the weak subspace; the other directions keep the
registration as it is.  Along a direction the scan does not see at all
this is the prediction; where the scan sees a little, both are weighed.
"""

from dataclasses import dataclass
from typing import List

import numpy as np
import scipy.linalg

from lie_registration.estimation import so3
from lie_registration.estimation.checks import MODELS
from lie_registration.estimation.estimate import SimilarityEstimate

# A direction is weak when its standard deviation from the surfaces
# alone exceeds this many times the median of the others: 7-14 along a
# featureless tunnel, at most 3.9 (64 beams) and 6.8 (16 beams) on the
# streets of the simulated town.
WEAK_RATIO = 7.0
# A scan point's neighbours constrain the directions in which they spread
# less than this fraction of their largest spread (a plane's thickness:
# 1e-3-1e-2 of its width); SHAPE_K of them make the shape (10 left the
# normals tilted by the noise enough to fake a tunnel's axis).
THIN = 0.5
SHAPE_K = 20
# Spread of the constant-velocity prediction per frame at 10 Hz (a car's
# change of speed and yaw rate within 0.1 s): m, rad.
CONSTANT_VELOCITY = (0.05, np.radians(0.5))
REFERENCE_DT = 0.1
NAMES = ("rotation", "translation", "scale")


@dataclass
class Weak:
    """The weak directions of a registration's covariance."""

    vectors: np.ndarray     # (7, k) unit eigenvectors in the metre metric
    sd: np.ndarray          # (k,) their standard deviations (m)
    median_sd: float        # of the remaining directions (m)
    metric: np.ndarray      # (7,) the scaling of (w, t, s) to metres

    def __len__(self) -> int:
        """Return the number of weak directions."""
        return self.vectors.shape[1]


def metric(radius: float) -> np.ndarray:
    """Return the scaling of (w, t, s) to metres at ``radius``."""
    return np.array([radius] * 3 + [1.0] * 3 + [radius])


def weak_directions(geometric: np.ndarray, covariance: np.ndarray,
                    prediction_cov: np.ndarray, radius: float,
                    model: str) -> Weak:
    """
    Return the weak directions of a registration (module doc).

    Those the surfaces leave free (the eigen-directions of ``geometric``
    wider than WEAK_RATIO times its median), and those along which the
    registration's own ``covariance`` is wider than the prediction's
    (the generalized eigenvalues of the pair above 1: a tight prior
    from an IMU or wheels knows more there than the scan does).
    """
    idx = np.asarray(MODELS[model])
    d = metric(radius)
    sub = np.ix_(idx, idx)
    g = (geometric * d[:, None] * d[None, :])[sub]
    values, vectors = np.linalg.eigh(g)
    sd = np.sqrt(np.maximum(values, 0.0))
    median = float(np.median(sd))
    picked = [vectors[:, sd > WEAK_RATIO * max(median, np.finfo(
        float).tiny)]]
    c = (covariance * d[:, None] * d[None, :])[sub]
    q = (prediction_cov * d[:, None] * d[None, :])[sub]
    try:
        ratio, dirs = scipy.linalg.eigh(c, q + 1e-18 * np.eye(len(idx)))
        picked.append(dirs[:, ratio > 1.0])
    except np.linalg.LinAlgError:
        pass
    cand = np.concatenate(picked, axis=1)
    if cand.shape[1]:
        u_, s_, _ = np.linalg.svd(cand / np.linalg.norm(cand, axis=0),
                                  full_matrices=False)
        cand = u_[:, s_ > 1e-6]
    full = np.zeros((7, cand.shape[1]))
    full[idx] = cand
    along = np.sqrt(np.maximum(np.einsum("ik,ij,jk->k", cand, g, cand),
                               np.einsum("ik,ij,jk->k", cand, c, cand)))
    rest = sd[sd <= WEAK_RATIO * max(median, np.finfo(float).tiny)]
    return Weak(full, along, float(np.median(rest)) if len(rest)
                else median, d)


def local_shapes(points: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """
    Return the (n, 3, 3) covariance of the SHAPE_K nearest scan points.

    For the scan points ``rows`` of the (downsampled) scan ``points``: at
    the scan's voxel the neighbours span several of a spinning sensor's
    rings, so a wall is a plane, not the line of one ring.
    """
    from lie_registration.clouds import covariance, kernels, shape_kernels
    from lie_registration.clouds.neighbours import NeighbourIndex
    k = min(SHAPE_K, len(points))
    nbr, _ = NeighbourIndex(points).knn(points[rows], k)
    if kernels.enabled():
        return shape_kernels.neighbourhood_covariances(points, nbr)
    return covariance.neighbourhood_covariances_numpy(points, nbr)


def geometric_covariance(terms, rotation: np.ndarray, shapes: np.ndarray,
                         model: str) -> np.ndarray:
    """
    Return the (7, 7) covariance from what the surfaces constrain alone.

    The scan's local shape (``local_shapes``, sensor frame) tells what a
    pair can say: where it is a plane (its smallest variance below THIN
    of the middle one, the middle one not below THIN of the largest) only
    where along the normal n the point belongs, so the pair counts
    ``n n^T / (n^T C n)`` (C the pair's covariance), as in the classic
    degeneracy analysis of point-to-plane ICP; along the plane only the
    voxel grid's cell decides, which is no information.  A line (one
    ring of the sensor, or an edge) and a blob (leaves) give no direction
    that can be told from the sampling's, and count nothing.  A tunnel's
    walls and floor then leave its axis free, as they do; a street's
    facades facing along it, car bodies, trunks and poles do not.
    """
    idx = np.asarray(MODELS[model])
    values, vectors = np.linalg.eigh(shapes)
    normal = rotation @ vectors[:, :, 0].T           # (3, n), odom frame
    plane = (values[:, 0] < THIN * values[:, 1]) & \
        (values[:, 1] >= THIN * values[:, 2])
    cov = np.linalg.inv(terms.weight)
    gain = plane / np.einsum("in,nij,jn->n", normal, cov, normal)
    w = gain[:, None, None] * normal.T[:, :, None] * normal.T[:, None, :]
    h = terms.scale * np.einsum("nji,njk,nkl->il", terms.jacobian, w,
                                terms.jacobian)
    out = np.zeros((7, 7))
    out[np.ix_(idx, idx)] = np.linalg.pinv(h[np.ix_(idx, idx)],
                                           rcond=1e-12, hermitian=True)
    return out


def constant_velocity_covariance(dt: float) -> np.ndarray:
    """Return the (7, 7) covariance of the constant-velocity prediction."""
    sd_t, sd_r = CONSTANT_VELOCITY
    factor = max(dt / REFERENCE_DT, 1e-3)
    cov = np.zeros((7, 7))
    cov[:3, :3] = np.eye(3) * (sd_r * factor) ** 2
    cov[3:6, 3:6] = np.eye(3) * (sd_t * factor) ** 2
    cov[6, 6] = 1e-6 * factor ** 2
    return cov


def offset(estimate: SimilarityEstimate,
           other: SimilarityEstimate) -> np.ndarray:
    """Return (w, t, s) of ``other`` relative to ``estimate`` (left)."""
    return np.concatenate([so3.log(other.rotation @ estimate.rotation.T),
                           other.translation - estimate.translation,
                           [other.scale - estimate.scale]])


def fuse(estimate: SimilarityEstimate, prediction: SimilarityEstimate,
         prediction_cov: np.ndarray, weak: Weak) -> SimilarityEstimate:
    """
    Return the estimate fused with the prediction along the weak directions.

    ``prediction_cov`` is the prediction's (7, 7) covariance, relative to
    the same past as the estimate's; the result's covariance is the
    fused one along the weak directions and the estimate's elsewhere.
    """
    if not len(weak):
        return estimate
    d = weak.metric
    u = weak.vectors
    scaled = estimate.covariance * d[:, None] * d[None, :]
    # The registration's spread along the weak directions: its own, or
    # what the surfaces leave free, whichever is wider.
    c = np.diag(np.maximum(np.diag(u.T @ scaled @ u), weak.sd ** 2))
    q = u.T @ (prediction_cov * d[:, None] * d[None, :]) @ u
    delta = u.T @ (offset(estimate, prediction) * d)
    gain = c @ np.linalg.inv(c + q)
    move = (u @ (gain @ delta)) / d
    fused_c = c - gain @ c
    rest = np.eye(7) - u @ u.T
    scaled = rest @ scaled @ rest + u @ fused_c @ u.T
    out = SimilarityEstimate(
        rotation=so3.exp(move[:3]) @ estimate.rotation,
        translation=estimate.translation + move[3:6],
        scale=estimate.scale + move[6],
        covariance=0.5 * (scaled + scaled.T) / d[:, None] / d[None, :],
        cost=estimate.cost, noise_level=estimate.noise_level,
        iterations=estimate.iterations, converged=estimate.converged,
        stop_reason=estimate.stop_reason, model=estimate.model,
        num_points=estimate.num_points, hessian=estimate.hessian,
        degenerate=True, degeneracy="weak directions fused with the "
        "prediction")
    return out


def describe(weak: Weak, rotation: np.ndarray, frame: str,
             source: str) -> List[str]:
    """Return one reason per weak direction, named in the sensor frame."""
    out = []
    for k in range(len(weak)):
        v = weak.vectors[:, k]
        parts = [np.sum(v[:3] ** 2), np.sum(v[3:6] ** 2), v[6] ** 2]
        kind = int(np.argmax(parts))
        if kind == 2:
            where = "the scale"
        else:
            axis = rotation.T @ v[3 * kind:3 * kind + 3]
            axis = axis / np.linalg.norm(axis)
            axis = axis * np.sign(axis[np.argmax(np.abs(axis))])
            where = (f"{NAMES[kind]} {'about' if kind == 0 else 'along'} "
                     f"({axis[0]:+.2f}, {axis[1]:+.2f}, {axis[2]:+.2f}) of "
                     f"{frame or 'the sensor frame'}")
        out.append(f"degenerate geometry: {where} is barely constrained "
                   f"(standard deviation {weak.sd[k]:.3g} m against "
                   f"{weak.median_sd:.3g} m for the other directions): "
                   f"the {source} is kept along it")
    return out
