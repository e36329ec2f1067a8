"""
Cloud files: PLY and PCD through Open3D, CSV and NPZ; KITTI .bin read.

PLY and PCD use Open3D's tensor API, with the covariances as the per-point
properties ``cov_xx cov_xy cov_xz cov_yy cov_yz cov_zz`` (the names of the
PointCloud2 fields); CSV and NPZ have the columns
``x y z cxx cxy cxz cyy cyz czz``.  No hand-written parser.

Rows with a NaN or infinite coordinate or covariance entry are dropped and
counted, as ``from_pointcloud2`` does (``return_dropped=True`` returns the
count); an empty, truncated or corrupt file is a ``CloudFileError``.
"""

import csv
import os
import zipfile
from typing import Dict

import numpy as np

from lie_registration.clouds.cloud import (Cloud, CloudError, COV_FIELDS,
                                           covariances_from_upper,
                                           covariances_to_upper)

CSV_COLUMNS = ("x", "y", "z", "cxx", "cxy", "cxz", "cyy", "cyz", "czz")


class CloudFileError(CloudError):
    """A cloud file cannot be read or written as asked."""


def _extension(path: str) -> str:
    ext = os.path.splitext(str(path))[1].lower().lstrip(".")
    if ext not in ("ply", "pcd", "csv", "npz"):
        raise CloudFileError(f"{path}: unknown cloud file type {ext!r} "
                             "(expected .ply, .pcd, .csv or .npz)")
    return ext


def read_cloud(path, covariance_kind: str = "absolute",
               frame_id: str = "", return_dropped: bool = False):
    """
    Read a cloud from PLY, PCD, CSV or NPZ.

    Covariances are read when the file has all six of them (cov_xx ... in
    PLY/PCD, cxx ... in CSV/NPZ); a file with only some of them is an
    error, as is a CSV/NPZ without x, y, z.  Rows with a NaN or infinite
    value are dropped; with ``return_dropped`` returns ``(cloud, count)``.
    """
    path = str(path)
    ext = _extension(path)
    if not os.path.isfile(path):
        raise CloudFileError(f"{path}: no such file")
    if os.path.getsize(path) == 0:
        raise CloudFileError(f"{path}: empty file")
    try:
        if ext in ("ply", "pcd"):
            pts, upper, attrs = _read_open3d(path)
        elif ext == "csv":
            pts, upper, attrs = _columns_to_cloud(path, _read_csv(path))
        else:
            with np.load(path, allow_pickle=False) as data:
                cols = {k: data[k] for k in data.files}
            pts, upper, attrs = _columns_to_cloud(path, cols)
    except CloudFileError:
        raise
    except (OSError, ValueError, KeyError, EOFError,
            zipfile.BadZipFile) as err:
        raise CloudFileError(f"{path}: cannot read (truncated or not a "
                             f"{ext.upper()} file?): {err}") from None
    finite = np.isfinite(pts).all(axis=1)
    if upper is not None:
        finite &= np.isfinite(upper).all(axis=1)
    dropped = int(len(finite) - np.count_nonzero(finite))
    if dropped:
        pts = pts[finite]
        upper = None if upper is None else upper[finite]
        attrs = {k: np.asarray(v)[finite] for k, v in attrs.items()}
    cov = None if upper is None else covariances_from_upper(upper)
    try:
        cloud = Cloud(pts, cov, frame_id=frame_id,
                      covariance_kind=covariance_kind, attributes=attrs)
    except CloudError as err:
        raise CloudFileError(f"{path}: {err}") from None
    return (cloud, dropped) if return_dropped else cloud


def read_kitti_bin(path, frame_id: str = "") -> Cloud:
    """
    Read a KITTI Velodyne scan: float32 x y z intensity a point (.bin).

    The format is a bare array (no header), as KITTI's devkit writes it;
    intensity becomes the attribute ``intensity``.  Rows with a NaN or
    infinite value are dropped.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise CloudFileError(f"{path}: no such file")
    raw = np.fromfile(path, dtype="<f4")
    if raw.size % 4:
        raise CloudFileError(f"{path}: {raw.size * 4} bytes is not a whole "
                             f"number of 16-byte KITTI points")
    rows = raw.reshape(-1, 4).astype(np.float64)
    rows = rows[np.isfinite(rows).all(axis=1)]
    return Cloud(rows[:, :3], frame_id=frame_id,
                 attributes={"intensity": rows[:, 3]})


def write_cloud(cloud: Cloud, path) -> None:
    """Write a cloud (binary PLY/PCD through Open3D, or CSV/NPZ)."""
    if isinstance(cloud, (str, os.PathLike)) and isinstance(path, Cloud):
        raise CloudFileError("write_cloud(cloud, path): the arguments are "
                             "swapped (got a path first and a Cloud second)")
    if not isinstance(cloud, Cloud):
        raise CloudFileError(f"write_cloud(cloud, path): cloud must be a "
                             f"Cloud, got {type(cloud).__name__}")
    path = str(path)
    ext = _extension(path)
    cols = {"x": cloud.points[:, 0], "y": cloud.points[:, 1],
            "z": cloud.points[:, 2]}
    if cloud.covariances is not None:
        upper = covariances_to_upper(cloud.covariances)
        names = COV_FIELDS if ext in ("ply", "pcd") else CSV_COLUMNS[3:]
        cols.update({n: upper[:, k] for k, n in enumerate(names)})
    if ext in ("ply", "pcd"):
        _write_open3d(cloud, cols, path)
    elif ext == "csv":
        extra = {k: v for k, v in cloud.attributes.items() if v.ndim == 1}
        cols.update(extra)
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(list(cols))
            rows = np.column_stack([np.asarray(v, dtype=np.float64)
                                    for v in cols.values()]) if cols else []
            writer.writerows((repr(float(x)) for x in row) for row in rows)
    else:
        cols.update(cloud.attributes)
        np.savez(path, **cols)


def _read_csv(path: str) -> Dict[str, np.ndarray]:
    with open(path, newline="") as f:
        header = next(csv.reader(f), None)
    if not header:
        raise CloudFileError(f"{path}: empty CSV file (expected a header "
                             f"{' '.join(CSV_COLUMNS)})")
    header = [h.strip() for h in header]
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2,
                      dtype=np.float64)
    if data.size == 0:
        data = np.zeros((0, len(header)))
    if data.shape[1] != len(header):
        raise CloudFileError(f"{path}: {data.shape[1]} values per row but "
                             f"{len(header)} columns in the header")
    return {name: data[:, k] for k, name in enumerate(header)}


def _columns_to_cloud(path: str, cols: Dict[str, np.ndarray]):
    missing = [c for c in CSV_COLUMNS[:3] if c not in cols]
    if missing:
        raise CloudFileError(
            f"{path}: missing columns {missing}; expected "
            f"{' '.join(CSV_COLUMNS)} (covariance columns optional)")
    pts = np.column_stack([cols[c] for c in CSV_COLUMNS[:3]])
    present = [c for c in CSV_COLUMNS[3:] if c in cols]
    upper = None
    if present and len(present) < 6:
        lacking = [c for c in CSV_COLUMNS[3:] if c not in cols]
        raise CloudFileError(f"{path}: covariance columns incomplete, "
                             f"missing {lacking}")
    if present:
        upper = np.column_stack([cols[c] for c in CSV_COLUMNS[3:]])
    attrs = {k: v for k, v in cols.items() if k not in CSV_COLUMNS}
    return pts, upper, attrs


def _read_open3d(path: str):
    import open3d as o3d

    pcd = o3d.t.io.read_point_cloud(path)
    if "positions" not in pcd.point or len(pcd.point.positions) == 0:
        if _declares_no_points(path):
            return np.zeros((0, 3)), None, {}
        raise CloudFileError(f"{path}: Open3D read no points (not a valid "
                             "PLY/PCD file, or truncated)")
    pts = pcd.point.positions.numpy().astype(np.float64)
    names = [k for k in pcd.point if k != "positions"]
    present = [k for k in COV_FIELDS if k in names]
    if present and len(present) < 6:
        lacking = [k for k in COV_FIELDS if k not in names]
        raise CloudFileError(f"{path}: covariance properties incomplete, "
                             f"missing {lacking}")
    upper = None
    if present:
        upper = np.column_stack([pcd.point[k].numpy().reshape(-1)
                                 for k in COV_FIELDS]).astype(np.float64)
    attrs = {}
    for k in names:
        if k in COV_FIELDS:
            continue
        values = pcd.point[k].numpy()
        if values.ndim == 2 and values.shape[1] == 1:
            values = values[:, 0]
        # Open3D names PLY scalar properties "scalar_<name>" on reading.
        attrs[k[len("scalar_"):] if k.startswith("scalar_") else k] = values
    return pts, upper, attrs


def _declares_no_points(path: str) -> bool:
    """Whether a PLY/PCD header states zero points (a valid empty file)."""
    with open(path, "rb") as f:
        head = f.read(4096).decode("ascii", errors="replace")
    return ("element vertex 0\n" in head or "element vertex 0\r" in head
            or "\nPOINTS 0" in head)


def _write_open3d(cloud: Cloud, cols: Dict[str, np.ndarray],
                  path: str) -> None:
    import open3d as o3d

    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(
        np.ascontiguousarray(cloud.points))
    for name in COV_FIELDS:
        if name in cols:
            pcd.point[name] = o3d.core.Tensor(
                np.ascontiguousarray(cols[name].reshape(-1, 1)))
    for name, values in cloud.attributes.items():
        arr = np.asarray(values)
        if arr.ndim == 1:
            arr = arr.reshape(-1, 1)
        pcd.point[name] = o3d.core.Tensor(np.ascontiguousarray(arr))
    if not o3d.t.io.write_point_cloud(path, pcd, write_ascii=False):
        raise CloudFileError(f"{path}: Open3D could not write the file")
