"""
The simulated drives of bench_map.py: cast once, kept on disk, replayed.

* ``DriveCache(directory)``: ``cast(name, drive)`` casts every frame once
  and stores its points and covariances (float32 NPZ, 2.3 MB a 64-beam
  frame) and the truth; ``clouds(name)`` yields the clouds again in order,
  ``truth(name)`` the world <- sensor poses.  Casting is the slow part
  (0.1-0.2 s a frame), and every method sees the same clouds.
* ``odometry_steps(cache, name, config)``: the odometry of a drive, once
  (kept in the cache beside the frames, with the seconds it took, so that
  a rerun on the same --cache skips it); ``replay(builder, cache, name,
  steps)`` adds it to a MapBuilder again, so that closure variants share
  one odometry pass.
* ``trajectory_errors(poses, truth)``: the errors in one convention:
  positions relative to the first frame (the map frame), end-to-end
  position error, its share of the path length, RMS and largest position
  error over the drive; ``pose_d2`` the Mahalanobis d^2 of each pose's
  error (w, t) against its covariance.
"""

import os
import pickle
import time

import numpy as np

from lie_registration.clouds.cloud import (Cloud, covariances_from_upper,
                                           covariances_to_upper)
from lie_registration.estimation import so3


class DriveCache:
    """Frames of simulated drives in a directory (module docstring)."""

    def __init__(self, directory: str):
        """Use ``directory`` (created)."""
        self.directory = directory
        os.makedirs(directory, exist_ok=True)

    def _dir(self, name):
        return os.path.join(self.directory, name)

    def cast(self, name: str, drive) -> int:
        """Cast and store every frame of ``drive`` (once); return frames."""
        d = self._dir(name)
        os.makedirs(d, exist_ok=True)
        done = os.path.join(d, "truth.npz")
        if os.path.exists(done):
            return len(np.load(done)["poses"])
        for frame in drive:
            c = frame.cloud
            np.savez(os.path.join(d, f"{frame.index:06d}.npz"),
                     points=c.points.astype(np.float32),
                     cov=covariances_to_upper(c.covariances).astype(
                         np.float32), stamp=frame.stamp_ns)
        np.savez(done, poses=drive.poses(), stamps=drive.stamps_ns())
        return len(drive)

    def cloud(self, name: str, i: int) -> Cloud:
        """Return frame i of a drive."""
        with np.load(os.path.join(self._dir(name), f"{i:06d}.npz")) as z:
            return Cloud.trusted(z["points"].astype(np.float64),
                                 covariances_from_upper(z["cov"]),
                                 frame_id="lidar", stamp=int(z["stamp"]))

    def truth(self, name: str) -> np.ndarray:
        """Return world <- sensor (n, 4, 4) of every frame."""
        return np.load(os.path.join(self._dir(name), "truth.npz"))["poses"]

    def clouds(self, name: str, frames=None):
        """Yield the frames of a drive in order (``frames``: indices)."""
        n = len(self.truth(name))
        for i in (range(n) if frames is None else frames):
            yield self.cloud(name, i)


def odometry_steps(cache: DriveCache, name: str, config):
    """Return (steps, seconds): the odometry of a drive, computed once."""
    from lie_registration.mapping.mapper import make_odometry
    path = os.path.join(cache._dir(name), "steps.pkl")
    if os.path.exists(path):
        with open(path, "rb") as f:
            return pickle.load(f)
    t0 = time.perf_counter()
    odometry = None
    steps = []
    for cloud in cache.clouds(name):
        if odometry is None:
            odometry = make_odometry(config)
        steps.append(odometry.register_frame(cloud))
    out = steps, time.perf_counter() - t0
    with open(path + ".part", "wb") as f:
        pickle.dump(out, f)
    os.replace(path + ".part", path)
    return out


def replay(builder, cache: DriveCache, name: str, steps, frames=None) -> int:
    """Add a drive's stored odometry steps to a MapBuilder; its drive."""
    drive = builder.start_drive()
    for cloud, step in zip(cache.clouds(name, frames), steps):
        builder.add_frame(drive, cloud, step)
    return drive


def relative(truth: np.ndarray, origin: np.ndarray = None) -> np.ndarray:
    """Return the poses in the frame of ``origin`` (default: the first)."""
    inv = np.linalg.inv(truth[0] if origin is None else origin)
    return np.einsum("ij,njk->nik", inv, truth)


def matrices(poses) -> np.ndarray:
    """Return (n, 4, 4) of SimilarityEstimates or matrices."""
    return np.array([p.matrix() if hasattr(p, "matrix") else p
                     for p in poses])


def trajectory_errors(poses, truth) -> dict:
    """Return the position errors of poses against truth (same frame)."""
    est, ref = matrices(poses), np.asarray(truth)
    e = np.linalg.norm(est[:, :3, 3] - ref[:, :3, 3], axis=1)
    path = float(np.sum(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0),
                                       axis=1)))
    rot = [float(np.degrees(so3.angle(a[:3, :3] @ b[:3, :3].T)))
           for a, b in zip(est, ref)]
    return {"path_m": path, "end_m": float(e[-1]),
            "end_percent": 100.0 * float(e[-1]) / path if path else 0.0,
            "rms_m": float(np.sqrt(np.mean(e ** 2))),
            "max_m": float(e.max()), "max_rotation_deg": float(max(rot))}


def pose_d2(poses, truth) -> np.ndarray:
    """Return d^2 of each pose's (w, t) error against its 6x6 covariance."""
    out = []
    for p, t in zip(poses, truth):
        c = p.covariance[:6, :6]
        if not np.any(c):
            continue
        e = np.concatenate([so3.log(t[:3, :3] @ p.rotation.T),
                            t[:3, 3] - p.translation])
        out.append(float(e @ np.linalg.solve(c, e)))
    return np.array(out)
