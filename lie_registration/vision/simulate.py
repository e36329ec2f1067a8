"""
Synthetic camera data for tests, benchmarks, examples and Monte Carlo runs.

Multi-view (bundle adjustment): ``street_views`` puts cameras along a
street (a gentle curve, 1 m apart, 1.5 m high, looking sideways at a
facade 8 m away, with some attitude jitter; the field of view is 62 deg)
and points on the facade (1 m of relief) and the pavement, so that each
point is tracked over several cameras, as a mapping vehicle's side camera
sees a street.  Observations get Gaussian pixel noise; ``perturbed``
starts from the truth perturbed, with the gauge of bundle.py's "paper"
(camera 0 and the distance of cameras 0-1) left at the truth, so the
errors of an adjustment are directly comparable to its covariances.

Two views (the fundamental matrix): ``two_view_scene`` is a curved surface
seen by two calibrated cameras (Kanatani's experiments use such scenes:
f = 600 px, sigma = 1 px).  Camera 1 is the world frame (centre at the
origin, optical axis +Z, image x right and y down); camera 2 sits on a
circle around the surface's centre, turned to look at it.  Pixels are
measured from the image's top-left corner (principal point at its centre),
as a real camera gives them.
"""

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from lie_registration.clouds.stereo import camera_matrix
from lie_registration.estimation import so3
from lie_registration.vision.problem import BundleProblem

# The BAL model's camera frame is the pinhole one turned by pi about x.
_FLIP = np.diag([1.0, -1.0, -1.0])


def street_views(n_cameras: int, rng: np.random.Generator, *,
                 points_per_camera: int = 60, sigma_px: float = 1.0,
                 camera_model: str = "bal", focal: float = 500.0,
                 k1: float = -0.05, k2: float = 0.01,
                 start_noise: Tuple[float, float, float] = (2e-3, 0.05, 0.1)
                 ) -> Tuple[BundleProblem, BundleProblem]:
    """
    Return ``(start, truth)``: a noisy problem and its noise-free truth.

    ``start_noise`` = (rotation rad, centre m, point m) standard deviations
    of the start's perturbation.  Points outside a camera's field of view,
    nearer than 2 m or beyond 30 m, are not observed by it; points seen by
    fewer than two cameras are left out.
    """
    s = np.arange(n_cameras, dtype=float)
    heading = 0.002 * s                            # a slow left curve
    centres = np.column_stack([-np.cumsum(np.cos(heading)) + 1.0,
                               np.full(n_cameras, -1.5),
                               np.cumsum(np.sin(heading))])
    # Each camera looks sideways (+z) at the facade, with some jitter.
    jitter = np.column_stack([rng.normal(scale=0.01, size=n_cameras),
                              -heading + rng.normal(scale=0.02,
                                                    size=n_cameras),
                              rng.normal(scale=0.005, size=n_cameras)])
    r_cw = so3.exp(jitter)                         # camera to world
    n_pts = points_per_camera * n_cameras
    along = rng.uniform(-8, n_cameras + 8, n_pts)
    idx = np.clip(np.round(along).astype(int), 0, n_cameras - 1)
    depth = 8.0 + rng.normal(scale=1.0, size=n_pts)      # facade relief
    height = rng.uniform(-8.0, 1.5, n_pts)
    road = rng.random(n_pts) < 0.2                        # the pavement
    depth[road] = rng.uniform(2.5, 7.0, road.sum())
    height[road] = 0.0
    axis = r_cw[idx][:, :, 2]                             # viewing dir.
    side = r_cw[idx][:, :, 0]
    points = centres[idx] + depth[:, None] * axis + \
        (along - idx)[:, None] * side
    points[:, 1] = height
    rw = np.swapaxes(r_cw, 1, 2)                   # world to camera
    trans = -np.einsum("cij,cj->ci", rw, centres)
    cam_pts = np.einsum("cij,pj->cpi", rw, points) + trans[:, None, :]
    z = cam_pts[..., 2]
    seen = (z > 2.0) & (z < 30.0) & \
        (np.abs(cam_pts[..., 0]) < 0.6 * z) & \
        (np.abs(cam_pts[..., 1]) < 0.6 * z)
    cam_idx, pt_idx = np.nonzero(seen)
    views = np.bincount(pt_idx, minlength=n_pts)
    used = np.flatnonzero(views >= 2)
    keep = views[pt_idx] >= 2
    remap = np.full(n_pts, -1)
    remap[used] = np.arange(len(used))
    cam_idx, pt_idx = cam_idx[keep], remap[pt_idx[keep]]
    points = points[used]
    if camera_model == "bal":
        rw = _FLIP @ rw
        trans = trans @ _FLIP
    pp = [0.0, 0.0] if camera_model == "bal" else [640.0, 360.0]
    truth = BundleProblem(rw, trans, focal, points, cam_idx, pt_idx,
                          np.zeros((len(cam_idx), 2)), k1=k1, k2=k2,
                          principal_point=pp, camera_model=camera_model,
                          name=f"street-{n_cameras}")
    truth.observations = truth.predicted()
    return perturbed(truth, rng, sigma_px, start_noise), truth


def perturbed(truth: BundleProblem, rng: np.random.Generator,
              sigma_px: float = 1.0,
              start_noise: Tuple[float, float, float] = (2e-3, 0.05, 0.1)
              ) -> BundleProblem:
    """
    Return a noisy instance of a problem and a perturbed start for it.

    Observations get ``sigma_px`` Gaussian noise; rotations, centres and
    points the ``start_noise`` perturbations, except the gauge of the
    "paper" (camera 0, the distance of cameras 0-1), left at the truth.
    """
    rot_sd, centre_sd, point_sd = start_noise
    n_cameras = truth.n_cameras
    rot = truth.rotations @ so3.exp(rng.normal(scale=rot_sd,
                                               size=(n_cameras, 3)))
    moved = truth.camera_centers() + rng.normal(scale=centre_sd,
                                                size=(n_cameras, 3))
    rot[0], moved[0] = truth.rotations[0], truth.camera_centers()[0]
    d = np.linalg.norm(truth.camera_centers()[1] - moved[0])
    moved[1] = moved[0] + (moved[1] - moved[0]) * (
        d / np.linalg.norm(moved[1] - moved[0]))
    start = truth.with_parameters(
        rotations=rot, translations=-np.einsum("cij,cj->ci", rot, moved),
        points=truth.points + rng.normal(scale=point_sd,
                                         size=truth.points.shape))
    start.observations = truth.observations + rng.normal(
        scale=sigma_px, size=truth.observations.shape)
    return start


@dataclass
class TwoViewScene:
    """
    A scene and its two images, noise-free.

    ``rotation`` and ``translation`` are camera 2's orientation and centre
    in camera 1's frame (the camera maps ``r -> R^T (r - t)``);
    ``fundamental`` is the true F in pixels, ``x1^T F x2 = 0``, unit norm.
    """

    points: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    intrinsics: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    fundamental: np.ndarray
    image_size: Tuple[int, int]

    def noisy(self, rng: np.random.Generator, sigma: float = 1.0):
        """Return x1, x2 with independent Gaussian noise of sigma px."""
        return (self.x1 + sigma * rng.normal(size=self.x1.shape),
                self.x2 + sigma * rng.normal(size=self.x2.shape))

    def cameras(self, f0: float = 600.0):
        """Return the two 3x4 projection matrices of stereo.camera_matrix."""
        return (camera_matrix(np.eye(3), np.zeros(3), self.intrinsics, f0),
                camera_matrix(self.rotation, self.translation,
                              self.intrinsics, f0))


def project(camera: np.ndarray, points: np.ndarray,
            f0: float = 600.0) -> np.ndarray:
    """Return the pixels (N, 2) of points under a camera_matrix camera."""
    q = points @ camera[:, :3].T + camera[:, 3]
    return f0 * q[:, :2] / q[:, 2:3]


def two_view_scene(rng: Optional[np.random.Generator] = None, n: int = 100,
                   focal: float = 600.0,
                   image_size: Tuple[int, int] = (640, 480),
                   distance: float = 10.0, angle_deg: float = 30.0,
                   elevation_deg: float = 5.0, depth: float = 8.0,
                   ) -> TwoViewScene:
    """
    Return n points of a curved surface and their images in two views.

    The surface is ``z = distance - depth (1/2 - (x^2 + y^2) / w^2)``
    with w the half-diagonal of the region image 1 sees at ``distance``
    (a dome bulging towards camera 1: its centre ``depth / 2`` nearer
    than ``distance``, its corners as much farther), sampled uniformly in
    (x, y); points are kept where both images see them.  Camera 2 is
    turned by ``angle_deg`` about the vertical and ``elevation_deg`` about
    the horizontal axis through the surface's centre (0, 0, distance), so
    the baseline is about
    ``distance * angle`` long.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    width, height = image_size
    k = np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0],
                  [0.0, 0.0, 1.0]])
    turn = so3.exp([0.0, -np.radians(angle_deg), 0.0]) @ so3.exp(
        [np.radians(elevation_deg), 0.0, 0.0])
    centre = np.array([0.0, 0.0, distance])
    t = centre - turn @ centre
    half_w = 0.45 * width / focal * distance
    half_h = 0.45 * height / focal * distance
    cams = (camera_matrix(np.eye(3), np.zeros(3), k),
            camera_matrix(turn, t, k))
    kept = np.zeros((0, 3))
    while len(kept) < n:
        xy = rng.uniform([-half_w, -half_h], [half_w, half_h],
                         size=(4 * n, 2))
        rho2 = ((xy[:, 0] ** 2 + xy[:, 1] ** 2)
                / (half_w ** 2 + half_h ** 2))
        z = distance - depth * (0.5 - rho2)
        pts = np.column_stack([xy, z])
        seen = np.ones(len(pts), dtype=bool)
        for cam in cams:
            px = project(cam, pts)
            seen &= ((px[:, 0] > 0) & (px[:, 0] < width)
                     & (px[:, 1] > 0) & (px[:, 1] < height))
        kept = np.vstack([kept, pts[seen]])
    pts = kept[:n]
    f = np.linalg.inv(k).T @ so3.hat(t) @ turn @ np.linalg.inv(k)
    return TwoViewScene(points=pts, rotation=turn, translation=t,
                        intrinsics=k, x1=project(cams[0], pts),
                        x2=project(cams[1], pts),
                        fundamental=f / np.linalg.norm(f),
                        image_size=(width, height))


def measured_in_map(scene: TwoViewScene, rng: np.random.Generator,
                    rotation=None, translation=(20.0, -5.0, 1.5),
                    sensor=(0.0, 0.0, 0.0), sigma_range: float = 0.02,
                    sigma_angle: float = 0.002):
    """
    Return the scene's points as a LiDAR in a metric map frame measures them.

    The map frame is camera 1's frame moved by ``rotation`` (default: 40
    deg about the vertical) and ``translation`` (m): ``r_map = R r + t``.
    Each point gets independent range-bearing noise from a sensor at
    ``sensor`` (map frame; clouds.covariance.range_bearing).  Returns
    (points (N, 3), covariances (N, 3, 3) in m^2, R, t).
    """
    from lie_registration.clouds.covariance import range_bearing

    rot = (so3.exp([0.0, np.radians(40.0), 0.0]) if rotation is None
           else np.asarray(rotation, dtype=float))
    t = np.asarray(translation, dtype=float)
    truth = scene.points @ rot.T + t
    covs = range_bearing(truth, sensor, sigma_range, sigma_angle)
    noise = np.einsum("nij,nj->ni", np.linalg.cholesky(covs),
                      rng.normal(size=truth.shape))
    return truth + noise, covs, rot, t
