"""
A saved map: the files ``lie-registration map`` writes and the node loads.

A map directory holds

* ``map.ply``: the merged cloud in the map frame with per-point
  covariances (merged.py), the ``cov_xx ... cov_zz`` PLY properties;
* ``poses.tum`` / ``poses.kitti``: the optimized pose of every input
  cloud (map <- cloud), one row per cloud in input order: TUM
  ``stamp tx ty tz qx qy qz qw`` (stamp in s: the cloud's stamp, or its
  index when clouds have none) and KITTI's 3x4 row-major matrices; evo
  reads both;
* ``graph.g2o``: the pose graph (SE(3) maps; gtsam.writeG2o, 6 significant
  digits), nodes at their optimized poses;
* ``places.npz``: what localization needs besides the cloud: every node's
  pose and scan context, which nodes are keyframes, and the map voxel.

``write_map(directory, builder, voxel)`` writes them into an existing
directory (apps/map.py makes it appear only when complete);
``read_map(path)`` reads a directory (or its map.ply) back as a SavedMap.
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Dict

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.drive_files import tum_lines
from lie_registration.clouds.files import read_cloud, write_cloud
from lie_registration.errors import LieRegistrationError
from lie_registration.mapping.merged import merged_cloud

MAP_CLOUD = "map.ply"
POSES_TUM = "poses.tum"
POSES_KITTI = "poses.kitti"
GRAPH = "graph.g2o"
PLACES = "places.npz"
FILES = (MAP_CLOUD, POSES_TUM, POSES_KITTI, GRAPH, PLACES)


class MapFileError(LieRegistrationError, ValueError):
    """A map directory is missing a file or holds a broken one."""


@dataclass
class SavedMap:
    """A map read back: its cloud and the places it was seen from."""

    cloud: Cloud                  # map frame, with covariances
    poses: np.ndarray             # (n, 4, 4) map <- cloud of every node
    contexts: np.ndarray          # (n, rings, sectors) scan contexts
    keyframes: np.ndarray         # (n,) bool
    voxel: float                  # the map's voxel (m)


def stamps_of(builder) -> np.ndarray:
    """Return each node's stamp (ns); the index in s where one is None."""
    return np.array([n.stamp if n.stamp is not None else k * 10 ** 9
                     for k, n in enumerate(builder.nodes)], dtype=np.int64)


def kitti_lines(poses) -> list:
    """Return KITTI pose rows: the 3x4 [s R | t] row-major, 12 numbers."""
    return [" ".join(f"{v:.9e}" for v in np.asarray(m)[:3, :4].ravel())
            + "\n" for m in poses]


def write_map(directory, builder, voxel: float) -> Dict[str, str]:
    """Write the map files of a MapBuilder into ``directory``; their paths."""
    out = Path(directory)
    poses = [p.matrix() for p in builder.poses]
    paths = {name: str(out / name) for name in FILES}
    cloud = merged_cloud(builder.clouds, builder.poses, voxel)
    write_cloud(cloud, paths[MAP_CLOUD])
    with open(paths[POSES_TUM], "w") as f:
        f.writelines(tum_lines(stamps_of(builder), poses))
    with open(paths[POSES_KITTI], "w") as f:
        f.writelines(kitti_lines(poses))
    if builder.model == "rigid":
        sol = builder.solution
        edges = [e for e, ok in zip(builder.graph.edges, sol.inlier) if ok] \
            if sol is not None else None
        builder.graph.write_g2o(paths[GRAPH], builder.poses, edges)
    else:
        del paths[GRAPH]
    n = len(builder.nodes)
    contexts = np.array([builder.contexts[k] for k in range(n)])
    keyframes = np.array([node.keyframe for node in builder.nodes], bool)
    np.savez(paths[PLACES], poses=np.array(poses), contexts=contexts,
             keyframes=keyframes, voxel=float(voxel))
    return paths


def read_map(path) -> SavedMap:
    """Read a map directory (or its map.ply) written by ``write_map``."""
    path = Path(path)
    folder = path.parent if path.suffix.lower() == ".ply" else path
    missing = [name for name in (MAP_CLOUD, PLACES)
               if not (folder / name).is_file()]
    if missing:
        raise MapFileError(f"{folder}: not a map directory (no "
                           f"{', '.join(missing)}; lie-registration map "
                           f"writes one)")
    cloud = read_cloud(folder / MAP_CLOUD)
    if cloud.covariances is None:
        raise MapFileError(f"{folder / MAP_CLOUD}: the map has no "
                           f"covariances")
    try:
        with np.load(folder / PLACES, allow_pickle=False) as z:
            places = {k: z[k] for k in ("poses", "contexts", "keyframes",
                                        "voxel")}
    except (OSError, ValueError, KeyError) as err:
        raise MapFileError(f"{folder / PLACES}: cannot read: {err}") \
            from None
    n = len(places["poses"])
    if places["poses"].shape != (n, 4, 4) or len(places["contexts"]) != n \
            or len(places["keyframes"]) != n:
        raise MapFileError(f"{folder / PLACES}: poses, contexts and "
                           f"keyframes disagree in length")
    cloud.frame_id = "map"
    return SavedMap(cloud, places["poses"], places["contexts"],
                    places["keyframes"].astype(bool),
                    float(places["voxel"]))
