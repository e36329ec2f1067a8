"""
Synthetic multi-view problems for tests, benchmarks and Monte Carlo runs.

``street_views`` puts cameras along a street (a gentle curve, 1 m apart,
1.5 m high, looking sideways at a facade 8 m away, with some attitude
jitter; the field of view is 62 deg) and points on the facade (1 m of
relief) and the pavement, so that each point is tracked over several
cameras, as a mapping vehicle's side camera sees a street.  Observations get Gaussian pixel noise;
the start is the truth perturbed, with the gauge of bundle.py's "paper"
(camera 0 and the distance of cameras 0-1) left at the truth, so the
errors of an adjustment are directly comparable to its covariances.
"""

from typing import Tuple

import numpy as np

from lie_registration.estimation import so3
from lie_registration.vision.formats import BundleProblem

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
