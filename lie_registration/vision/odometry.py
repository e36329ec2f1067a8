"""
Stereo odometry from rectified feature tracks (gtsam's KITTI VO_* files).

Per frame, each tracked landmark is triangulated from its rectified stereo
measurement (``Z = f b / d``) with the first-order covariance of
clouds/covariance.py's ``rectified_stereo`` (pixel noise ``sigma_px`` on
the left column and row, ``sqrt(2) sigma_px`` on the disparity).
Consecutive frames share landmark ids, so the pairs are known: frame k's
cloud (source) is registered to frame k-1's (target) by

* ``"closed_form"``: the isotropic rigid closed form (Arun / Method 1) on
  the robust step's inliers;
* ``"ml"``: the ML rigid estimate with both clouds' covariances
  (estimation.robust_similarity: pruning and GNC for outliers, then
  estimate_similarity on the inliers);
* ``"ml_ba"``: ``"ml"``, then bundle adjustment (bundle.py) of a sliding
  window of the last ``window`` frames: one pinhole camera per frame whose
  right image is a rigidly attached camera (observation offset ``(-b, 0,
  0)``), so the baseline fixes the scale; the window's first frame is
  held (gauge "camera0").

Poses are camera-to-world (x right, y down, z forward), the first frame at
the file's first pose.  Frame k's pose is
``pose[k-1] @ T`` with T mapping frame k's coordinates into frame k-1's.
"""

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

from lie_registration.errors import LieRegistrationError
from lie_registration.clouds.covariance import rectified_stereo
from lie_registration.estimation import so3
from lie_registration.estimation.closed_form import closed_form_similarity
from lie_registration.estimation.robust import robust_similarity
from lie_registration.vision.bundle import bundle_adjust
from lie_registration.vision.problem import BundleProblem, StereoTracks

METHODS = ("closed_form", "ml", "ml_ba")


class OdometryInputError(LieRegistrationError, ValueError):
    """Stereo odometry cannot run on these tracks or options."""


@dataclass
class StereoFrame:
    """One frame's landmarks, points in its left camera, covariances (m^2)."""

    frame_id: int
    landmarks: np.ndarray
    points: np.ndarray
    covariances: np.ndarray
    left: np.ndarray          # (K, 2) pixels (u_left, v)
    right: np.ndarray         # (K, 2) pixels (u_right, v)
    dropped: int = 0          # measurements with too small a disparity


def triangulate_frame(tracks: StereoTracks, frame_id: int,
                      sigma_px: float = 0.5,
                      min_disparity: float = 1.0) -> StereoFrame:
    """
    Return a frame's stereo points with their covariances.

    Measurements whose disparity ``u_left - u_right`` is below
    ``min_disparity`` pixels (at infinity or mismatched) are dropped and
    counted in ``dropped``.
    """
    sel = tracks.in_frame(frame_id)
    disp = tracks.u_left[sel] - tracks.u_right[sel]
    ok = disp >= min_disparity
    sel, disp = sel[ok], disp[ok]
    z = tracks.fx * tracks.baseline / disp
    x = (tracks.u_left[sel] - tracks.cx) * z / tracks.fx
    y = (tracks.v[sel] - tracks.cy) * z / tracks.fy
    pts = np.column_stack([x, y, z])
    cov = rectified_stereo(pts, tracks.baseline, tracks.fx,
                           sigma_disparity=np.sqrt(2.0) * sigma_px,
                           sigma_px=sigma_px)
    return StereoFrame(int(frame_id), tracks.landmark[sel], pts, cov,
                       np.column_stack([tracks.u_left[sel], tracks.v[sel]]),
                       np.column_stack([tracks.u_right[sel], tracks.v[sel]]),
                       int((~ok).sum()))


@dataclass
class OdometryResult:
    """
    A trajectory: frame ids (F,), camera-to-world poses (F, 4, 4).

    ``steps`` has one dict per frame after the first: pairs, inliers,
    sigma_hat of the ML step, and, with BA, its RMS reprojection error.
    """

    method: str
    frame_ids: np.ndarray
    poses: np.ndarray
    steps: List[Dict] = field(default_factory=list)
    timing: Dict[str, float] = field(default_factory=dict)


def stereo_odometry(tracks: StereoTracks, method: str = "ml", *,
                    sigma_px: float = 0.5, window: int = 5,
                    frames: Optional[np.ndarray] = None,
                    min_disparity: float = 1.0) -> OdometryResult:
    """
    Track the left camera through the frames (module docstring).

    ``frames``: the frame ids to use, in order (default: every frame with
    measurements); ``window``: frames per bundle adjustment ("ml_ba").
    """
    if method not in METHODS:
        raise OdometryInputError(f"method must be one of {METHODS}, got "
                                 f"{method!r}")
    if int(window) < 2:
        raise OdometryInputError(f"window must be >= 2 frames, got {window}")
    ids = tracks.frame_ids() if frames is None else np.asarray(frames, int)
    if len(ids) < 2:
        raise OdometryInputError(f"need at least two frames, got {len(ids)}")
    t0 = time.perf_counter()
    pose0 = tracks.pose(ids[0])
    views = [triangulate_frame(tracks, ids[0], sigma_px, min_disparity)]
    poses = [pose0]
    steps: List[Dict] = []
    outliers: set = set()
    t_ba = 0.0
    for fid in ids[1:]:
        cur = triangulate_frame(tracks, fid, sigma_px, min_disparity)
        prev = views[-1]
        common, i_cur, i_prev = np.intersect1d(
            cur.landmarks, prev.landmarks, return_indices=True)
        if len(common) < 3:
            raise OdometryInputError(f"frames {prev.frame_id} and {fid} "
                                     f"share {len(common)} landmarks (< 3)")
        est = robust_similarity(cur.points[i_cur], prev.points[i_prev],
                                cur.covariances[i_cur],
                                prev.covariances[i_prev], model="rigid")
        inl = est.inliers
        outliers.update(common[~inl].tolist())
        if method == "closed_form":
            est = closed_form_similarity(cur.points[i_cur][inl],
                                         prev.points[i_prev][inl],
                                         with_scale=False)
        poses.append(poses[-1] @ est.matrix())
        views.append(cur)
        step = dict(frame=int(fid), pairs=int(len(common)),
                    inliers=int(inl.sum()),
                    sigma_hat=float(est.noise_level))
        if method == "ml_ba":
            t1 = time.perf_counter()
            step.update(_window_ba(tracks, views[-window:],
                                   poses, len(poses) - len(views[-window:]),
                                   outliers))
            t_ba += time.perf_counter() - t1
        steps.append(step)
    return OdometryResult(method, np.asarray(ids), np.stack(poses), steps,
                          dict(total=time.perf_counter() - t0,
                               bundle_adjustment=t_ba))


def _window_ba(tracks: StereoTracks, views: List[StereoFrame],
               poses: List[np.ndarray], first: int, outliers: set) -> Dict:
    """Refine the poses of a window of frames in place; return stats."""
    rot, trans, cam, pt, obs, off = [], [], [], [], [], []
    seen: Dict[int, int] = {}
    world_pts: List[np.ndarray] = []
    right = np.array([-tracks.baseline, 0.0, 0.0])
    for j, view in enumerate(views):
        pose = poses[first + j]
        rot.append(pose[:3, :3].T)                  # world to camera
        trans.append(-pose[:3, :3].T @ pose[:3, 3])
        keep = ~np.isin(view.landmarks, list(outliers))
        for k in np.flatnonzero(keep):
            lm = int(view.landmarks[k])
            if lm not in seen:
                seen[lm] = len(world_pts)
                world_pts.append(pose[:3, :3] @ view.points[k] +
                                 pose[:3, 3])
        idx = np.array([seen[int(lm)] for lm in view.landmarks[keep]],
                       dtype=np.int64)
        # The left image, then the right one: the rig's second camera.
        cam += [np.full(len(idx), j)] * 2
        pt += [idx, idx]
        obs += [view.left[keep], view.right[keep]]
        off += [np.zeros((len(idx), 3)), np.tile(right, (len(idx), 1))]
    prob = BundleProblem(np.array(rot), np.array(trans), tracks.fx,
                         np.array(world_pts), np.concatenate(cam),
                         np.concatenate(pt), np.concatenate(obs),
                         principal_point=[tracks.cx, tracks.cy],
                         camera_model="pinhole", offsets=np.concatenate(off))
    ba = bundle_adjust(prob, intrinsics=(), gauge="camera0",
                       max_iterations=20, function_tolerance=1e-8)
    refined = ba.problem
    for j in range(1, len(views)):
        pose = np.eye(4)
        pose[:3, :3] = refined.rotations[j].T
        pose[:3, 3] = refined.camera_centers()[j]
        poses[first + j] = pose
    return dict(ba_rms=ba.rms_reprojection_error, ba_initial=ba.initial_rms,
                ba_iterations=ba.iterations)


def trajectory_errors(result: OdometryResult, reference: np.ndarray
                      ) -> Dict[str, float]:
    """
    Return evo's APE and RPE of a trajectory against reference poses.

    ``reference`` (F, 4, 4) camera-to-world poses of the same frames.
    APE: translation RMSE (m), no alignment (both start at the same
    pose).  RPE per frame step: translation RMSE (m) and rotation RMSE
    (deg).  Drift: the mean translation error of the 100 m segments (evo
    RPE, delta 100 m), in m per 100 m, and the end-point error over the
    path length.  Needs evo (the test extra).  The reference's rotations
    are orthonormalized first (the VO files print 6 digits).
    """
    from evo.core import metrics, trajectory
    from evo.core.metrics import PoseRelation, Unit

    reference = np.array(reference, dtype=float)
    # The files print rotations to 6 digits: orthonormalize for evo.
    reference[:, :3, :3] = so3.project(reference[:, :3, :3])
    ref = trajectory.PosePath3D(poses_se3=list(reference))
    est = trajectory.PosePath3D(poses_se3=list(result.poses))
    rmse = metrics.StatisticsType.rmse

    def stat(relation, **kw):
        m = metrics.APE(relation) if not kw else metrics.RPE(relation, **kw)
        m.process_data((ref, est))
        return m

    length = float(np.sum(np.linalg.norm(
        np.diff(np.asarray(reference)[:, :3, 3], axis=0), axis=1)))
    out = dict(
        length_m=length,
        ape_translation_rmse_m=stat(PoseRelation.translation_part)
        .get_statistic(rmse),
        rpe_translation_rmse_m=stat(PoseRelation.translation_part, delta=1,
                                    delta_unit=Unit.frames).get_statistic(
                                        rmse),
        rpe_rotation_rmse_deg=stat(PoseRelation.rotation_angle_deg, delta=1,
                                   delta_unit=Unit.frames).get_statistic(
                                       rmse),
        end_error_m=float(np.linalg.norm(result.poses[-1, :3, 3] -
                                         np.asarray(reference)[-1, :3, 3])))
    out["end_error_per_100m"] = 100.0 * out["end_error_m"] / length
    if length > 100.0:
        out["drift_m_per_100m"] = stat(
            PoseRelation.translation_part, delta=100, delta_unit=Unit.meters,
            all_pairs=True).get_statistic(metrics.StatisticsType.mean)
    return {k: float(v) for k, v in out.items()}
