"""
Deterministic synthetic scenes and sensors, for tests, benchmarks and the demo.

A scene is a ground plane, boxes (buildings, cars) and vertical cylinders
(poles, trunks).  ``lidar_scan`` casts the rays of a spinning multi-beam
LiDAR against it (vectorized over rays), adds range-bearing noise in the
sensor frame and attaches the matching covariances (covariance.py's
``range_bearing``), so every point's noise is exactly Gaussian with its
stated covariance to first order.  ``lidar_pair`` makes two scans from two
poses with a known similarity between their frames (a scale change
included), partial overlap and outliers.
"""

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from lie_registration.clouds import covariance
from lie_registration.estimation import so3
from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation.estimate import SimilarityEstimate


@dataclass
class Scene:
    """Axis-aligned boxes ``(lo, hi)`` and cylinders ``(cx, cy, r, z0, z1)``."""

    boxes: List[Tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    cylinders: List[Tuple[float, float, float, float, float]] = field(
        default_factory=list)
    ground: bool = True
    extent: float = 60.0


def urban_scene(seed: int = 0, extent: float = 40.0) -> Scene:
    """Return a street-like scene: ground, building rows, cars, poles."""
    rng = np.random.default_rng(seed)
    boxes = []
    for side in (-1.0, 1.0):
        x = -extent
        while x < extent:
            length = rng.uniform(6.0, 14.0)
            depth = rng.uniform(5.0, 10.0)
            height = rng.uniform(4.0, 15.0)
            y0 = side * rng.uniform(8.0, 11.0)
            lo = np.array([x, min(y0, y0 + side * depth), 0.0])
            hi = np.array([x + length, max(y0, y0 + side * depth), height])
            boxes.append((lo, hi))
            x += length + rng.uniform(1.0, 4.0)
    for _ in range(12):
        cx, cy = rng.uniform(-extent, extent), rng.uniform(-6.0, 6.0)
        ang = rng.uniform(0, np.pi)
        half = np.abs([2.2 * np.cos(ang), 2.2 * np.sin(ang)]) + 0.9
        boxes.append((np.array([cx - half[0], cy - half[1], 0.0]),
                      np.array([cx + half[0], cy + half[1], 1.5])))
    cylinders = [(rng.uniform(-extent, extent), side * rng.uniform(6.5, 7.5),
                  rng.uniform(0.1, 0.4), 0.0, rng.uniform(3.0, 8.0))
                 for side in (-1.0, 1.0) for _ in range(10)]
    return Scene(boxes=boxes, cylinders=cylinders, extent=extent * 1.5)


def _cast(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Return the distance along unit rays to the first hit (inf: none)."""
    best = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        if scene.ground:
            lam = -origin[2] / dirs[:, 2]
            hit = lam > 0
            pts = origin + lam[:, None] * dirs
            hit &= np.all(np.abs(pts[:, :2]) <= scene.extent, axis=1)
            best = np.where(hit, np.minimum(best, lam), best)
        inv = 1.0 / dirs
        for lo, hi in scene.boxes:                       # slab method
            t1 = (lo - origin) * inv
            t2 = (hi - origin) * inv
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tmax >= tmin) & (tmin > 1e-6)
            best = np.where(hit & (tmin < best), tmin, best)
        dxy = dirs[:, :2]
        a = np.sum(dxy * dxy, axis=1)
        for cx, cy, r, z0, z1 in scene.cylinders:
            oc = origin[:2] - (cx, cy)
            b = 2.0 * dxy @ oc
            c = oc @ oc - r * r
            disc = b * b - 4 * a * c
            lam = (-b - np.sqrt(disc)) / (2 * a)
            z = origin[2] + lam * dirs[:, 2]
            hit = (disc >= 0) & (lam > 1e-6) & (z >= z0) & (z <= z1)
            best = np.where(hit & (lam < best), lam, best)
    return best


def lidar_rays(beams: int = 16, azimuth_steps: int = 900,
               fov_deg: Tuple[float, float] = (-15.0, 15.0)) -> np.ndarray:
    """Return the unit ray directions of a spinning LiDAR (sensor frame)."""
    el = np.radians(np.linspace(fov_deg[0], fov_deg[1], beams))
    az = np.linspace(0.0, 2 * np.pi, azimuth_steps, endpoint=False)
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                     np.sin(el)], axis=-1).reshape(-1, 3)


def lidar_scan(scene: Scene, pose: np.ndarray, rng: np.random.Generator, *,
               beams: int = 16, azimuth_steps: int = 900,
               max_range: float = 60.0, sigma_range: float = 0.02,
               sigma_angle: float = 0.002, outlier_fraction: float = 0.0,
               frame_id: str = "lidar", stamp: Optional[int] = None
               ) -> Cloud:
    """
    Scan the scene from ``pose`` (4x4 world_from_sensor).

    Returns the points in the sensor frame with absolute range-bearing
    covariances; noise is drawn from exactly those covariances.  A fraction
    ``outlier_fraction`` of the returns is replaced by points uniformly
    spread in the scanned volume (spurious returns), still with their
    model covariance.
    """
    r_ws, t_ws = pose[:3, :3], pose[:3, 3]
    dirs_s = lidar_rays(beams, azimuth_steps)
    dist = _cast(scene, t_ws, dirs_s @ r_ws.T)
    keep = dist <= max_range
    pts = dirs_s[keep] * dist[keep, None]
    n = len(pts)
    n_out = int(round(outlier_fraction * n))
    if n_out:
        idx = rng.choice(n, n_out, replace=False)
        pts[idx] = rng.uniform(-1, 1, size=(n_out, 3)) * [
            max_range * 0.7, max_range * 0.7, 3.0] + [0, 0, 2.0]
    covs = covariance.range_bearing(pts, np.zeros(3), sigma_range,
                                    sigma_angle)
    chol = np.linalg.cholesky(covs + 1e-15 * np.eye(3))
    noisy = pts + np.einsum("nij,nj->ni", chol, rng.normal(size=(n, 3)))
    return Cloud(noisy, covs, frame_id=frame_id, stamp=stamp,
                 covariance_kind="absolute")


def pose(yaw: float = 0.0, xyz=(0.0, 0.0, 1.8), roll: float = 0.0,
         pitch: float = 0.0) -> np.ndarray:
    """Return a 4x4 world_from_sensor pose from yaw/roll/pitch (rad)."""
    m = np.eye(4)
    m[:3, :3] = (so3.exp([0.0, 0.0, yaw]) @ so3.exp([0.0, pitch, 0.0])
                 @ so3.exp([roll, 0.0, 0.0]))
    m[:3, 3] = xyz
    return m


def lidar_pair(seed: int = 0, *, scale: float = 1.0,
               source_pose: Optional[np.ndarray] = None,
               target_pose: Optional[np.ndarray] = None,
               outlier_fraction: float = 0.1, **scan_kw
               ) -> Tuple[Cloud, Cloud, SimilarityEstimate]:
    """
    Return (source, target, truth) for two scans of one urban scene.

    The target cloud's coordinates are multiplied by ``scale`` (a map or a
    sensor with a different unit or drifted scale), covariances by scale^2;
    ``truth`` is S_target_source: target = s R source + t.
    """
    rng = np.random.default_rng(seed)
    scene = urban_scene(seed)
    src_pose = pose(0.0, (0.0, 0.0, 1.8)) if source_pose is None \
        else source_pose
    tgt_pose = pose(0.06, (1.5, 0.3, 1.8), roll=0.01) if target_pose is None \
        else target_pose
    src = lidar_scan(scene, src_pose, rng, outlier_fraction=outlier_fraction,
                     frame_id="lidar_source", **scan_kw)
    tgt = lidar_scan(scene, tgt_pose, rng, outlier_fraction=outlier_fraction,
                     frame_id="lidar_target", **scan_kw)
    rel = np.linalg.inv(tgt_pose) @ src_pose            # T_target_source
    scaled = SimilarityEstimate(rotation=np.eye(3), scale=scale)
    tgt = tgt.transformed(scaled)
    truth = SimilarityEstimate(rotation=rel[:3, :3],
                               translation=scale * rel[:3, 3], scale=scale)
    return src, tgt, truth


def _sample_box_surfaces(boxes, n: int, rng: np.random.Generator
                         ) -> np.ndarray:
    """Return n points uniformly spread (by area) over the boxes' faces."""
    faces = []
    for lo, hi in boxes:
        size = hi - lo
        for axis in range(3):
            u, v = [a for a in range(3) if a != axis]
            for side in (lo[axis], hi[axis]):
                faces.append((axis, u, v, side, lo, size,
                              size[u] * size[v]))
    area = np.array([f[-1] for f in faces])
    pick = rng.choice(len(faces), size=n, p=area / area.sum())
    pts = np.empty((n, 3))
    for k, (axis, u, v, side, lo, size, _) in enumerate(faces):
        sel = pick == k
        m = int(sel.sum())
        pts[sel, axis] = side
        pts[sel, u] = lo[u] + rng.random(m) * size[u]
        pts[sel, v] = lo[v] + rng.random(m) * size[v]
    return pts


def object_pair(seed: int = 0, *, scale: float = 2.5, angle: float = 0.3,
                n_points: int = 6000, sigma_range: float = 0.005,
                sigma_angle: float = 0.002
                ) -> Tuple[Cloud, Cloud, SimilarityEstimate]:
    """
    Return (source, target, truth) for two scans of one whole object.

    The object (a few boxes, about 2 m across) is sampled independently for
    each cloud, as two full 3-D scans would sample it, with range-bearing
    noise from a sensor 4 m away; the target is the object moved by a
    similarity of the given scale and rotation angle (random axis).
    """
    rng = np.random.default_rng(seed)
    boxes = [(np.array([-1.0, -0.6, 0.0]), np.array([1.0, 0.6, 0.5])),
             (np.array([-0.4, -0.3, 0.5]), np.array([0.5, 0.4, 1.4])),
             (np.array([0.6, -0.6, 0.5]), np.array([1.0, -0.2, 0.9]))]
    axis = rng.normal(size=3)
    truth = SimilarityEstimate(
        rotation=so3.exp(angle * axis / np.linalg.norm(axis)),
        translation=rng.normal(size=3) * 2.0, scale=scale)
    clouds = []
    sensor = np.array([4.0, 0.0, 1.0])
    for name in ("object_source", "object_target"):
        pts = _sample_box_surfaces(boxes, n_points, rng)
        covs = covariance.range_bearing(pts, sensor, sigma_range, sigma_angle)
        chol = np.linalg.cholesky(covs)
        noisy = pts + np.einsum("nij,nj->ni", chol,
                                rng.normal(size=pts.shape))
        clouds.append(Cloud(noisy, covs, frame_id=name))
    target = clouds[1].transformed(truth)
    return clouds[0], target, truth
