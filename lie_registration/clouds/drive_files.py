"""
A simulated drive on disk: a directory of clouds and its truth as TUM.

``write_drive(drive, directory, fmt)`` writes every frame as
``000000.ply`` ... (binary PLY with the covariances and the per-point
fields ``time``, ``ring``, ``intensity``, ``label``; clouds/files.py) or
``000000.bin`` (KITTI Velodyne: float32 x y z intensity, no time field),
the truth ``poses.tum`` (evo's TUM format: ``stamp tx ty tz qx qy qz qw``,
world_from_sensor at each frame's stamp, stamp in seconds) and
``times.txt`` (the stamps in ns, one a line, in frame order).  Both
follow the output rule of clouds/outputs.py: the directory (or file)
appears only when complete, and an existing one is replaced only with
``overwrite`` and, for the directory, only if it holds nothing but what
write_drive writes (``is_drive_directory``).  The bag writer is
rosmsg/drive_bag.py.
"""

import re
from pathlib import Path

import numpy as np

from lie_registration.clouds.files import CloudFileError, write_cloud
from lie_registration.clouds.outputs import OutputError, Outputs
from lie_registration.estimation import so3

FORMATS = ("ply", "bin")
_DRIVE_FILE = re.compile(r"(\d{6}\.(ply|bin)|poses\.tum|times\.txt)")


def tum_lines(stamps_ns, poses) -> list:
    """Return TUM rows ``stamp tx ty tz qx qy qz qw`` (stamp in s)."""
    rows = []
    for stamp, m in zip(np.asarray(stamps_ns), np.asarray(poses)):
        q = so3.to_quaternion(m[:3, :3])
        sec, ns = divmod(int(stamp), 10 ** 9)
        values = " ".join(f"{v:.9f}" for v in (*m[:3, 3], *q))
        rows.append(f"{sec}.{ns:09d} {values}\n")
    return rows


def write_tum(path, stamps_ns, poses, overwrite: bool = False,
              outputs: Outputs = None) -> None:
    """
    Write poses (n, 4, 4) at stamps (ns) as a TUM trajectory file.

    With ``outputs`` (an Outputs that claimed ``path``) the file is
    committed with that run's other outputs.
    """
    try:
        own = outputs is None
        if own:
            outputs = Outputs(overwrite=overwrite)
            outputs.claim(path, "truth file")
        outputs.write_text(path, "".join(tum_lines(stamps_ns, poses)))
        if own:
            outputs.commit()
    except OutputError as err:
        raise CloudFileError(str(err)) from None


def is_drive_directory(path) -> bool:
    """Whether ``path`` holds only what write_drive writes."""
    return all(p.is_file() and _DRIVE_FILE.fullmatch(p.name)
               for p in Path(path).iterdir())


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
    one frame).  Raises CloudFileError for an unknown format, a missing
    parent, an existing directory without ``overwrite``, or one that holds
    anything write_drive does not write.
    """
    if fmt not in FORMATS:
        raise CloudFileError(f"fmt must be one of {FORMATS}, got {fmt!r}")
    out = Path(directory)
    try:
        with Outputs(overwrite=overwrite) as outputs:
            outputs.claim(out, "drive directory",
                          replaceable=is_drive_directory)
            tmp = outputs.temporary(out)
            tmp.mkdir()
            for frame in drive:
                name = tmp / f"{frame.index:06d}.{fmt}"
                if fmt == "ply":
                    write_cloud(frame.cloud, name)
                else:
                    write_kitti_bin(frame.cloud, name)
            (tmp / "poses.tum").write_text(
                "".join(tum_lines(drive.stamps_ns(), drive.poses())))
            (tmp / "times.txt").write_text(
                "".join(f"{s}\n" for s in drive.stamps_ns()))
    except OutputError as err:
        raise CloudFileError(str(err)) from None
    return out
