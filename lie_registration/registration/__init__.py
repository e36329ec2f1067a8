"""
Registration of two clouds without given correspondences.

* config.py: RegistrationConfig, the parameters people set, also the
  node's ROS parameters (parameters.py: pydantic models named
  ``section.field``; parameter_files.py: the ROS 2 YAML form).
* correspondence.py: KISS-ICP start and threshold, nearest-neighbour pairs,
  the pair model, chi-square gating.
* pipeline.py: register(), the outer associate-and-estimate loop.
* features.py: the global start (FPFH matches of descriptors.py, robust
  estimate with scale); robust_paths.py: index pairs with outliers, the
  global fallback; ambiguity.py: a second pose a symmetric scene allows.
* surface.py: voxel centroids moved onto the surface they sample.
* odometry.py: Odometry, each cloud of a sequence registered to a local map
  (localmap.py, scan_to_map.py; deskew.py, motion.py, degeneracy.py).
"""

from lie_registration._lazy import exports

_PUBLIC = {
    "register": __name__ + ".pipeline",
    "RegistrationResult": __name__ + ".pipeline",
    "RegistrationError": __name__ + ".pipeline",
    "RegistrationConfig": __name__ + ".config",
    "ConfigError": __name__ + ".config",
    "Odometry": __name__ + ".odometry",
    "OdometryStep": __name__ + ".odometry",
}

__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = exports(__name__, _PUBLIC, globals())
