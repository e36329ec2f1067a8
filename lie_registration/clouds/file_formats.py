"""
Cloud file formats as columns: each reader checks the file against its header.

``read_columns(path, ext)`` returns ``{name: array}`` (x, y, z, covariance
columns and any other per-point property) and ``write_columns`` writes
them; clouds/files.py turns columns into a Cloud and back.  No body parser
is written here: each format goes through a library that reads it, and
each reader first checks that the file can hold what its header promises,
so a truncated file or a header claiming 208 million points in 24 KB is
refused in milliseconds instead of read as garbage or allocated.

* PLY: ``plyfile`` (read and write).  It checks a binary body's size
  against the header's element counts and property sizes before it
  memory-maps the body, and an ASCII body line by line (a short body, a
  short or long line is an error, not uninitialised values).  A header
  claim larger than memory is caught as such.  Chosen over Open3D, which
  reads a truncated PLY as complete (zeros or uninitialised values) and
  only prints "Read PLY failed": plyfile raises, maps binary bodies
  instead of parsing them and needs no Open3D import; its ASCII reader is
  a Python loop, slower than Open3D's, and ASCII PLY is the interchange
  form of small clouds.
* PCD: Open3D, after a check of the header (FIELDS, SIZE, COUNT, POINTS,
  DATA) against the body: its bytes (binary), the sizes of the compressed
  block (binary_compressed), or its lines and their fields (ascii);
  Open3D's messages are silenced and its result checked instead.
* NPZ: numpy, after checking every array's header (shape, dtype) against
  the size of its member of the archive.
* KITTI ``.bin`` (read only): float32 x y z intensity records; the size
  must be a whole number of them.
* CSV: numpy's text loader (a header line names the columns).
"""

import csv
import os
import struct
import warnings
import zipfile
from typing import Dict

import numpy as np

from lie_registration.errors import LieRegistrationError

Columns = Dict[str, np.ndarray]
EXTENSIONS = ("ply", "pcd", "csv", "npz", "bin")
WRITABLE = ("ply", "pcd", "csv", "npz")
KITTI_RECORD = 16                 # float32 x, y, z, intensity
PLY_TYPES = {np.dtype(t) for t in ("i1", "u1", "i2", "u2", "i4", "u4", "f4",
                                   "f8")}
PCD_HEADER_BYTES = 65536


class FormatError(LieRegistrationError, ValueError):
    """A file does not hold what its format or header says (one line)."""


def read_columns(path: str, ext: str) -> Columns:
    """Return the columns of a cloud file (``ext``: one of EXTENSIONS)."""
    return {"ply": _read_ply, "pcd": _read_pcd, "csv": _read_csv,
            "npz": _read_npz, "bin": _read_kitti}[ext](path)


def write_columns(cols: Columns, path: str, ext: str) -> None:
    """Write columns (x, y, z first) as a binary PLY/PCD, CSV or NPZ file."""
    if ext == "ply":
        _write_ply(cols, path)
    elif ext == "pcd":
        _write_pcd(cols, path)
    elif ext == "csv":
        flat = {k: v for k, v in cols.items() if v.ndim == 1}
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(list(flat))
            rows = np.column_stack([np.asarray(v, dtype=np.float64)
                                    for v in flat.values()])
            writer.writerows((repr(float(x)) for x in row) for row in rows)
    else:
        np.savez(path, **cols)


# -- PLY -------------------------------------------------------------------

def _read_ply(path: str) -> Columns:
    import plyfile

    try:
        ply = plyfile.PlyData.read(path, mmap="c")
    except (plyfile.PlyParseError, ValueError, OverflowError) as err:
        # OverflowError: a negative element count reaches the memory map.
        raise FormatError(f"not a complete PLY file: {err}") from None
    except MemoryError:
        raise FormatError("its header claims more data than memory holds "
                          "(a corrupt header?)") from None
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise FormatError(f"no 'vertex' element (elements: "
                          f"{', '.join(names) or 'none'})")
    data = ply["vertex"].data
    cols = {}
    for name in data.dtype.names:
        column = data[name]
        if column.dtype == object:           # a list property
            continue
        if name.startswith("scalar_") and name[7:] not in data.dtype.names:
            name = name[7:]                  # CloudCompare's scalar fields
        cols[name] = np.array(column)        # a copy: the map goes away
    return cols


def _write_ply(cols: Columns, path: str) -> None:
    import plyfile

    fields, arrays = [], []
    for name, values in cols.items():
        values = np.asarray(values)
        parts = [values] if values.ndim == 1 else list(values.T)
        suffixes = [""] if values.ndim == 1 else [f"_{k}" for k in
                                                  range(len(parts))]
        for part, suffix in zip(parts, suffixes):
            kind = part.dtype if part.dtype in PLY_TYPES else np.float64
            fields.append((name + suffix, kind.newbyteorder("<")))
            arrays.append(part)
    vertex = np.empty(len(arrays[0]), dtype=fields)
    for (name, _), part in zip(fields, arrays):
        vertex[name] = part
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")],
                    byte_order="<").write(path)


# -- PCD -------------------------------------------------------------------

def _pcd_header(path: str):
    """Return (header {KEY: values}, body offset); FormatError if none."""
    with open(path, "rb") as f:
        head = f.read(PCD_HEADER_BYTES)
    header, offset = {}, 0
    for raw in head.splitlines(keepends=True):
        offset += len(raw)
        line = raw.decode("ascii", errors="replace").strip()
        if not line or line.startswith("#"):
            continue
        key, _, rest = line.partition(" ")
        header[key.upper()] = rest.split()
        if key.upper() == "DATA":
            return header, offset
    raise FormatError("not a PCD file (no DATA line in its header)")


def _check_pcd(path: str) -> int:
    """Check a PCD body against its header; return the number of points."""
    header, offset = _pcd_header(path)
    try:
        fields = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
        points = int(header["POINTS"][0])
        kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as err:
        raise FormatError(f"not a PCD header (FIELDS, SIZE, COUNT, POINTS, "
                          f"DATA): {err}") from None
    if not len(fields) == len(sizes) == len(counts) or points < 0:
        raise FormatError(f"inconsistent PCD header: {len(fields)} FIELDS, "
                          f"{len(sizes)} SIZE, {len(counts)} COUNT, POINTS "
                          f"{points}")
    record = sum(s * c for s, c in zip(sizes, counts))
    body = os.path.getsize(path) - offset
    if kind == "binary" and body < points * record:
        raise FormatError(f"truncated: its header promises {points} points "
                          f"of {record} bytes, the file holds {body} bytes")
    if kind == "binary_compressed":
        with open(path, "rb") as f:
            f.seek(offset)
            sizes8 = f.read(8)
        if len(sizes8) < 8:
            raise FormatError("truncated: no compressed block")
        packed, unpacked = struct.unpack("<II", sizes8)
        if unpacked != points * record or packed > body - 8:
            raise FormatError(f"truncated or corrupt: its header promises "
                              f"{points} points ({points * record} bytes), "
                              f"the compressed block {unpacked} bytes from "
                              f"{packed}, the file holds {body - 8}")
    if kind == "ascii":
        with open(path, "rb") as f:
            f.seek(offset)
            lines = [ln for ln in f.read().splitlines() if ln.strip()]
        width = sum(counts)
        if len(lines) < points:
            raise FormatError(f"truncated: its header promises {points} "
                              f"points, the file has {len(lines)} lines")
        short = [k for k, ln in enumerate(lines[:points])
                 if len(ln.split()) != width]
        if short:
            raise FormatError(f"point {short[0]} has "
                              f"{len(lines[short[0]].split())} values, the "
                              f"header's FIELDS and COUNT say {width}")
    elif kind not in ("binary", "binary_compressed"):
        raise FormatError(f"unknown PCD DATA kind {kind!r}")
    return points


def _read_pcd(path: str) -> Columns:
    import open3d as o3d

    points = _check_pcd(path)
    with o3d.utility.VerbosityContextManager(
            o3d.utility.VerbosityLevel.Error):
        pcd = o3d.t.io.read_point_cloud(path)
    n = len(pcd.point.positions) if "positions" in pcd.point else 0
    if n != points:
        raise FormatError(f"Open3D read {n} points, the header promises "
                          f"{points} (corrupt?)")
    if n == 0:
        return {c: np.zeros(0) for c in "xyz"}
    pts = pcd.point.positions.numpy().astype(np.float64)
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    for name in pcd.point:
        if name != "positions":
            values = pcd.point[name].numpy()
            cols[name] = values[:, 0] if values.ndim == 2 and \
                values.shape[1] == 1 else values
    return cols


def _write_pcd(cols: Columns, path: str) -> None:
    import open3d as o3d

    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(np.ascontiguousarray(
        np.column_stack([cols["x"], cols["y"], cols["z"]])))
    for name, values in cols.items():
        if name in ("x", "y", "z"):
            continue
        arr = np.asarray(values)
        pcd.point[name] = o3d.core.Tensor(np.ascontiguousarray(
            arr.reshape(-1, 1) if arr.ndim == 1 else arr))
    if not o3d.t.io.write_point_cloud(path, pcd, write_ascii=False):
        raise FormatError("Open3D could not write the file")


# -- NPZ, KITTI .bin, CSV ----------------------------------------------------

def _read_npz(path: str) -> Columns:
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            with archive.open(info) as member:
                version = np.lib.format.read_magic(member)
                read = (np.lib.format.read_array_header_1_0 if version ==
                        (1, 0) else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read(member)
            claimed = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
            if claimed > info.file_size:
                raise FormatError(
                    f"member {info.filename} claims an array of shape "
                    f"{shape} ({claimed} bytes) in {info.file_size} bytes")
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _read_kitti(path: str) -> Columns:
    size = os.path.getsize(path)
    if size % KITTI_RECORD:
        raise FormatError(f"{size} bytes is not a whole number of KITTI "
                          f"records (float32 x y z intensity, 16 bytes)")
    data = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    return {"x": data[:, 0].astype(np.float64),
            "y": data[:, 1].astype(np.float64),
            "z": data[:, 2].astype(np.float64), "intensity": data[:, 3]}


def _read_csv(path: str) -> Columns:
    with open(path, newline="", encoding="utf-8") as f:
        header = next(csv.reader(f), None)
    if not header:
        raise FormatError("empty CSV file (expected a header x y z ...)")
    header = [h.strip() for h in header]
    with warnings.catch_warnings():         # "input contained no data"
        warnings.simplefilter("ignore", UserWarning)
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2,
                          dtype=np.float64, encoding="utf-8")
    if data.size == 0:
        data = np.zeros((0, len(header)))
    if data.shape[1] != len(header):
        raise FormatError(f"{data.shape[1]} values per row but "
                          f"{len(header)} columns in the header")
    return {name: data[:, k] for k, name in enumerate(header)}
