"""
FPFH descriptors of a cloud's voxel centroids and their matches.

``fpfh(cloud, voxel, normal_radius, feature_radius)``: Open3D's FPFH of
the cloud's voxel centroids (normals oriented towards the centroid, so
that the descriptors do not depend on the rotation); ``match(src, tgt)``:
nearest neighbours in descriptor space, mutual and by Lowe's ratio; both
for the global start (features.py).
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation.threads import single_blas_thread

ORIENT = True
MAX_FEATURES = 6000      # at most this many descriptors per cloud are matched


@dataclass
class Features:
    """FPFH descriptors of the usable voxel centroids of a cloud."""

    index: np.ndarray         # (M,) a cloud index per centroid (its first)
    points: np.ndarray        # (M, 3) voxel centroids
    covariances: Optional[np.ndarray]   # (M, 3, 3) of the centroids
    descriptors: np.ndarray   # (M, 33)
    voxel: float

    def match_covariances(self, idx: np.ndarray, sigma: float
                          ) -> np.ndarray:
        """Return centroids' covariances (absolute) plus sigma^2 I of a match."""
        out = np.broadcast_to(np.eye(3) * sigma ** 2, (len(idx), 3, 3)).copy()
        if self.covariances is not None:
            out += self.covariances[idx]
        return out


def fpfh(cloud: Cloud, voxel: float, normal_radius: float,
         feature_radius: float, max_nn: int = 100) -> Features:
    """
    Return FPFH descriptors (Open3D) of the cloud's voxel centroids.

    Cloud.voxel_downsample ("mean": centroids with covariance sum V / n^2)
    first; radii are in voxels.  A centroid with no neighbour within the
    feature radius has an all-zero histogram and is dropped; of more than
    MAX_FEATURES usable centroids a seeded random sample is kept (the
    exact matching costs their product).
    """
    import open3d as o3d
    down, index = cloud.voxel_downsample(voxel, "mean", return_index=True)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(down.points))
    search = o3d.geometry.KDTreeSearchParamHybrid
    pcd.estimate_normals(search(radius=normal_radius * voxel, max_nn=30))
    if ORIENT:
        pcd.orient_normals_towards_camera_location(down.points.mean(axis=0))
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, search(radius=feature_radius * voxel, max_nn=max_nn))
    desc = np.asarray(feat.data).T
    usable = np.flatnonzero(np.any(desc != 0.0, axis=1))
    if len(usable) > MAX_FEATURES:          # bound the matching's cost
        rng = np.random.default_rng(len(usable))
        usable = np.sort(rng.choice(usable, MAX_FEATURES, replace=False))
    covs = None if down.covariances is None else down.covariances[usable]
    if covs is not None and cloud.covariance_kind != "absolute":
        covs = None
    return Features(index[usable], down.points[usable], covs,
                    np.ascontiguousarray(desc[usable]), voxel)


def match(src: Features, tgt: Features, mutual: bool = True,
          ratio: float = 1.0, max_matches: int = 3000) -> np.ndarray:
    """
    Return (M, 2) indices into src / tgt features of the kept matches.

    Nearest neighbours in descriptor space; ``mutual``: the target's
    nearest source must be the same point; ``ratio`` < 1: Lowe's test
    ``d1 < ratio d2``.  At most ``max_matches``, best ratio first.
    """
    near, score, back = nearest_descriptors(src.descriptors,
                                            tgt.descriptors)
    keep = np.ones(len(near), bool)
    if mutual:
        keep &= back[near] == np.arange(len(near))
    if ratio < 1.0:
        keep &= score < ratio
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(score[idx], kind="stable")[:max_matches]]
    return np.stack([idx, near[idx]], axis=1)


def nearest_descriptors(a: np.ndarray, b: np.ndarray, block: int = 512):
    """
    Exact nearest neighbours both ways between descriptor sets, by blocks.

    Returns (nearest b of each a, its distance over the second nearest's,
    nearest a of each b).  Squared distances ``|a|^2 + |b|^2 - 2 a.b`` in
    float32 blocks of ``block`` rows, one matrix product each, on one BLAS
    thread (two threads on this shared 2-core machine were 3x slower):
    about 65 ms for 3,600 x 3,500 FPFH descriptors, where scipy's cKDTree
    in 33 dimensions took 200-290 ms.
    """
    a32 = np.ascontiguousarray(a, dtype=np.float32)
    bt = np.ascontiguousarray(np.asarray(b, dtype=np.float32).T)
    na = np.einsum("ij,ij->i", a32, a32)
    nb = np.einsum("ij,ji->i", bt.T, bt)
    near = np.zeros(len(a), np.int64)
    score = np.zeros(len(a))
    col_best = np.full(len(nb), np.inf, np.float32)
    col_arg = np.zeros(len(nb), np.int64)
    cols_all = np.arange(len(nb))
    with single_blas_thread():
        for start in range(0, len(a), block):
            d2 = a32[start:start + block] @ bt
            d2 *= -2.0
            d2 += nb
            d2 += na[start:start + block, None]
            r = np.arange(len(d2))
            j1 = d2.argmin(axis=1)
            v1 = d2[r, j1].copy()
            if d2.shape[1] > 1:
                d2[r, j1] = np.inf
                v2 = d2.min(axis=1)
                d2[r, j1] = v1
                with np.errstate(divide="ignore", invalid="ignore"):
                    score[start:start + block] = np.where(
                        v2 > 0, np.sqrt(np.maximum(v1, 0.0) / v2), 0.0)
            near[start:start + block] = j1
            rows = d2.argmin(axis=0)
            vals = d2[rows, cols_all]
            better = vals < col_best
            col_best[better] = vals[better]
            col_arg[better] = rows[better] + start
    return near, score, col_arg
