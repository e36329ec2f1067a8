"""
A simulated drive (clouds/drive.py) as a rosbag2 bag, with its truth.

Each frame becomes a PointCloud2 on ``topic`` (stamp = the frame's
reference time, frame ``lidar``; fields x y z, the six cov_* in float64,
``time`` float32 s from the stamp, ``ring``, ``intensity``, ``label``) and
its true pose a geometry_msgs/PoseStamped on ``truth_topic`` (world_from
sensor at the stamp, frame ``world``).  The truth also goes to a TUM file
(``<bag>.tum`` unless named), which evo reads.  The bag appears only when
complete (bags.AtomicBagWriter).
"""

from pathlib import Path
from typing import Tuple

import numpy as np

from lie_registration.clouds.drive_files import write_tum
from lie_registration.estimation import so3
from lie_registration.clouds.outputs import OutputError, Outputs
from lie_registration.rosmsg.bags import (AtomicBagWriter, BagError,
                                          is_bag_directory, POINTCLOUD2,
                                          typestore)
from lie_registration.rosmsg.msgtypes import build, time_values
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


def pose_stamped(cls, matrix: np.ndarray, stamp_ns: int, frame_id: str,
                 store=None):
    """Return a PoseStamped of a 4x4 pose."""
    q = so3.to_quaternion(matrix[:3, :3])
    return build(cls, {
        "header": {"stamp": time_values(stamp_ns), "frame_id": frame_id},
        "pose": {"position": dict(zip("xyz", map(float, matrix[:3, 3]))),
                 "orientation": dict(zip("xyzw", map(float, q)))}}, store)


def write_drive_bag(drive, path, *, topic: str = "/points",
                    truth_topic: str = "/truth/pose",
                    storage: str = "sqlite3", tum_path=None,
                    covariances: bool = True, overwrite: bool = False
                    ) -> Tuple[Path, Path]:
    """
    Write ``drive`` to a new bag at ``path`` and its truth as TUM.

    Returns (bag path, TUM path).  Frames are cast one at a time;
    ``covariances=False`` leaves the cov_* fields out (a real sensor's
    message, a sixth of the size).  Raises
    BagError when the bag or the TUM file exists (without ``overwrite``)
    or cannot be written.
    """
    path = Path(path)
    tum = Path(str(path) + ".tum") if tum_path is None else Path(tum_path)
    outputs = Outputs(overwrite=overwrite)
    try:
        outputs.claim(path, "output bag", replaceable=is_bag_directory)
        outputs.claim(tum, "truth file")
    except OutputError as err:
        raise BagError(str(err)) from None
    store = typestore()
    cloud_cls, pose_cls = store.types[POINTCLOUD2], store.types[POSE_STAMPED]
    with outputs:                       # the bag and the TUM file together
        with AtomicBagWriter(path, storage, store=store,
                             outputs=outputs) as out:
            for frame in drive:
                msg = to_pointcloud2(frame.cloud, cloud_cls,
                                     with_covariance=covariances,
                                     covariance_dtype=np.float64,
                                     typestore=store)
                out.write(topic, POINTCLOUD2, frame.stamp_ns, msg)
                out.write(truth_topic, POSE_STAMPED, frame.stamp_ns,
                          pose_stamped(pose_cls, frame.pose, frame.stamp_ns,
                                       "world", store))
        write_tum(tum, drive.stamps_ns(), drive.poses(), outputs=outputs)
    return path, tum
