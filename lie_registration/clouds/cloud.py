"""
Point clouds whose points carry their own 3x3 covariance matrices.

A ``Cloud`` holds points (N, 3) and covariances (N, 3, 3) in float64, says
whether the covariances are ``"absolute"`` (m^2, the default for sensor
data) or ``"normalized"`` (known up to one common factor, as the estimator
needs them; see estimation/similarity.py), and carries frame_id, stamp
(integer nanoseconds) and any other per-point attributes (intensity, ring,
time...).  Voxel downsampling keeps a covariance for every kept point.
Files are in clouds/files.py.
"""

from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence

import numpy as np

from lie_registration.errors import LieRegistrationError
from lie_registration.clouds import kernels
from lie_registration.estimation.checks import check_covariances

COVARIANCE_KINDS = ("absolute", "normalized")


# Upper-triangle entries in the PointCloud2 / PLY / PCD field order.
COV_FIELDS = ("cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz")


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


class CloudError(LieRegistrationError, ValueError):
    """A cloud or cloud file is malformed; the message names the problem."""


def covariances_from_upper(upper: np.ndarray) -> np.ndarray:
    """(N, 6) upper triangles (xx xy xz yy yz zz) to (N, 3, 3) matrices."""
    upper = np.asarray(upper, dtype=np.float64)
    idx = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])
    return upper[:, idx].reshape(-1, 3, 3)


def covariances_to_upper(covs: np.ndarray) -> np.ndarray:
    """(N, 3, 3) symmetric matrices to (N, 6) upper triangles."""
    flat = np.asarray(covs).reshape(-1, 9)
    return flat[:, [0, 1, 2, 4, 5, 8]]


@dataclass
class Cloud:
    """
    Points with per-point covariances, a frame and a stamp.

    ``covariances`` may be None (a covariance model fills them before
    registration).  ``stamp`` is integer nanoseconds (ROS time) or None.
    ``attributes`` maps names to per-point arrays of length N.
    """

    points: np.ndarray
    covariances: Optional[np.ndarray] = None
    frame_id: str = ""
    stamp: Optional[int] = None
    covariance_kind: str = "absolute"
    attributes: Dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        """Validate shapes and values and store float64 arrays."""
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            if pts.size == 0:
                pts = pts.reshape(0, 3)
            else:
                raise CloudError(
                    f"points must have shape (N, 3), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            bad = int(np.argmin(np.isfinite(pts).all(axis=1)))
            raise CloudError(f"points has non-finite values (first in row "
                             f"{bad})")
        self.points = pts
        n = len(pts)
        if self.covariances is not None:
            cov = np.asarray(self.covariances, dtype=np.float64)
            if cov.shape != (n, 3, 3):
                raise CloudError(f"covariances must have shape ({n}, 3, 3), "
                                 f"got {cov.shape}")
            check_covariances(cov, "covariances", error=CloudError)
            # Stored exactly symmetric, so that the six-entry forms of files
            # and messages round-trip exactly.
            self.covariances = 0.5 * (cov + cov.transpose(0, 2, 1))
        if self.covariance_kind not in COVARIANCE_KINDS:
            raise CloudError(f"covariance_kind must be one of "
                             f"{COVARIANCE_KINDS}, got "
                             f"{self.covariance_kind!r}")
        if self.stamp is not None:
            self.stamp = int(self.stamp)
        attrs = {}
        for name, values in dict(self.attributes).items():
            values = np.asarray(values)
            if values.shape[:1] != (n,):
                raise CloudError(f"attribute {name!r} has {values.shape[:1]} "
                                 f"rows, the cloud {n} points")
            attrs[name] = values
        self.attributes = attrs

    @classmethod
    def trusted(cls, points: np.ndarray, covariances: Optional[np.ndarray],
                frame_id: str = "", stamp: Optional[int] = None,
                covariance_kind: str = "absolute",
                attributes: Optional[Dict[str, np.ndarray]] = None
                ) -> "Cloud":
        """
        Build a Cloud from arrays the caller has already checked.

        No validation and no copies: points must be float64 (N, 3) and
        finite, covariances float64 (N, 3, 3), symmetric and PSD (or None),
        attributes of length N.  For readers that validate on their own
        terms (pointcloud2.py) and for the operations below, whose results
        are valid by construction.
        """
        obj = cls.__new__(cls)
        obj.points = points
        obj.covariances = covariances
        obj.frame_id = frame_id
        obj.stamp = None if stamp is None else int(stamp)
        obj.covariance_kind = covariance_kind
        obj.attributes = dict(attributes or {})
        return obj

    def _derive(self, **changes) -> "Cloud":
        values = dict(points=self.points, covariances=self.covariances,
                      frame_id=self.frame_id, stamp=self.stamp,
                      covariance_kind=self.covariance_kind,
                      attributes=self.attributes)
        values.update(changes)
        return Cloud.trusted(**values)

    def __len__(self) -> int:
        """Return the number of points."""
        return len(self.points)

    def select(self, which) -> "Cloud":
        """Return the points picked by a boolean mask or an index array."""
        which = np.asarray(which)
        if which.dtype == bool and which.shape != (len(self),):
            raise CloudError(f"mask has shape {which.shape}, the cloud "
                             f"{len(self)} points")
        return self._derive(
            points=self.points[which],
            covariances=(None if self.covariances is None
                         else self.covariances[which]),
            attributes={k: v[which] for k, v in self.attributes.items()})

    def with_covariances(self, covariances,
                         kind: Optional[str] = None) -> "Cloud":
        """Return a copy with these covariances (and kind, if given)."""
        return Cloud(self.points, covariances, frame_id=self.frame_id,
                     stamp=self.stamp,
                     covariance_kind=kind or self.covariance_kind,
                     attributes=self.attributes)

    def transformed(self, estimate, frame_id: Optional[str] = None
                    ) -> "Cloud":
        """
        Map the cloud by a SimilarityEstimate: p -> s R p + t.

        Covariances propagate as ``s^2 R V R^T`` (exact for a similarity).
        The frame becomes ``frame_id`` when given (the target frame).
        """
        cov = None
        if self.covariances is not None:
            cov = estimate.apply_covariances(self.covariances)
        return self._derive(points=estimate.apply(self.points),
                            covariances=cov,
                            frame_id=self.frame_id if frame_id is None
                            else frame_id)

    def voxel_downsample(self, voxel_size: float, method: str = "nearest",
                         return_index: bool = False,
                         return_counts: bool = False):
        """
        Keep one point per cubic voxel of edge ``voxel_size``.

        ``"nearest"`` (default) keeps the measured point nearest to the
        voxel's centroid with its own covariance and attributes: the noise
        model stays exact.  ``"mean"`` keeps the centroid, with covariance
        ``sum V_i / n^2`` (the covariance of a mean of n independent
        measurements), averaged float attributes and the other attributes
        of the voxel's first point.  ``"first"`` keeps the first point
        inserted into each voxel (KISS-ICP's rule).  ``return_index`` adds,
        per kept voxel, the index of the point kept (for "mean": the first
        point); ``return_counts`` the number of points in each voxel.
        "nearest" and "first" keep the points in input order, "mean" in
        the order of the voxels' coordinates.
        """
        if not (np.isfinite(voxel_size) and voxel_size > 0):
            raise CloudError(f"voxel_size must be positive, got {voxel_size}")
        if method not in ("nearest", "mean", "first"):
            raise CloudError(f"method must be 'nearest', 'mean' or 'first', "
                             f"got {method!r}")
        n = len(self)
        if n == 0:
            empty = np.zeros(0, dtype=np.int64)
            return _with_extras(self, empty, empty, return_index,
                                return_counts)
        groups = _VoxelGroups(self.points, voxel_size)
        first, counts, m = groups.first, groups.counts, groups.m
        if method == "first":
            order = np.argsort(first)
            return _with_extras(self.select(first[order]), first[order],
                                counts[order], return_index, return_counts)
        centroid = groups.point_sums / counts[:, None]
        if method == "nearest":
            inverse = groups.inverse()
            d2 = np.sum((self.points - centroid[inverse]) ** 2, axis=1)
            order = np.lexsort((d2, inverse))
            head = np.ones(n, dtype=bool)
            head[1:] = inverse[order[1:]] != inverse[order[:-1]]
            nearest = order[head]           # one per voxel, voxel order
            keep = np.argsort(nearest)
            return _with_extras(self.select(nearest[keep]), nearest[keep],
                                counts[keep], return_index, return_counts)
        cov = None
        if self.covariances is not None:
            cov = groups.sum(self.covariances.reshape(n, 9))
            cov = (cov / (counts ** 2)[:, None]).reshape(m, 3, 3)
        attrs = {}
        for name, values in self.attributes.items():
            if np.issubdtype(values.dtype, np.floating):
                acc = groups.sum(values.reshape(n, -1).astype(np.float64))
                attrs[name] = (acc / counts[:, None]).reshape(
                    (m,) + values.shape[1:]).astype(values.dtype)
            else:
                attrs[name] = values[first]
        out = self._derive(points=centroid, covariances=cov,
                           attributes=attrs)
        return _with_extras(out, first, counts, return_index, return_counts)

    @staticmethod
    def concatenate(clouds: Sequence["Cloud"]) -> "Cloud":
        """
        Join clouds of one frame and covariance kind into one.

        Covariances are kept when every cloud has them; attributes that
        every cloud has are kept.  The stamp is the latest one.
        """
        clouds = list(clouds)
        if not clouds:
            raise CloudError("nothing to concatenate")
        frames = {c.frame_id for c in clouds}
        if len(frames) > 1:
            raise CloudError(f"cannot concatenate clouds in different frames "
                             f"{sorted(frames)}")
        kinds = {c.covariance_kind for c in clouds}
        if len(kinds) > 1:
            raise CloudError("cannot concatenate absolute and normalized "
                             "covariances")
        with_cov = [c.covariances is not None for c in clouds]
        if any(with_cov) and not all(with_cov):
            raise CloudError("cannot concatenate clouds with and without "
                             "covariances")
        names = set.intersection(*(set(c.attributes) for c in clouds))
        stamps = [c.stamp for c in clouds if c.stamp is not None]
        return Cloud(
            points=np.concatenate([c.points for c in clouds]),
            covariances=(np.concatenate([c.covariances for c in clouds])
                         if all(with_cov) else None),
            frame_id=clouds[0].frame_id,
            stamp=max(stamps) if stamps else None,
            covariance_kind=clouds[0].covariance_kind,
            attributes={k: np.concatenate([c.attributes[k] for c in clouds])
                        for k in sorted(names)})


def _with_extras(cloud, index, counts, return_index, return_counts):
    out = (cloud,)
    if return_index:
        out += (index,)
    if return_counts:
        out += (counts,)
    return out if len(out) > 1 else cloud


class _VoxelGroups:
    """
    Points grouped by voxel, in the lexicographic order of the voxels.

    ``group`` is each point's voxel, ``first`` each voxel's first point in
    input order, ``counts`` its size; ``sum(values)`` adds rows per voxel.
    The hash grid of clouds/kernels.py when kernels are enabled, else its
    numpy twins ``voxel_groups_numpy`` and ``group_sums_numpy`` (no
    per-point loop in either).
    """

    def __init__(self, points: np.ndarray, voxel_size: float):
        if kernels.enabled():
            self.group, self.first, self.counts, self.point_sums = \
                kernels.voxel_groups(points, voxel_size)
        else:
            self.group, self.first, self.counts, self.point_sums = \
                voxel_groups_numpy(points, voxel_size)
        self.m = len(self.first)
        self.n = len(points)

    def sum(self, values: np.ndarray) -> np.ndarray:
        """Return the per-voxel sums of the rows of (N, k) values."""
        if kernels.enabled():
            return kernels.group_sums(values, self.group, self.m)
        return group_sums_numpy(values, self.group, self.m)

    def inverse(self) -> np.ndarray:
        """Return each point's voxel number."""
        return self.group


def occupied_voxels(points: np.ndarray, voxel_size: float) -> int:
    """Return how many voxels of edge ``voxel_size`` the points occupy."""
    if not len(points):
        return 0
    if kernels.enabled():
        return kernels.voxel_count(points, voxel_size)
    return len(np.unique(_voxel_keys(points, voxel_size), axis=0))


def voxel_groups_numpy(points: np.ndarray, voxel_size: float):
    """
    Numpy twin of kernels.voxel_groups: (group, first, counts, sums).

    One stable sort of the packed voxel keys: voxels in the lexicographic
    order of their integer coordinates, each one's first point in input
    order (the stable sort keeps it first).
    """
    keys = _voxel_keys(points, voxel_size)
    n = len(points)
    head = np.empty(n, dtype=bool)
    head[0] = True
    if keys.ndim == 1:
        perm = np.argsort(keys, kind="stable")
        k = keys[perm]
        head[1:] = k[1:] != k[:-1]
    else:
        perm = np.lexsort(keys.T[::-1])
        k = keys[perm]
        head[1:] = np.any(k[1:] != k[:-1], axis=1)
    starts = np.flatnonzero(head)
    counts = np.diff(np.append(starts, n))
    group = np.empty(n, dtype=np.int64)
    group[perm] = np.repeat(np.arange(len(starts)), counts)
    return (group, perm[starts], counts,
            group_sums_numpy(points, group, len(starts)))


def inside_range_numpy(points: np.ndarray, min_range: float,
                       max_range: float) -> np.ndarray:
    """Numpy twin of kernels.inside_range."""
    r2 = np.einsum("ij,ij->i", points, points)
    return (r2 >= min_range ** 2) & (r2 <= max_range ** 2)


def inside_range(points: np.ndarray, min_range: float,
                 max_range: float) -> np.ndarray:
    """Return whether ``min_range <= |p| <= max_range`` per point."""
    if kernels.enabled():
        return kernels.inside_range(points, min_range, max_range)
    return inside_range_numpy(points, min_range, max_range)


def group_sums_numpy(values: np.ndarray, group: np.ndarray,
                     m: int) -> np.ndarray:
    """Numpy twin of kernels.group_sums: rows added per group (reduceat)."""
    values = np.asarray(values, dtype=np.float64).reshape(len(group), -1)
    perm = np.argsort(group, kind="stable")
    starts = np.searchsorted(group[perm], np.arange(m))
    return np.add.reduceat(values[perm], starts, axis=0)


def _voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """
    Integer voxel coordinates floor(p / v), packed into one int64 if possible.

    Packing 21 bits per axis makes the grouping a 1-D sort rather than a
    sort of rows; clouds wider than 2^21 voxels keep (N, 3) rows.  The
    reductions run per column, not as min(axis=0) over (N, 3).
    """
    keys = np.floor(points * (1.0 / voxel_size)).astype(np.int64)
    cols = [keys[:, j] for j in range(3)]
    lo = [c.min() for c in cols]
    if all(c.max() - m < 2 ** 21 for c, m in zip(cols, lo)):
        return (((cols[0] - lo[0]) << 42) | ((cols[1] - lo[1]) << 21)
                | (cols[2] - lo[2]))
    return keys
