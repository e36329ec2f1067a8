"""
A simulated drive on disk: a directory of clouds and its truth as TUM.

``write_drive(drive, directory, fmt)`` writes every frame as
``000000.ply`` ... (binary PLY with the covariances and the per-point
fields ``time``, ``ring``, ``intensity``, ``label``; clouds/files.py) or
``000000.bin`` (KITTI Velodyne: float32 x y z intensity, no time field),
the truth ``poses.tum`` (evo's TUM format: ``stamp tx ty tz qx qy qz qw``,
world_from_sensor at each frame's stamp, stamp in seconds) and
``times.txt`` (the stamps in ns, one a line, in frame order).  The
directory appears only when complete; an existing one is replaced only
with ``overwrite``.  The bag writer is rosmsg/drive_bag.py.
"""

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from lie_registration.clouds.files import CloudFileError, write_cloud
from lie_registration.estimation import so3

FORMATS = ("ply", "bin")


def tum_lines(stamps_ns, poses) -> list:
    """Return TUM rows ``stamp tx ty tz qx qy qz qw`` (stamp in s)."""
    rows = []
    for stamp, m in zip(np.asarray(stamps_ns), np.asarray(poses)):
        q = so3.to_quaternion(m[:3, :3])
        sec, ns = divmod(int(stamp), 10 ** 9)
        values = " ".join(f"{v:.9f}" for v in (*m[:3, 3], *q))
        rows.append(f"{sec}.{ns:09d} {values}\n")
    return rows


def write_tum(path, stamps_ns, poses, overwrite: bool = False) -> None:
    """Write poses (n, 4, 4) at stamps (ns) as a TUM trajectory file."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise CloudFileError(f"{path}: exists already (overwrite=True "
                             f"replaces it)")
    part = path.with_name(path.name + ".part")
    with open(part, "w") as f:
        f.writelines(tum_lines(stamps_ns, poses))
    os.replace(part, path)


def read_tum(path):
    """Return (stamps_ns (n,), poses (n, 4, 4)) of a TUM file."""
    rows = np.loadtxt(path, ndmin=2)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for m, row in zip(poses, rows):
        m[:3, :3] = so3.from_quaternion(row[4:8])
        m[:3, 3] = row[1:4]
    return np.round(rows[:, 0] * 1e9).astype(np.int64), poses


def write_kitti_bin(cloud, path) -> None:
    """Write a cloud as KITTI Velodyne .bin: float32 x y z intensity."""
    table = np.zeros((len(cloud), 4), np.float32)
    table[:, :3] = cloud.points
    table[:, 3] = cloud.attributes.get("intensity", 0.0)
    table.tofile(path)


def write_drive(drive, directory, fmt: str = "ply",
                overwrite: bool = False) -> Path:
    """
    Write every frame of ``drive`` and its truth to a new directory.

    Returns the directory.  Frames are cast one at a time (memory stays at
    one frame).  Raises CloudFileError for an unknown format, an existing
    directory without ``overwrite`` or a missing parent.
    """
    if fmt not in FORMATS:
        raise CloudFileError(f"fmt must be one of {FORMATS}, got {fmt!r}")
    out = Path(directory)
    if not out.parent.is_dir():
        raise CloudFileError(f"{out}: parent directory {out.parent} does "
                             f"not exist")
    if out.exists() and not overwrite:
        raise CloudFileError(f"{out}: exists already (overwrite=True "
                             f"replaces it)")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial",
                                dir=out.parent))
    try:
        for frame in drive:
            name = tmp / f"{frame.index:06d}.{fmt}"
            if fmt == "ply":
                write_cloud(frame.cloud, name)
            else:
                write_kitti_bin(frame.cloud, name)
        write_tum(tmp / "poses.tum", drive.stamps_ns(), drive.poses())
        (tmp / "times.txt").write_text(
            "".join(f"{s}\n" for s in drive.stamps_ns()))
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old",
                                        dir=out.parent))
            os.rename(out, old / out.name)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
