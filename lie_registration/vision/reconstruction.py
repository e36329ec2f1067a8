"""
Two views to a cloud with covariances: F -> E -> relative pose -> points.

With intrinsics K1, K2 (pixels) the essential matrix of our convention
``x1n^T E x2n = 0`` (``xn = K^-1 (u, v, 1)``) is ``E = K1^T F K2``,
projected onto the essential matrices (two equal singular values).  It
factors as ``E = [t]x R``, where R is camera 2's orientation and t its
centre in camera 1's frame (the camera maps ``r -> R^T (r - t)``; so
``F = K1^-T [t]x R K2^-1`` as clouds/stereo.py's fundamental_from_cameras
gives it).  Of the four factorizations the one that puts the most
points in front of both cameras is kept (cheirality).  Points are then
triangulated by optimal correction and their covariances are N&K's
Appendix A (clouds/stereo.py), with the pixel noise sigma_hat of the F
fit unless given.

Gauge, as the paper fixes it: camera 1 is the world frame and the
baseline has unit length, ``|t| = 1``.  Coordinates and covariances are
in that unit (covariance_kind "absolute": baseline units^2).  Each
point's covariance is Appendix A's (given the two cameras) plus what the
error of the relative pose adds (two_view_covariance.py): the pose comes
from the same matches, and its error, common to all points, is most of
the points' error in this gauge.  The cloud holds the marginal
covariances; the correlation between points through the pose is not in
it.
"""

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.stereo import (camera_matrix, intrinsics_arg,
                                            stereo, triangulate)
from lie_registration.clouds.covariance_checks import CovarianceError
from lie_registration.estimation import so3
from lie_registration.vision.epipolar import (fundamental_matrix,
                                              FundamentalEstimate,
                                              UNDETERMINED)
from lie_registration.vision.epipolar_verdict import noise_reason
from lie_registration.vision.matches import check_matches, EpipolarInputError
from lie_registration.vision.two_view_covariance import (
    pose_covariance_terms, similarity_covariance)

# Parallax (rad) below which a point is taken to be at infinity: its
# depth is unobservable and it is left out of the cloud.
MIN_PARALLAX = 1e-6

_W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class TwoViewReconstruction:
    """
    The cloud of two views, the relative pose and what was left out.

    ``cloud``: points in camera 1's frame (gauge |t| = 1) with their
    covariances, attribute ``match_index`` (the row of x1, x2).
    ``rotation``, ``translation``: camera 2's orientation and centre.
    ``essential``: ``[t]x R`` (``x1n^T E x2n = 0``).  ``cameras``: the two
    3x4 pixel projection matrices ``K (R^T, -R^T t)``.  ``valid`` (N,):
    the matches that became points (F inliers, each counted once, in front
    of both cameras, with parallax).  ``sigma_px``: the pixel noise the
    covariances assume.
    ``reasons``: why the result may not be usable (empty when ok).
    ``independent_covariances`` (M, 3, 3): Appendix A's part of each
    point's error; ``pose_jacobians`` (M, 3, 5): how each point moves with
    the pose (rotation ``R <- exp([w]x) R``, then the two directions of t);
    ``pose_covariance`` (5, 5): the pose's.  The cloud's covariance is
    ``independent + Q V[theta] Q^T`` (with pose_uncertainty).
    """

    def registration_covariance(self, estimate, source_cov,
                                target_cov) -> np.ndarray:
        """
        Return the 7x7 covariance of (w, t, s) of registering this cloud.

        ``estimate`` maps ``cloud.points`` (given with ``source_cov``) onto
        a target measured with ``target_cov`` (both absolute).  Unlike
        the estimator's own covariance it holds the relative pose's error,
        common to all points (two_view_covariance.similarity_covariance).
        """
        return similarity_covariance(
            estimate, self.cloud.points, np.asarray(source_cov, float),
            np.asarray(target_cov, float), self.independent_covariances,
            self.pose_jacobians, self.pose_covariance)

    cloud: Cloud
    rotation: np.ndarray
    translation: np.ndarray
    essential: np.ndarray
    fundamental: FundamentalEstimate
    cameras: tuple
    valid: np.ndarray
    sigma_px: float
    reasons: List[str] = field(default_factory=list)
    independent_covariances: Optional[np.ndarray] = None
    pose_jacobians: Optional[np.ndarray] = None
    pose_covariance: Optional[np.ndarray] = None

    @property
    def status(self) -> str:
        """Return "ok", "suspect" (reasons given) or "failed" (no points)."""
        if len(self.cloud) == 0:
            return "failed"
        return "suspect" if self.reasons else "ok"

    def to_dict(self) -> dict:
        """Return the JSON-ready fields."""
        return {"rotation": self.rotation.tolist(),
                "translation": self.translation.tolist(),
                "essential": self.essential.tolist(),
                "camera1": self.cameras[0].tolist(),
                "camera2": self.cameras[1].tolist(),
                "num_points": len(self.cloud),
                "num_matches": int(len(self.valid)),
                "sigma_px": self.sigma_px, "status": self.status,
                "reasons": list(self.reasons),
                "fundamental": self.fundamental.to_dict()}


def essential_from_fundamental(fmat, k1, k2) -> np.ndarray:
    """Return ``E = K1^T F K2`` projected to ``U diag(1, 1, 0) V^T``."""
    u, _, vt = np.linalg.svd(k1.T @ fmat @ k2)
    return (u[:, :2] @ vt[:2])


def pose_candidates(essential: np.ndarray):
    """Return the four (R, t), |t| = 1, with ``[t]x R ~ E`` (either sign)."""
    u, _, vt = np.linalg.svd(essential)
    u = u * np.sign(np.linalg.det(u))     # rotations; E is unchanged
    vt = vt * np.sign(np.linalg.det(vt))
    out = []
    for rot in (u @ _W @ vt, u @ _W.T @ vt):
        for t in (u[:, 2], -u[:, 2]):
            out.append((rot, t / np.linalg.norm(t)))
    return out


def reconstruct_two_view(x1, x2, intrinsics, intrinsics2=None, *,
                         robust: bool = False,
                         fundamental: Optional[FundamentalEstimate] = None,
                         sigma_px: Optional[float] = None,
                         pose_uncertainty: bool = True,
                         f0: Optional[float] = None
                         ) -> TwoViewReconstruction:
    """
    Reconstruct matched pixels of two calibrated views as a Cloud.

    :param x1: (N, 2) pixels in image 1 (the frame of ``intrinsics``).
    :param x2: (N, 2) the matching pixels in image 2.
    :param intrinsics: K1, 3x3 ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
    :param intrinsics2: K2; None means the same camera (K1).
    :param robust: passed to ``fundamental_matrix`` (USAC inliers).
    :param fundamental: an estimate of F on these matches to use instead.
    :param sigma_px: pixel noise for the covariances; None uses the F
        fit's sigma_hat.  Given, the Sampson residuals are tested against
        it (chi-square, epipolar_verdict.py): "suspect" when too large.
    :param pose_uncertainty: add the relative pose's error to each
        point's covariance (two_view_covariance.py); False gives N&K
        Appendix A alone, the covariance given the two cameras.
    :param f0: the image scale constant of the triangulation (Eq. (36) of
        N&K); None uses K1's fx.  Results do not depend on it.
    :returns: TwoViewReconstruction (points, pose, covariances, verdict).
    :raises EpipolarInputError: bad matches or intrinsics.
    """
    x1, x2 = check_matches(x1, x2)
    try:
        k1 = intrinsics_arg("intrinsics", intrinsics)
        k2 = (k1 if intrinsics2 is None
              else intrinsics_arg("intrinsics2", intrinsics2))
    except CovarianceError as err:
        raise EpipolarInputError(str(err)) from None
    fe = (fundamental if fundamental is not None
          else fundamental_matrix(x1, x2, robust=robust))
    if len(fe.inliers) != len(x1):
        raise EpipolarInputError(f"fundamental was fitted to "
                                 f"{len(fe.inliers)} matches, x1 has "
                                 f"{len(x1)}")
    f0 = float(k1[0, 0]) if f0 is None else float(f0)
    sigma = fe.noise_level if sigma_px is None else float(sigma_px)
    if not (np.isfinite(sigma) and sigma >= 0):
        raise EpipolarInputError(f"sigma_px must be a number >= 0, got "
                                 f"{sigma_px!r}")
    if fe.stop_reason == UNDETERMINED:
        return _failed(fe, sigma, k1, k2, f0, fe.degeneracy)
    reasons = list(fe.reasons)
    if sigma_px is not None:
        reasons.append(noise_reason(fe.residuals[_fitted(fe)], sigma))
    reasons = [r for r in reasons if r]
    try:
        return _reconstruct(x1, x2, k1, k2, fe, sigma, pose_uncertainty, f0,
                            reasons)
    except CovarianceError as err:       # a match at the epipoles
        return _failed(fe, sigma, k1, k2, f0, str(err))


def _fitted(fe: FundamentalEstimate) -> np.ndarray:
    """Return the matches F was fitted to, each counted once."""
    return fe.inliers if fe.distinct is None else fe.inliers & fe.distinct


def _failed(fe, sigma, k1, k2, f0, reason) -> TwoViewReconstruction:
    """Return an empty reconstruction (status "failed") with the reason."""
    scale = np.diag([f0, f0, 1.0])
    cam = scale @ camera_matrix(np.eye(3), np.zeros(3), k1, f0)
    return TwoViewReconstruction(
        cloud=Cloud(np.zeros((0, 3)), np.zeros((0, 3, 3)),
                    frame_id="camera1",
                    attributes={"match_index": np.zeros(0, np.int32)}),
        rotation=np.eye(3), translation=np.zeros(3),
        essential=np.zeros((3, 3)), fundamental=fe, cameras=(cam, cam),
        valid=np.zeros(len(fe.inliers), dtype=bool), sigma_px=sigma,
        reasons=[reason], independent_covariances=np.zeros((0, 3, 3)),
        pose_jacobians=np.zeros((0, 3, 5)), pose_covariance=np.zeros((5, 5)))


def _reconstruct(x1, x2, k1, k2, fe, sigma, pose_uncertainty, f0, reasons):
    """E, the pose by cheirality, points and covariances."""
    ess = essential_from_fundamental(fe.matrix, k1, k2)
    idx = np.flatnonzero(_fitted(fe))
    best = None
    for rot, t in pose_candidates(ess):
        cams = (camera_matrix(np.eye(3), np.zeros(3), k1, f0),
                camera_matrix(rot, t, k2, f0))
        pts = triangulate(*cams, x1[idx], x2[idx], f0=f0)
        front = (pts[:, 2] > 0) & ((pts - t) @ rot[:, 2] > 0)
        if best is None or front.sum() > best[0].sum():
            best = (front, rot, t, cams, pts)
    front, rot, t, cams, pts = best
    keep = front & (_parallax(pts, t) > MIN_PARALLAX)
    if keep.sum() < 0.5 * len(idx):
        reasons.append(f"only {int(front.sum())} of {len(idx)} inlier "
                       f"matches are in front of both cameras (cheirality)")
    pts = pts[keep]
    covs = (stereo(pts, *cams, sigma_px=sigma, f0=f0) if len(pts)
            else np.zeros((0, 3, 3)))
    q, v_pose = np.zeros((len(pts), 3, 5)), np.zeros((5, 5))
    independent = covs
    if len(pts):
        share, q, v_pose = pose_covariance_terms(
            pts, rot, t, k1, k2, fe.matrix, x1[idx], x2[idx], sigma)
        if pose_uncertainty:
            covs = covs + share
    valid = np.zeros(len(x1), dtype=bool)
    valid[idx[keep]] = True
    cloud = Cloud(pts, covs, frame_id="camera1", covariance_kind="absolute",
                  attributes={"match_index": idx[keep].astype(np.int32)})
    scale = np.diag([f0, f0, 1.0])
    return TwoViewReconstruction(
        cloud=cloud, rotation=rot, translation=t,
        essential=so3.hat(t) @ rot,
        fundamental=fe, cameras=(scale @ cams[0], scale @ cams[1]),
        valid=valid, sigma_px=sigma, reasons=reasons,
        independent_covariances=independent, pose_jacobians=q,
        pose_covariance=v_pose)


def _parallax(points: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Return the angle (rad) between the two rays to each point."""
    r1, r2 = points, points - t
    sin = np.linalg.norm(np.cross(r1, r2), axis=1)
    cos = np.sum(r1 * r2, axis=1)
    return np.arctan2(sin, cos)
