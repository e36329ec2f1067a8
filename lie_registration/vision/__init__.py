"""
Cameras to clouds: epipolar geometry, two-view clouds, bundle adjustment.

The fundamental matrix (Sec. 10.7) and two-view clouds with covariances;
multi-view problems, their readers and bundle adjustment (Sec. 10.8).

* matches.py: checks of pixel matches, EpipolarInputError, the internal
  image frame (centroids, the scale f0).
* sampson.py: the Sampson error of Eq. (10.62) as residuals with their
  exact Jacobian; hartley.py: Hartley's normalized 8-point start.
* epipolar.py: fundamental_matrix, LM on the Lie algebra (Eqs. (10.64)-
  (10.80)), FundamentalEstimate; epipolar_covariance.py: the covariance of
  F, its KCR bound, F under coordinate changes; epipolar_robust.py: USAC
  inliers (OpenCV) and the homography test.
* reconstruction.py, two_view_covariance.py: two views + intrinsics ->
  essential matrix, relative pose, triangulated points with N&K Appendix
  A covariances and the shared pose error -> Cloud.
* problem.py: BundleProblem (cameras, points, observations; projection
  conventions), StereoTracks; formats.py: their readers read_bal,
  read_bundler, read_stereo_tracks / read_kitti_vo (the gtsam wheel's
  data).
* cameras.py: the camera models' projections and Jacobians (Eq. (10.88)).
* schur.py: Gauss-Newton normal equations and the Schur complement on the
  point blocks; bundle.py: bundle_adjust (LM on the Lie algebra, gauge,
  bad-input screening); bundle_covariance.py: camera and point
  covariances in the chosen gauge.
* odometry.py: stereo_odometry, rectified stereo tracks -> clouds with
  covariances -> frame-to-frame ML (robust) registration, optional
  windowed BA.
* simulate.py: synthetic streets (multi-view) and two-view scenes.
"""

from lie_registration._lazy import exports

_PUBLIC = {
    "fundamental_matrix": __name__ + ".epipolar",
    "FundamentalEstimate": __name__ + ".epipolar",
    "sampson_rms": __name__ + ".epipolar",
    "eight_point": __name__ + ".hartley",
    "EpipolarInputError": __name__ + ".matches",
    "fundamental_kcr_bound": __name__ + ".epipolar_covariance",
    "fundamental_error": __name__ + ".epipolar_covariance",
    "transform_fundamental": __name__ + ".epipolar_covariance",
    "reconstruct_two_view": __name__ + ".reconstruction",
    "TwoViewReconstruction": __name__ + ".reconstruction",
    "BundleProblem": __name__ + ".problem",
    "StereoTracks": __name__ + ".problem",
    "FormatError": __name__ + ".problem",
    "read_bal": __name__ + ".formats",
    "read_bundler": __name__ + ".formats",
    "write_bal": __name__ + ".formats",
    "read_stereo_tracks": __name__ + ".formats",
    "read_kitti_vo": __name__ + ".formats",
    "gtsam_data_path": __name__ + ".formats",
    "bundle_adjust": __name__ + ".bundle",
    "BundleResult": __name__ + ".bundle",
    "BundleInputError": __name__ + ".bundle",
    "stereo_odometry": __name__ + ".odometry",
    "triangulate_frame": __name__ + ".odometry",
    "trajectory_errors": __name__ + ".odometry",
}

__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = exports(__name__, _PUBLIC, globals())
