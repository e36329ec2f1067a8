"""
Cloud files: PLY, PCD, CSV, NPZ, KITTI .bin (read only).

The formats themselves are in clouds/file_formats.py (each checks a file
against its header before it reads).  Here the columns become a Cloud:
PLY and PCD carry the covariances as the per-point properties ``cov_xx
cov_xy cov_xz cov_yy cov_yz cov_zz`` (the names of the PointCloud2
fields), CSV and NPZ as the columns ``cxx cxy cxz cyy cyz czz`` beside
``x y z``; any other column is an attribute.

Rows with a NaN or infinite coordinate or covariance entry are dropped and
counted, as ``from_pointcloud2`` does (``return_dropped=True`` returns the
count); ``read_cloud_pair`` reads the two clouds of a registration and,
for index correspondences (row i of one file pairs with row i of the
other), drops a pair whole, and refuses a file of no points.  An empty,
truncated or corrupt file, a directory, columns of different lengths, or
a file whose every point is non-finite is a ``CloudFileError`` naming the
file and the problem.
"""

import os
import zipfile
from typing import Dict, Tuple

import numpy as np

from lie_registration.clouds.cloud import (Cloud, CloudError, COV_FIELDS,
                                           covariances_from_upper,
                                           covariances_to_upper)
from lie_registration.clouds.file_formats import (EXTENSIONS, FormatError,
                                                  read_columns,
                                                  write_columns, WRITABLE)

CSV_COLUMNS = ("x", "y", "z", "cxx", "cxy", "cxz", "cyy", "cyz", "czz")


class CloudFileError(CloudError):
    """A cloud file cannot be read or written as asked."""


def extension(path, writing: bool = False) -> str:
    """Return a cloud file's type (ply, pcd, csv, npz, bin) or raise."""
    ext = os.path.splitext(str(path))[1].lower().lstrip(".")
    known = WRITABLE if writing else EXTENSIONS
    if ext not in known:
        raise CloudFileError(
            f"{path}: unknown cloud file type {ext!r} (expected "
            + ", ".join("." + e for e in known[:-1]) + f" or .{known[-1]}"
            + (", KITTI .bin is read only" if writing and ext == "bin"
               else "") + ")")
    return ext


def read_cloud(path, covariance_kind: str = "absolute",
               frame_id: str = "", return_dropped: bool = False):
    """
    Read a cloud from PLY, PCD, CSV, NPZ or KITTI .bin.

    Covariances are read when the file has all six of them (cov_xx ... in
    PLY/PCD, cxx ... in CSV/NPZ); a file with only some of them is an
    error, as is one without x, y, z.  Rows with a NaN or infinite value
    are dropped; with ``return_dropped`` returns ``(cloud, count)``.
    """
    pts, upper, attrs = _read_rows(str(path))
    finite = _finite(pts, upper)
    cloud = _cloud(str(path), pts, upper, attrs, finite, covariance_kind,
                   frame_id)
    dropped = int(len(finite) - np.count_nonzero(finite))
    return (cloud, dropped) if return_dropped else cloud


def read_cloud_pair(source, target, *, paired: bool = False,
                    covariance_kind: str = "absolute"
                    ) -> Tuple[Cloud, Cloud, Dict[str, int]]:
    """
    Return (source, target, dropped): the two clouds of a registration.

    ``dropped`` counts the rows with a NaN/Inf value: ``{"source": n,
    "target": m}``.  With ``paired`` (index correspondences) the files
    must have as many rows, a row bad in either file is dropped from both
    (its pair is gone, the others stay paired), and ``dropped`` is
    ``{"pairs": n}``.  A file of no points is refused: nothing to register.
    """
    rows = [_read_rows(str(p)) for p in (source, target)]
    for path, (pts, _, _) in zip((source, target), rows):
        if not len(pts):
            raise CloudFileError(f"{path}: holds no points; a registration "
                                 f"needs at least 3")
    masks = [_finite(pts, upper) for pts, upper, _ in rows]
    if paired:
        if len(masks[0]) != len(masks[1]):
            raise CloudFileError(
                f"index correspondences pair row i of {source} with row i "
                f"of {target}, but they have {len(masks[0])} and "
                f"{len(masks[1])} rows")
        both = masks[0] & masks[1]
        masks = [both, both]
        dropped = {"pairs": int(len(both) - np.count_nonzero(both))}
    else:
        dropped = {name: int(len(m) - np.count_nonzero(m))
                   for name, m in zip(("source", "target"), masks)}
    clouds = [_cloud(str(p), *r, m, covariance_kind, "")
              for p, r, m in zip((source, target), rows, masks)]
    return clouds[0], clouds[1], dropped


def write_cloud(cloud: Cloud, path) -> None:
    """Write a cloud (binary PLY/PCD, or CSV/NPZ)."""
    if isinstance(cloud, (str, os.PathLike)) and isinstance(path, Cloud):
        raise CloudFileError("write_cloud(cloud, path): the arguments are "
                             "swapped (got a path first and a Cloud second)")
    if not isinstance(cloud, Cloud):
        raise CloudFileError(f"write_cloud(cloud, path): cloud must be a "
                             f"Cloud, got {type(cloud).__name__}")
    path = str(path)
    ext = extension(path, writing=True)
    cols = {"x": cloud.points[:, 0], "y": cloud.points[:, 1],
            "z": cloud.points[:, 2]}
    if cloud.covariances is not None:
        upper = covariances_to_upper(cloud.covariances)
        names = COV_FIELDS if ext in ("ply", "pcd") else CSV_COLUMNS[3:]
        cols.update({n: upper[:, k] for k, n in enumerate(names)})
    cols.update({k: np.asarray(v) for k, v in cloud.attributes.items()
                 if k not in cols})
    try:
        write_columns(cols, path, ext)
    except FormatError as err:
        raise CloudFileError(f"{path}: {err}") from None


def _read_rows(path: str):
    """Return (points, upper covariances or None, attributes), all rows."""
    ext = extension(path)
    if os.path.isdir(path):
        raise CloudFileError(f"{path}: is a directory, not a cloud file")
    if not os.path.isfile(path):
        raise CloudFileError(f"{path}: no such file")
    if os.path.getsize(path) == 0:
        raise CloudFileError(f"{path}: empty file")
    try:
        cols = read_columns(path, ext)
    except FormatError as err:
        raise CloudFileError(f"{path}: {err}") from None
    except (OSError, ValueError, KeyError, EOFError,
            zipfile.BadZipFile) as err:
        raise CloudFileError(f"{path}: cannot read (truncated or not a "
                             f"{ext.upper()} file?): {err}") from None
    cov_names = COV_FIELDS if ext in ("ply", "pcd") else CSV_COLUMNS[3:]
    for name in ("x", "y", "z") + tuple(cov_names):
        if name in cols and not np.issubdtype(np.asarray(cols[name]).dtype,
                                              np.number):
            raise CloudFileError(f"{path}: column {name} is not numeric "
                                 f"({np.asarray(cols[name]).dtype})")
    missing = [c for c in "xyz" if c not in cols]
    if missing:
        raise CloudFileError(
            f"{path}: missing columns {missing}; expected x y z and "
            f"optionally {' '.join(cov_names)}")
    lengths = {k: np.shape(v)[:1] for k, v in cols.items()}
    if len(set(lengths.values())) > 1:
        shown = ", ".join(f"{k} {n[0] if n else 'a scalar'}"
                          for k, n in lengths.items())
        raise CloudFileError(f"{path}: its columns have different lengths "
                             f"({shown})")
    pts = np.column_stack([np.asarray(cols[c], dtype=np.float64)
                           for c in "xyz"]).reshape(-1, 3)
    present = [c for c in cov_names if c in cols]
    if present and len(present) < 6:
        lacking = [c for c in cov_names if c not in cols]
        raise CloudFileError(f"{path}: covariance columns incomplete, "
                             f"missing {lacking}")
    upper = None
    if present:
        upper = np.column_stack([np.asarray(cols[c], dtype=np.float64)
                                 for c in cov_names])
    attrs = {k: v for k, v in cols.items()
             if k not in ("x", "y", "z") + tuple(cov_names)}
    return pts, upper, attrs


def _finite(pts: np.ndarray, upper) -> np.ndarray:
    finite = np.isfinite(pts).all(axis=1)
    if upper is not None:
        finite &= np.isfinite(upper).all(axis=1)
    return finite


def _cloud(path, pts, upper, attrs, finite, covariance_kind, frame_id):
    """Return the Cloud of the rows ``finite`` keeps."""
    if len(finite) and not finite.any():
        raise CloudFileError(f"{path}: every one of its {len(finite)} points "
                             f"has a NaN or infinite coordinate or "
                             f"covariance")
    if not finite.all():
        pts = pts[finite]
        upper = None if upper is None else upper[finite]
        attrs = {k: np.asarray(v)[finite] for k, v in attrs.items()}
    cov = None if upper is None else covariances_from_upper(upper)
    try:
        return Cloud(pts, cov, frame_id=frame_id,
                     covariance_kind=covariance_kind, attributes=attrs)
    except CloudError as err:
        raise CloudFileError(f"{path}: {err}") from None
