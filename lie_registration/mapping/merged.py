"""
The merged map: every keyframe's cloud in the map frame, voxelized.

A point ``p`` of a keyframe whose pose is ``X = (R, t, s)`` lands at
``x = s R p + t``.  Its covariance in the map frame is its measurement's,
carried by the pose (``s^2 R V R^T``), plus what the pose's own
uncertainty adds: with ``a = s R p`` and the pose error ``(w, t, s)`` of
our convention, ``dx = -[a]x w + dt + (a / s) ds``, so::

    V_map = s^2 R V R^T + J C J^T,   J = [-[a]x, I, a / s]     (3 x 7)

The map is then voxelized keeping, in each voxel, the measured point
nearest to the voxel's centroid with its own covariance ("nearest": a
mean of points of one scan would pretend their shared pose error averages
out).  The pose part makes neighbouring points' errors correlated; the
covariance of each point is its marginal.
"""

from typing import Dict, Sequence

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate

MAP_FRAME = "map"


def pose_point_covariances(points: np.ndarray,
                           pose: SimilarityEstimate) -> np.ndarray:
    """Return J C J^T (N, 3, 3) for map points of a pose (module doc)."""
    c = np.asarray(pose.covariance, dtype=float)
    a = np.asarray(points, dtype=float) - pose.translation
    j = np.zeros((len(a), 3, 7))
    j[:, :, :3] = -so3.hat(a)
    j[:, :, 3:6] = np.eye(3)
    j[:, :, 6] = a / pose.scale
    return np.einsum("nij,jk,nlk->nil", j, c, j)


def merged_cloud(clouds: Dict[int, Cloud],
                 poses: Sequence[SimilarityEstimate], voxel: float,
                 frame_id: str = MAP_FRAME) -> Cloud:
    """Return the keyframes' clouds in the map frame, voxelized."""
    parts = []
    for k in sorted(clouds):
        pose = poses[k]
        moved = clouds[k].transformed(pose, frame_id=frame_id)
        moved.attributes = {"node": np.full(len(moved), k, dtype=np.int32)}
        if moved.covariances is not None and np.any(pose.covariance):
            moved.covariances = moved.covariances + pose_point_covariances(
                moved.points, pose)
        parts.append(moved)
    cloud = Cloud.concatenate(parts)
    return cloud.voxel_downsample(voxel, "nearest")
