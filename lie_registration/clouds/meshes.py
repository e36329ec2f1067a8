"""
Clouds sampled from meshes: objects and rooms built from Open3D primitives.

For evaluation on geometry nobody here shaped for the algorithm: the
meshes are compositions of Open3D's own primitives
(``o3d.geometry.TriangleMesh.create_*``), and a cloud is either

* ``sample_surface``: points spread uniformly by area over the whole mesh
  (what Open3D's ``sample_points_uniformly`` does, drawn here from a numpy
  generator so that every draw is reproducible and independent), or
* ``depth_view``: what a depth camera at a pose sees of it (rays cast with
  Open3D's RaycastingScene, occlusions and partial views included),

with Gaussian noise of a stated covariance.  ``mesh_pair`` makes a source
and a target cloud of one mesh by independent samplings and noise (never
the same points moved), with a known similarity between their frames.

Sizes: ``object_mesh`` is about 0.25 m across, ``indoor_mesh`` a 6 x 5 x
2.7 m room with furniture.
"""

from typing import Optional, Tuple

import numpy as np

from lie_registration.clouds import covariance
from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate

KINDS = ("object", "indoor")


def _o3d():
    import open3d as o3d
    return o3d


def _placed(mesh, rotation=None, translation=(0.0, 0.0, 0.0)):
    m = np.eye(4)
    if rotation is not None:
        m[:3, :3] = so3.exp(rotation)
    m[:3, 3] = translation
    return mesh.transform(m)


def object_mesh():
    """Return a 0.25 m object: torus, box, cylinder, cone, sphere, knot."""
    g = _o3d().geometry.TriangleMesh
    parts = [
        _placed(g.create_box(0.12, 0.08, 0.05), None, (-0.06, -0.04, 0.0)),
        _placed(g.create_torus(0.05, 0.015, 40, 20), (1.2, 0.3, 0.0),
                (0.03, 0.0, 0.09)),
        _placed(g.create_cylinder(0.02, 0.14, 30, 4), (0.0, 0.5, 0.2),
                (-0.07, 0.05, 0.07)),
        _placed(g.create_cone(0.03, 0.07, 30, 4), (2.5, 0.0, 0.0),
                (0.07, -0.06, 0.02)),
        _placed(g.create_sphere(0.025, 30), None, (-0.02, -0.07, 0.075)),
        _placed(g.create_mobius(80, 12, 1, 1.0, 1.0, 0.4, 0.03), (0.3, 1.0, 0.0),
                (0.06, 0.07, 0.04)),
    ]
    return _merge(parts)


def indoor_mesh():
    """Return a room (walls, floor, ceiling seen from inside) with furniture."""
    g = _o3d().geometry.TriangleMesh
    room = g.create_box(6.0, 5.0, 2.7)
    room.translate((-3.0, -2.5, 0.0))
    room.triangles = _o3d().utility.Vector3iVector(
        np.asarray(room.triangles)[:, ::-1])          # normals inwards
    parts = [
        room,
        _placed(g.create_box(1.6, 0.9, 0.75), None, (-1.5, -0.5, 0.0)),
        _placed(g.create_box(0.6, 2.0, 1.9), None, (2.2, -2.4, 0.0)),
        _placed(g.create_box(2.0, 0.5, 0.45), (0.0, 0.0, 0.3),
                (-1.0, 1.6, 0.0)),
        _placed(g.create_cylinder(0.25, 2.7, 40, 4), None, (1.0, 0.8, 1.35)),
        _placed(g.create_sphere(0.3, 30), None, (-2.2, 1.8, 1.2)),
        _placed(g.create_cone(0.35, 1.0, 30, 4), None, (0.5, -1.6, 0.0)),
        _placed(g.create_torus(0.4, 0.08, 40, 20), (0.4, 0.0, 0.0),
                (-2.8, -1.0, 1.6)),
    ]
    return _merge(parts)


def _merge(parts):
    out = parts[0]
    for p in parts[1:]:
        out += p
    return out


def mesh(kind: str):
    """Return the mesh of ``kind`` ("object" or "indoor")."""
    if kind == "object":
        return object_mesh()
    if kind == "indoor":
        return indoor_mesh()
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


def random_similarity(rng: np.random.Generator, angle: float,
                      translation: float, scale: float = 1.0
                      ) -> SimilarityEstimate:
    """Return a similarity of the given rotation angle (random axis)."""
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    return SimilarityEstimate(
        rotation=so3.exp(angle * axis / np.linalg.norm(axis)),
        translation=translation * direction / np.linalg.norm(direction),
        scale=scale)


def noisy_cloud(points: np.ndarray, rng: np.random.Generator, sigma: float,
                frame_id: str, sensor: Optional[np.ndarray] = None,
                sigma_angle: float = 0.0) -> Cloud:
    """
    Add noise and attach its covariance: isotropic sigma, or range-bearing.

    With ``sensor`` (a position in the points' frame) the noise is
    range-bearing (sigma along the ray, sigma_angle across it), as a depth
    camera's; otherwise isotropic.
    """
    if sensor is None:
        covs = covariance.isotropic(points, sigma)
    else:
        covs = covariance.range_bearing(points, sensor, sigma, sigma_angle)
    chol = np.linalg.cholesky(covs + 1e-30 * np.eye(3))
    noisy = points + np.einsum("nij,nj->ni", chol,
                               rng.normal(size=points.shape))
    return Cloud(noisy, covs, frame_id=frame_id, covariance_kind="absolute")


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
    tgt = noisy_cloud(sample_surface(m, n_points, rng), rng, sigma,
                      "target")
    src_world = sample_surface(m, n_points, rng)
    src_pts = truth.inverse().apply(src_world)
    src = noisy_cloud(src_pts, rng, sigma / truth.scale, "source")
    return src, tgt
