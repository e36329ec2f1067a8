"""
Scenes composed of Open3D's geometry primitives, sampled independently.

For tests and benchmarks of the robust estimator and the global start on
shapes nobody here designed the algorithm for: ``object_mesh`` (a box, a
cylinder, a sphere, a torus and a cone, about 0.2 m across by default) and
``indoor_mesh`` (a room fragment: floor, two walls, a table, chairs, a
cabinet, a lamp and clutter; about 5 m).  Each cloud is its own uniform sampling of the mesh
(Open3D ``sample_points_uniformly``, seeded through
``o3d.utility.random.seed``) with its own anisotropic noise, never the
same points moved.  ``correspondences`` makes known pairs with outliers:
the same surface points measured twice with independent noise, a fraction
of the targets replaced by wrong matches elsewhere on the surface.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np

from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate

Points = np.ndarray   # (N, 3)
Covs = np.ndarray     # (N, 3, 3)


def _o3d():
    import open3d as o3d
    return o3d


def _moved(mesh, xyz, rotation=None):
    if rotation is not None:
        mesh.rotate(np.asarray(rotation, dtype=float), center=(0.0, 0.0, 0.0))
    mesh.translate(np.asarray(xyz, dtype=float))
    return mesh


def object_mesh(size: float = 0.2):
    """Return an object of five primitives, ``size`` m across (diagonal)."""
    g = _o3d().geometry.TriangleMesh
    parts = [
        _moved(g.create_box(0.6, 0.4, 0.3), [-0.3, -0.2, 0.0]),
        _moved(g.create_cylinder(0.08, 0.4), [0.15, 0.0, 0.5]),
        _moved(g.create_sphere(0.12), [-0.15, 0.05, 0.42]),
        _moved(g.create_torus(0.15, 0.04), [0.0, 0.3, 0.15]),
        _moved(g.create_cone(0.1, 0.25), [-0.35, -0.3, 0.0]),
    ]
    return _scaled(_merge(parts), size)


def indoor_mesh(size: float = 5.0, seed: int = 3):
    """
    Return a room fragment with furniture and clutter, ``size`` m across.

    Floor, two walls, a table with legs, two chairs, a cabinet, a lamp, and
    ten primitives of random kind, size and yaw on the floor and the
    table (seeded).
    """
    g = _o3d().geometry.TriangleMesh
    rng = np.random.default_rng(seed)
    parts = [
        _moved(g.create_box(4.0, 3.0, 0.05), [0.0, 0.0, -0.05]),     # floor
        _moved(g.create_box(4.0, 0.1, 2.5), [0.0, 3.0, 0.0]),        # wall
        _moved(g.create_box(0.1, 3.0, 2.5), [-0.1, 0.0, 0.0]),       # wall
        _moved(g.create_box(1.4, 0.8, 0.05), [1.5, 1.2, 0.72]),      # table
        _moved(g.create_box(0.6, 0.5, 1.8), [0.1, 2.4, 0.0]),        # cabinet
        _moved(g.create_sphere(0.2), [3.4, 2.6, 1.6]),               # lamp
        _moved(g.create_cylinder(0.03, 1.5), [3.4, 2.6, 0.75]),
    ]
    for x, y in ((1.55, 1.25), (2.85, 1.25), (1.55, 1.95), (2.85, 1.95)):
        parts.append(_moved(g.create_cylinder(0.03, 0.72), [x, y, 0.36]))
    for x, y, yaw in ((1.0, 1.0, 0.3), (3.3, 1.4, 2.8)):                # chairs
        r = _yaw(yaw)
        parts.append(_moved(g.create_box(0.45, 0.45, 0.04), r @ [-0.22,
                            -0.22, 0.0] + [x, y, 0.45], r))
        parts.append(_moved(g.create_box(0.45, 0.04, 0.5), r @ [-0.22,
                            0.2, 0.0] + [x, y, 0.49], r))
        for dx, dy in ((-0.2, -0.2), (0.2, -0.2), (-0.2, 0.2), (0.2, 0.2)):
            parts.append(_moved(g.create_cylinder(0.02, 0.45),
                                r @ [dx, dy, 0.0] + [x, y, 0.225]))
    for k in range(10):                                               # clutter
        kind = k % 5
        size_k = rng.uniform(0.08, 0.3)
        if kind == 0:
            m = g.create_box(size_k, 0.7 * size_k, 0.5 * size_k)
        elif kind == 1:
            m = g.create_sphere(0.5 * size_k)
        elif kind == 2:
            m = g.create_cylinder(0.3 * size_k, size_k)
        elif kind == 3:
            m = g.create_torus(0.5 * size_k, 0.15 * size_k)
        else:
            m = g.create_cone(0.4 * size_k, size_k)
        on_table = k < 4
        xy = (rng.uniform([1.6, 1.3], [2.8, 1.9]) if on_table
              else rng.uniform([0.3, 0.3], [3.7, 2.7]))
        z = (0.77 if on_table else 0.0) + 0.25 * size_k
        parts.append(_moved(m, [xy[0], xy[1], z], _yaw(rng.uniform(0, 6.3))))
    return _scaled(_merge(parts), size)


def _yaw(angle: float) -> np.ndarray:
    return so3.exp([0.0, 0.0, angle])


def _merge(parts):
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    return mesh


def _scaled(mesh, size: float):
    v = np.asarray(mesh.vertices)
    centre = 0.5 * (v.max(axis=0) + v.min(axis=0))
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    mesh.translate(-centre)
    mesh.scale(size / diag, center=(0.0, 0.0, 0.0))
    return mesh


def sample(mesh, n: int, rng: np.random.Generator) -> Points:
    """Return n points uniformly on the mesh surface (its own sampling)."""
    o3d = _o3d()
    o3d.utility.random.seed(int(rng.integers(1 << 31)))
    return np.asarray(mesh.sample_points_uniformly(int(n)).points).copy()


def anisotropic_covariances(n: int, rng: np.random.Generator,
                            sd_small: float, sd_large: float) -> Covs:
    """Return n covariances with sd_large along a random axis each."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return (sd_small ** 2 * np.eye(3)
            + (sd_large ** 2 - sd_small ** 2)
            * axes[:, :, None] * axes[:, None, :])


def noisy(points: Points, covs: Covs, rng: np.random.Generator) -> Points:
    """Return points plus Gaussian noise drawn from their covariances."""
    chol = np.linalg.cholesky(covs + 1e-30 * np.eye(3))
    return points + np.einsum("nij,nj->ni", chol,
                              rng.normal(size=points.shape))


def random_similarity(rng: np.random.Generator, extent: float,
                      scale_range=(0.5, 2.0),
                      max_angle: float = np.pi) -> SimilarityEstimate:
    """Return a random S: uniform axis, angle up to max_angle, log-uniform s."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, max_angle)
    s = float(np.exp(rng.uniform(*np.log(scale_range))))
    return SimilarityEstimate(rotation=so3.exp(angle * axis),
                              translation=rng.uniform(-1, 1, 3) * extent,
                              scale=s)


@dataclass
class Correspondences:
    """Known pairs with outliers, their covariances and the truth."""

    source: Points
    target: Points
    source_cov: Covs
    target_cov: Covs
    truth: SimilarityEstimate
    inliers: np.ndarray        # (N,) bool: which pairs are right
    extent: float              # diagonal of the source's bounding box


def correspondences(mesh, n: int, rng: np.random.Generator, *,
                    outlier_rate: float = 0.0,
                    sd: tuple = (0.0005, 0.005),
                    truth: Optional[SimilarityEstimate] = None,
                    scale_range=(0.5, 2.0)) -> Correspondences:
    """
    Return n pairs: surface points measured twice, some matched wrongly.

    ``sd`` = (small, large) standard deviations as fractions of the
    object's extent (an elongated covariance per point, random axis; the
    target's scaled by s).  A fraction ``outlier_rate`` of the targets is
    replaced by points of an independent sampling of the mesh (wrong
    matches land on the surface, as feature mismatches do).
    """
    p = sample(mesh, n, rng)
    extent = float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))
    truth = truth or random_similarity(rng, extent, scale_range)
    s = truth.scale
    vs = anisotropic_covariances(n, rng, sd[0] * extent, sd[1] * extent)
    vt = anisotropic_covariances(n, rng, s * sd[0] * extent,
                                 s * sd[1] * extent)
    src = noisy(p, vs, rng)
    tgt = noisy(truth.apply(p), vt, rng)
    k = int(round(outlier_rate * n))
    inliers = np.ones(n, bool)
    if k:
        wrong = rng.choice(n, k, replace=False)
        tgt[wrong] = truth.apply(sample(mesh, k, rng))
        inliers[wrong] = False
    return Correspondences(src, tgt, vs, vt, truth, inliers, extent)


def pose_errors(est, truth: SimilarityEstimate, extent: float):
    """
    Return the errors of an estimate against the truth.

    (rotation error in degrees, translation error / (s extent), relative
    scale error).
    """
    rot = float(np.degrees(so3.angle(est.rotation @ truth.rotation.T)))
    tra = float(np.linalg.norm(est.translation - truth.translation)
                / (truth.scale * extent))
    return rot, tra, float(abs(est.scale / truth.scale - 1.0))
