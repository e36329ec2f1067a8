"""
Meshes of Open3D primitives and the clouds sampled from them.

For evaluation on geometry nobody here shaped for the algorithm: every
mesh is a composition of Open3D's own primitives
(``o3d.geometry.TriangleMesh.create_*``).  Two families:

* ``object_mesh(size)`` (a box, a cylinder, a sphere, a torus and a cone,
  0.2 m across by default) and ``indoor_mesh(size)`` (a room fragment:
  floor, two walls, a table, chairs, a cabinet, a lamp and clutter; 5 m),
  scaled to ``size``.  ``sample`` draws Open3D's ``sample_points_uniformly``
  seeded from the generator; ``correspondences`` makes known pairs with
  outliers: the same surface points measured twice with independent
  anisotropic noise, a fraction of the targets replaced by wrong matches
  elsewhere on the surface.
* ``mesh(kind)``: "object" (about 0.25 m, six primitives with a Moebius
  strip) and "indoor" (a 6 x 5 x 2.7 m room seen from inside, with
  furniture).  ``sample_surface`` draws uniformly by area from a numpy
  generator; ``mesh_pair`` makes a source and a target by independent
  samplings and noise, with a known similarity.

Never the same points moved: each cloud is its own sampling with its own
noise.
"""

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from lie_registration.clouds import covariance
from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.sym3 import Covs, Points

KINDS = ("object", "indoor")


def _o3d():
    import open3d as o3d
    return o3d


def _placed(mesh, xyz, rotation=None):
    """Return the mesh rotated (a 3x3 matrix, about the origin), then moved."""
    m = np.eye(4)
    if rotation is not None:
        m[:3, :3] = rotation
    m[:3, 3] = xyz
    return mesh.transform(m)


def _merge(parts):
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    return mesh


def object_mesh(size: float = 0.2):
    """Return an object of five primitives, ``size`` m across (diagonal)."""
    g = _o3d().geometry.TriangleMesh
    parts = [
        _placed(g.create_box(0.6, 0.4, 0.3), [-0.3, -0.2, 0.0]),
        _placed(g.create_cylinder(0.08, 0.4), [0.15, 0.0, 0.5]),
        _placed(g.create_sphere(0.12), [-0.15, 0.05, 0.42]),
        _placed(g.create_torus(0.15, 0.04), [0.0, 0.3, 0.15]),
        _placed(g.create_cone(0.1, 0.25), [-0.35, -0.3, 0.0]),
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
        _placed(g.create_box(4.0, 3.0, 0.05), [0.0, 0.0, -0.05]),     # floor
        _placed(g.create_box(4.0, 0.1, 2.5), [0.0, 3.0, 0.0]),        # wall
        _placed(g.create_box(0.1, 3.0, 2.5), [-0.1, 0.0, 0.0]),       # wall
        _placed(g.create_box(1.4, 0.8, 0.05), [1.5, 1.2, 0.72]),      # table
        _placed(g.create_box(0.6, 0.5, 1.8), [0.1, 2.4, 0.0]),        # cabinet
        _placed(g.create_sphere(0.2), [3.4, 2.6, 1.6]),               # lamp
        _placed(g.create_cylinder(0.03, 1.5), [3.4, 2.6, 0.75]),
    ]
    for x, y in ((1.55, 1.25), (2.85, 1.25), (1.55, 1.95), (2.85, 1.95)):
        parts.append(_placed(g.create_cylinder(0.03, 0.72), [x, y, 0.36]))
    for x, y, yaw in ((1.0, 1.0, 0.3), (3.3, 1.4, 2.8)):                # chairs
        r = _yaw(yaw)
        parts.append(_placed(g.create_box(0.45, 0.45, 0.04),
                             r @ [-0.22, -0.22, 0.0] + [x, y, 0.45], r))
        parts.append(_placed(g.create_box(0.45, 0.04, 0.5),
                             r @ [-0.22, 0.2, 0.0] + [x, y, 0.49], r))
        for dx, dy in ((-0.2, -0.2), (0.2, -0.2), (-0.2, 0.2), (0.2, 0.2)):
            parts.append(_placed(g.create_cylinder(0.02, 0.45),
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
        parts.append(_placed(m, [xy[0], xy[1], z], _yaw(rng.uniform(0, 6.3))))
    return _scaled(_merge(parts), size)


def _yaw(angle: float) -> np.ndarray:
    return so3.exp([0.0, 0.0, angle])


def desk_mesh():
    """Return a 0.25 m object: torus, box, cylinder, cone, sphere, knot."""
    g = _o3d().geometry.TriangleMesh
    r = so3.exp
    parts = [
        _placed(g.create_box(0.12, 0.08, 0.05), (-0.06, -0.04, 0.0)),
        _placed(g.create_torus(0.05, 0.015, 40, 20), (0.03, 0.0, 0.09),
                r((1.2, 0.3, 0.0))),
        _placed(g.create_cylinder(0.02, 0.14, 30, 4), (-0.07, 0.05, 0.07),
                r((0.0, 0.5, 0.2))),
        _placed(g.create_cone(0.03, 0.07, 30, 4), (0.07, -0.06, 0.02),
                r((2.5, 0.0, 0.0))),
        _placed(g.create_sphere(0.025, 30), (-0.02, -0.07, 0.075)),
        _placed(g.create_mobius(80, 12, 1, 1.0, 1.0, 0.4, 0.03),
                (0.06, 0.07, 0.04), r((0.3, 1.0, 0.0))),
    ]
    return _merge(parts)


def room_mesh():
    """Return a room (walls, floor, ceiling seen from inside) with furniture."""
    g = _o3d().geometry.TriangleMesh
    room = g.create_box(6.0, 5.0, 2.7)
    room.translate((-3.0, -2.5, 0.0))
    room.triangles = _o3d().utility.Vector3iVector(
        np.asarray(room.triangles)[:, ::-1])          # normals inwards
    parts = [
        room,
        _placed(g.create_box(1.6, 0.9, 0.75), (-1.5, -0.5, 0.0)),
        _placed(g.create_box(0.6, 2.0, 1.9), (2.2, -2.4, 0.0)),
        _placed(g.create_box(2.0, 0.5, 0.45), (-1.0, 1.6, 0.0),
                so3.exp((0.0, 0.0, 0.3))),
        _placed(g.create_cylinder(0.25, 2.7, 40, 4), (1.0, 0.8, 1.35)),
        _placed(g.create_sphere(0.3, 30), (-2.2, 1.8, 1.2)),
        _placed(g.create_cone(0.35, 1.0, 30, 4), (0.5, -1.6, 0.0)),
        _placed(g.create_torus(0.4, 0.08, 40, 20), (-2.8, -1.0, 1.6),
                so3.exp((0.4, 0.0, 0.0))),
    ]
    return _merge(parts)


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


def depth_view(mesh_, camera_from_world: np.ndarray, *, width: int = 160,
               height: int = 120, fov_deg: float = 70.0,
               max_range: float = 10.0) -> np.ndarray:
    """
    Return the points a depth camera sees (world frame), no noise yet.

    The camera looks along its +z axis; ``camera_from_world`` is 4x4.
    Rays through a ``width x height`` pixel grid are cast with Open3D's
    RaycastingScene; misses and hits beyond max_range are left out.
    """
    o3d = _o3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh_))
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    u, v = np.meshgrid(np.arange(width) + 0.5 - width / 2,
                       np.arange(height) + 0.5 - height / 2)
    dirs_c = np.stack([u / f, v / f, np.ones_like(u)], -1).reshape(-1, 3)
    dirs_c /= np.linalg.norm(dirs_c, axis=1, keepdims=True)
    world_from_camera = np.linalg.inv(camera_from_world)
    dirs = dirs_c @ world_from_camera[:3, :3].T
    origin = np.broadcast_to(world_from_camera[:3, 3], dirs.shape)
    rays = np.concatenate([origin, dirs], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    keep = np.isfinite(hit) & (hit <= max_range)
    return origin[keep] + hit[keep, None] * dirs[keep]


def look_at(eye, centre, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Return camera_from_world for a camera at ``eye`` looking at centre."""
    eye, centre, up = (np.asarray(x, dtype=float) for x in (eye, centre, up))
    z = centre - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, (1.0, 0.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z])
    m[:3, 3] = -m[:3, :3] @ eye
    return m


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


def similarity_at(rng: np.random.Generator, angle: float,
                  translation: float, scale: float = 1.0
                  ) -> SimilarityEstimate:
    """Return a similarity of the given rotation angle (random axis)."""
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    return SimilarityEstimate(
        rotation=so3.exp(angle * axis / np.linalg.norm(axis)),
        translation=translation * direction / np.linalg.norm(direction),
        scale=scale)


def mesh(kind: str):
    """Return the mesh of ``kind`` ("object" or "indoor")."""
    if kind == "object":
        return desk_mesh()
    if kind == "indoor":
        return room_mesh()
    raise ValueError(f"mesh kind must be one of {KINDS}, got {kind!r}")


def extent(mesh_) -> float:
    """Return the diagonal of the mesh's axis-aligned bounding box (m)."""
    box = mesh_.get_axis_aligned_bounding_box()
    return float(np.linalg.norm(box.get_extent()))


def sample_surface(mesh_, n: int, rng: np.random.Generator) -> np.ndarray:
    """Return n points spread uniformly by area over the mesh's triangles."""
    v = np.asarray(mesh_.vertices)
    tri = np.asarray(mesh_.triangles)
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1.0
    u[flip], w[flip] = 1.0 - u[flip], 1.0 - w[flip]
    return a[pick] + u[:, None] * (b[pick] - a[pick]) + \
        w[:, None] * (c[pick] - a[pick])


def _noisy_cloud(points: Points, rng: np.random.Generator, sigma: float,
                 frame_id: str) -> Cloud:
    """Return the points with isotropic noise sigma and its covariance."""
    covs = covariance.isotropic(points, sigma)
    return Cloud(noisy(points, covs, rng), covs, frame_id=frame_id,
                 covariance_kind="absolute")


def mesh_pair(kind: str, truth: SimilarityEstimate, rng: np.random.Generator,
              *, n_points: int = 30000, noise: float = 0.01,
              mesh_=None) -> Tuple[Cloud, Cloud]:
    """
    Return (source, target): two independent noisy samplings of one mesh.

    The target is in the mesh's frame, the source in the frame that
    ``truth`` (S_target_source) maps into it.  ``noise`` is the standard
    deviation of isotropic noise as a fraction of the mesh's extent, for
    each cloud in its own units.
    """
    m = mesh(kind) if mesh_ is None else mesh_
    sigma = noise * extent(m)
    tgt = _noisy_cloud(sample_surface(m, n_points, rng), rng, sigma,
                       "target")
    src_world = sample_surface(m, n_points, rng)
    src_pts = truth.inverse().apply(src_world)
    src = _noisy_cloud(src_pts, rng, sigma / truth.scale, "source")
    return src, tgt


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
