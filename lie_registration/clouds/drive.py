"""
A spinning LiDAR (lidar.py) driven through a World: scans and their truth.

Motion.  ``Trajectory`` is the continuous-time pose of the sensor: a Path
driven at constant speed (yaw rate v/radius in turns), z the terrain
height plus the mount height, pitch and roll from the terrain's slope plus
a small suspension sway.  With ``distortion`` each azimuth column is cast
from the pose at its own time, so the scan is skewed by the motion during
the sweep, as a real one is; without it every column is cast from the
pose at the stamp.  Moving cars are posed at each column's time too (rays
are taken into each car's body frame), so they move within a sweep and
between sweeps.

Noise.  Along each ray ``sigma_range``, across it ``sigma_angle`` (rad) in
both directions: the covariance ``V = sr^2 u u^T + (rho sa)^2 (I - u u^T)``
of covariance.range_bearing, drawn exactly: ``e = sr z0 u + rho sa (I -
u u^T) z`` with z0, z standard normal.  A hit returns nothing with the
sensor's ``dropout`` probability, or when the ray grazes the surface
(|cos incidence| < GRAZING).

Truth conventions (``Frame``).  ``stamp_ns`` is the reference time, the
start (default), middle or end of the sweep (``reference``); the point
field ``time`` (float32 s) is the time each point was cast at minus the
stamp (so in [0, T) for "start", [-T, 0) for "end", all 0 without
distortion); each point is in the sensor frame at its own time, so
``trajectory.matrix(frame.cast_time)`` maps it into the world frame.
``Frame.pose`` is world_from_sensor (4x4) at the stamp.  Points come in
firing order (column by column).  Hits are re-intersected in float64 with
the triangle that Open3D's float32 ray caster found, so a noise-free point
lies on its triangle to rounding.
"""

from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np

from lie_registration.errors import LieRegistrationError
from lie_registration.clouds import covariance
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.lidar import Sensor, hdl64
from lie_registration.clouds.paths import Path
from lie_registration.clouds.world import LABELS, World

REFERENCES = ("start", "middle", "end")
EPOCH_S = 1_700_000_000          # stamp of the drive's t = 0 (ROS time, s)
SWAY = 0.003                     # suspension pitch/roll amplitude (rad)
SWAY_HZ = (1.3, 1.7)
GRAZING = 0.01                   # no return below this |cos incidence|
BEARING_MARGIN = 0.05            # rad: beams' bearings differ by the tilt
CAR_RADIUS = 3.0                 # bounding radius of a car shape (m)
# Reflectivity by label, for the intensity field (times |cos incidence|).
REFLECTIVITY = np.zeros(256)
REFLECTIVITY[[LABELS[k] for k in ("ground", "building", "parked_car",
                                  "moving_car", "pole", "vegetation",
                                  "wall", "furniture")]] = (
    0.25, 0.5, 0.7, 0.7, 0.6, 0.35, 0.4, 0.3)


class DriveError(LieRegistrationError, ValueError):
    """A route or drive setting is out of range."""


def _rotations(yaw, pitch, roll) -> np.ndarray:
    """Return Rz(yaw) Ry(pitch) Rx(roll), (n, 3, 3)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1)], axis=-2)


class Trajectory:
    """
    The sensor's continuous-time pose along a Path at constant speed.

    ``pose(t)`` gives world_from_sensor (R (n, 3, 3), p (n, 3)) at drive
    times t (s): position on the path at arc length ``start + speed t``
    (``start`` in metres along the path, where the drive is at t = 0),
    z = terrain + ``height``, yaw the path heading, pitch and roll from the
    terrain slope along and across the heading plus a sway of SWAY rad.
    """

    def __init__(self, path: Path, terrain, speed: float = 10.0,
                 height: float = 1.8, start: float = 0.0, seed: int = 0):
        """Store the path and draw the sway's phases from ``seed``."""
        if not speed > 0:
            raise DriveError(f"speed must be > 0, got {speed}")
        self.path, self.terrain = path, terrain
        self.speed, self.height, self.start = speed, height, start
        self.sway_phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, 2)

    def pose(self, t):
        """Return (R (n, 3, 3), p (n, 3)) at times t (s)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        xy, yaw, _ = self.path.evaluate(self.start + self.speed * t)
        grad = self.terrain.gradient(xy)
        fwd = np.stack([np.cos(yaw), np.sin(yaw)], 1)
        left = np.stack([-fwd[:, 1], fwd[:, 0]], 1)
        w = 2 * np.pi * np.asarray(SWAY_HZ)
        pitch = -np.arctan(np.sum(grad * fwd, 1)) + SWAY * np.sin(
            w[0] * t + self.sway_phase[0])
        roll = np.arctan(np.sum(grad * left, 1)) + SWAY * np.sin(
            w[1] * t + self.sway_phase[1])
        z = self.terrain.height(xy) + self.height
        return _rotations(yaw, pitch, roll), np.column_stack([xy, z])

    def matrix(self, t) -> np.ndarray:
        """Return world_from_sensor 4x4 matrices (n, 4, 4) at times t."""
        rot, pos = self.pose(t)
        m = np.zeros((len(rot), 4, 4))
        m[:, :3, :3], m[:, :3, 3], m[:, 3, 3] = rot, pos, 1.0
        return m


@dataclass
class Frame:
    """
    One scan and its truth (conventions in the module docstring).

    ``cloud``: points in the sensor frame at each point's time, absolute
    range-bearing covariances, attributes ``time`` (float32 s from the
    stamp), ``ring`` (uint16), ``intensity`` (float32), ``label`` (uint8,
    world.LABELS).  ``clean``: the noise-free points; ``cast_time``: the
    drive time (s, float64) each point was cast at, whose pose
    ``trajectory.matrix(cast_time)`` maps it into the world; ``car``: the
    moving car each point hit (-1: the static world); ``triangle``: the
    triangle hit (in the static mesh, or in that car's shape); ``ray``:
    each point's ray, ``column * beams + ring``; ``rays``: how many rays
    were cast (hits and misses).
    """

    index: int
    time_s: float
    stamp_ns: int
    pose: np.ndarray
    cloud: Cloud
    clean: np.ndarray
    cast_time: np.ndarray
    car: np.ndarray
    triangle: np.ndarray
    ray: np.ndarray
    rays: int


def _refine(t, o, d, mesh, tri):
    """
    Return (t, |cos incidence|) of rays o + t d on their hit triangles.

    The hit distance is recomputed in float64 from the triangle's plane
    ``n . x = c``: ``t = (c - n . o) / (n . d)``; a ray parallel to the
    plane (or a degenerate triangle) keeps Open3D's float32 distance.
    """
    normals, offsets = mesh.planes()
    n = normals[tri]
    nd = np.einsum("ij,ij->i", n, d)
    ok = np.abs(nd) > 1e-12
    gap = offsets[tri] - np.einsum("ij,ij->i", n, o)
    exact = gap / np.where(ok, nd, 1.0)
    return np.where(ok, exact, t), np.abs(nd)


def _cast(scene, o, d):
    import open3d as o3d
    rays = np.empty((len(o), 6), np.float32)
    rays[:, :3], rays[:, 3:] = o, d
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    return (hit["t_hit"].numpy().astype(np.float64),
            hit["primitive_ids"].numpy().astype(np.int64))


class Drive:
    """
    A drive of ``frames`` sweeps through ``world`` along ``route``.

    ``frame(i)`` makes sweep i (random access; noise drawn from
    ``seed`` and i only, so frames are reproducible in any order);
    iterating yields them in order without keeping them.  ``stamps_ns()``
    and ``poses()`` give the truth at every frame's reference time.
    ``start`` (m along the route) is where the first sweep begins and
    ``time0`` (s) the clock then: the moving cars follow that clock, so a
    second drive with another ``time0`` meets them elsewhere.
    """

    def __init__(self, world: World, sensor: Optional[Sensor] = None, *,
                 route: str = "figure8", frames: int = 300,
                 speed: float = 10.0, seed: int = 0, distortion: bool = True,
                 reference: str = "start", noise: bool = True,
                 start: float = 0.0, time0: float = 0.0):
        """Set up the trajectory; nothing is cast yet."""
        if route not in world.routes:
            raise DriveError(f"route must be one of {sorted(world.routes)}, "
                             f"got {route!r}")
        if reference not in REFERENCES:
            raise DriveError(f"reference must be one of {REFERENCES}, got "
                             f"{reference!r}")
        if frames < 1:
            raise DriveError(f"frames must be >= 1, got {frames}")
        self.world = world
        self.sensor = sensor or hdl64()
        self.frames, self.seed = int(frames), seed
        self.distortion, self.reference, self.noise = distortion, reference, \
            noise
        path = world.routes[route]
        self.time0 = float(time0)
        self.trajectory = Trajectory(path, world.terrain, speed,
                                     start=start - speed * self.time0,
                                     seed=seed)
        self._dirs = self.sensor.directions()
        self._columns = self.sensor.column_times()
        self._offset = REFERENCES.index(reference) * 0.5 * self.sensor.period

    def __len__(self) -> int:
        """Return the number of frames."""
        return self.frames

    def __iter__(self) -> Iterator[Frame]:
        """Yield the frames in order."""
        return (self.frame(i) for i in range(self.frames))

    def times(self) -> np.ndarray:
        """Return each frame's reference time (drive time, s)."""
        return self.time0 + np.arange(self.frames) * self.sensor.period + \
            self._offset

    def stamps_ns(self) -> np.ndarray:
        """Return each frame's stamp (ns, ROS time)."""
        return np.round((self.times() + EPOCH_S) * 1e9).astype(np.int64)

    def poses(self) -> np.ndarray:
        """Return world_from_sensor (frames, 4, 4) at the stamps."""
        return self.trajectory.matrix(self.times())

    def frame(self, i: int) -> Frame:
        """Cast sweep i and return it with its truth."""
        if not 0 <= i < self.frames:
            raise DriveError(f"frame index {i} outside [0, {self.frames})")
        sensor, world = self.sensor, self.world
        t_ref = self.times()[i]
        t_col = (self.time0 + i * sensor.period + self._columns
                 if self.distortion
                 else np.full(len(self._columns), t_ref))
        rot, pos = self.trajectory.pose(t_col)
        nb = self._dirs.shape[1]
        d_s = self._dirs.reshape(-1, 3)
        d = np.matmul(self._dirs, rot.transpose(0, 2, 1)).reshape(-1, 3)
        o = np.repeat(pos, nb, axis=0)
        t, tri = _cast(world.scene(), o, d)
        hit = np.flatnonzero(np.isfinite(t))
        cos_inc = np.zeros(len(t))
        t[hit], cos_inc[hit] = _refine(t[hit], o[hit], d[hit], world.static,
                                       tri[hit])
        label = np.zeros(len(t), np.uint8)
        label[hit] = world.static.labels[tri[hit]]
        car = np.full(len(t), -1, np.int64)
        mid = d.reshape(-1, nb, 3)[:, nb // 2]
        bearing = np.arctan2(mid[:, 1], mid[:, 0])
        for k, mover in enumerate(world.cars):
            self._cast_car(k, mover, t_col, pos, o, d, bearing, t, tri, car,
                           cos_inc)
        label = np.where(car >= 0, LABELS["moving_car"], label)
        rng = np.random.default_rng([self.seed, i])
        keep = np.isfinite(t) & (t >= sensor.min_range) & \
            (t <= sensor.max_range) & (cos_inc > GRAZING) & \
            (rng.random(len(t)) >= sensor.dropout)
        return self._frame(i, t_ref, t_col, keep, t, d_s, tri, car, label,
                           cos_inc, rng)

    def _cast_car(self, k, mover, t_col, pos, o, d, bearing, t, tri, car,
                  cos_inc):
        """
        Cast the rays that pass near car k in its body frame (in place).

        Candidates: the columns whose bearing (of their middle beam) is
        within the car's bounding circle as seen from the column's origin,
        widened by BEARING_MARGIN for the other beams' bearings, which the
        sensor's tilt turns a little; a projection onto the ground plane
        only shortens distances, so no ray that can hit is left out.  They
        are taken into the body frame at their column's time and cast
        against the car's shape.
        """
        nb = self._dirs.shape[1]
        c_rot, c_pos = mover.pose(self.world.terrain, t_col)
        rel = c_pos[:, :2] - pos[:, :2]
        dist = np.hypot(rel[:, 0], rel[:, 1])
        if dist.min() > self.sensor.max_range + CAR_RADIUS:
            return
        half = np.where(dist > CAR_RADIUS, np.arcsin(
            np.minimum(1.0, CAR_RADIUS / np.maximum(dist, CAR_RADIUS))), np.pi)
        off = np.arctan2(rel[:, 1], rel[:, 0]) - bearing
        off = np.abs((off + np.pi) % (2 * np.pi) - np.pi)
        cols = np.flatnonzero(off <= half + BEARING_MARGIN)
        if len(cols) == 0:
            return
        near = (cols[:, None] * nb + np.arange(nb)).ravel()
        near = near[np.repeat(dist[cols], nb) - CAR_RADIUS < t[near]]
        col = near // nb
        r_t = c_rot[col].transpose(0, 2, 1)
        o_b = np.einsum("nij,nj->ni", r_t, o[near] - c_pos[col])
        d_b = np.einsum("nij,nj->ni", r_t, d[near])
        shape = self.world.car_shapes[mover.shape]
        tc, tric = _cast(self.world.scene(mover.shape), o_b, d_b)
        hit = np.flatnonzero(np.isfinite(tc))
        if len(hit) == 0:
            return
        tc, cos_c = _refine(tc[hit], o_b[hit], d_b[hit], shape, tric[hit])
        closer = tc < t[near[hit]]
        idx = near[hit][closer]
        t[idx], cos_inc[idx] = tc[closer], cos_c[closer]
        tri[idx], car[idx] = tric[hit][closer], k

    def _frame(self, i, t_ref, t_col, keep, t, d_s, tri, car, label, cos_inc,
               rng):
        sensor = self.sensor
        nb = self._dirs.shape[1]
        clean = d_s[keep] * t[keep, None]
        covs = covariance.range_bearing(clean, np.zeros(3), sensor.sigma_range,
                                        sensor.sigma_angle)
        points = clean
        if self.noise:
            u = d_s[keep]
            z0 = rng.normal(size=len(u))
            z = rng.normal(size=(len(u), 3))
            across = z - u * np.einsum("ij,ij->i", u, z)[:, None]
            points = clean + sensor.sigma_range * z0[:, None] * u + \
                (t[keep] * sensor.sigma_angle)[:, None] * across
        lab = label[keep]
        intensity = np.clip(REFLECTIVITY[lab] * cos_inc[keep] * rng.uniform(
            0.9, 1.1, size=len(lab)), 0.0, 1.0).astype(np.float32)
        cast_time = np.repeat(t_col, nb)[keep]
        attrs = {"time": (cast_time - t_ref).astype(np.float32),
                 "ring": np.tile(np.arange(nb, dtype=np.uint16),
                                 len(t_col))[keep],
                 "intensity": intensity, "label": lab.astype(np.uint8)}
        stamp = int(self.stamps_ns()[i])
        cloud = Cloud.trusted(points, covs, frame_id="lidar", stamp=stamp,
                              attributes=attrs)
        return Frame(i, float(t_ref), stamp, self.trajectory.matrix(t_ref)[0],
                     cloud, clean, cast_time, car[keep], tri[keep],
                     np.flatnonzero(keep), len(t))
