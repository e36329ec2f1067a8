"""
Clouds with per-point covariances: the Cloud, covariance models, files.

* cloud.py: Cloud (select, transform, voxel downsampling with covariances).
* covariance.py: sensor covariance models (isotropic, range-bearing,
  rectified stereo, surface) and model_from_config; stereo.py: two
  calibrated cameras (N&K Appendix A) and optimal triangulation;
  covariance_checks.py: validate, regularize, argument checks.
* files.py: PLY / PCD (Open3D), CSV, NPZ.  simulate.py: simulated scenes,
  LiDAR scans and objects for tests, benchmarks, the demo and warm-up;
  meshes.py: objects and rooms of Open3D's primitives, sampled
  independently, pairs of clouds and known pairs with outliers.
* Simulated LiDAR drives (docs/simulation.md): paths.py (filleted routes),
  world.py (labelled meshes, terrain, cars), streets.py (the town and the
  tunnel), lidar.py (spinning sensors), drive.py (trajectory, scans with
  their truth),
  drive_files.py (PLY / KITTI .bin directories, TUM truth).
"""

from lie_registration._lazy import exports

_PUBLIC = {
    "Cloud": __name__ + ".cloud",
    "CloudError": __name__ + ".cloud",
    "read_cloud": __name__ + ".files",
    "write_cloud": __name__ + ".files",
    "CloudFileError": __name__ + ".files",
}

__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = exports(__name__, _PUBLIC, globals())
