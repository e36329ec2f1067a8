"""
Cameras to clouds: multi-view problems, bundle adjustment (Sec. 10.8).

* formats.py: BundleProblem (cameras, points, observations; projection
  conventions), StereoTracks, and the readers read_bal, read_bundler,
  read_stereo_tracks / read_kitti_vo (the gtsam wheel's data).
"""

from lie_registration._lazy import exports

_PUBLIC = {
    "BundleProblem": __name__ + ".formats",
    "StereoTracks": __name__ + ".formats",
    "FormatError": __name__ + ".formats",
    "read_bal": __name__ + ".formats",
    "read_bundler": __name__ + ".formats",
    "read_stereo_tracks": __name__ + ".formats",
    "read_kitti_vo": __name__ + ".formats",
    "gtsam_data_path": __name__ + ".formats",
}

__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = exports(__name__, _PUBLIC, globals())
