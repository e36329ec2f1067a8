"""
Cameras to clouds: multi-view problems, bundle adjustment (Sec. 10.8).

* formats.py: BundleProblem (cameras, points, observations; projection
  conventions), StereoTracks, and the readers read_bal, read_bundler,
  read_stereo_tracks / read_kitti_vo (the gtsam wheel's data).
* cameras.py: the camera models' projections and Jacobians (Eq. (10.88)).
* schur.py: Gauss-Newton normal equations and the Schur complement on the
  point blocks; bundle.py: bundle_adjust (LM on the Lie algebra, gauge,
  bad-input screening); bundle_covariance.py: camera and point
  covariances in the chosen gauge.  simulate.py: synthetic streets.
* odometry.py: stereo_odometry, rectified stereo tracks -> clouds with covariances
  -> frame-to-frame ML (robust) registration, optional windowed BA.
"""

from lie_registration._lazy import exports

_PUBLIC = {
    "BundleProblem": __name__ + ".formats",
    "StereoTracks": __name__ + ".formats",
    "FormatError": __name__ + ".formats",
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
