"""
Many clouds to one map: pose graphs of registrations and loop closures.

* tangent.py: our (w, t, s) poses and covariances to GTSAM's Pose3 and
  Similarity3 tangents and back (the adjoint of the two conventions).
* graph.py: PoseGraph (nodes, odometry and loop edges), optimized by GTSAM
  with graduated non-convexity against wrong closures, and the marginal
  covariances; g2o files.
* drift.py: the odometry's rotation drift per metre, one unknown per drive.
* descriptors.py: the scan context place descriptor, vectorized.
* scan_odometry.py: the odometry edges of a sequence (consecutive
  registrations).
* closures.py: loop-closure candidates (current estimate, places) and
  their verification by register().
* mapper.py: MapBuilder, drives and loose scans to one optimized graph.
* merged.py: the merged map cloud with per-point covariances.
* mapfile.py: the saved map (map.ply, poses, g2o, places) and reading it.
* localize.py: Localizer, scans registered to a saved map.

docs/mapping.md describes them for users.
"""

from lie_registration._lazy import exports

_PUBLIC = {
    "PoseGraph": __name__ + ".graph",
    "GraphSolution": __name__ + ".graph",
    "GraphInputError": __name__ + ".tangent",
    "MapBuilder": __name__ + ".mapper",
    "merged_cloud": __name__ + ".merged",
    "SavedMap": __name__ + ".mapfile",
    "read_map": __name__ + ".mapfile",
    "write_map": __name__ + ".mapfile",
    "MapFileError": __name__ + ".mapfile",
    "Localizer": __name__ + ".localize",
}

__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = exports(__name__, _PUBLIC, globals())
