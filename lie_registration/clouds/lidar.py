"""
Spinning multi-beam LiDARs: beam patterns, timing, range and noise.

``Sensor`` holds the beams' elevations, the azimuth steps of one
revolution, the range limits and the noise; ``vlp16`` (16 beams, +-15 deg)
and ``hdl64`` (64 beams, +2 to -24.8 deg, HDL-64E's two blocks) make the
usual ones.  The head turns clockwise seen from above (as Velodyne's),
starting behind the vehicle: column k of N fires at azimuth
``pi - 2 pi k / N`` and at time ``k T / N`` into the sweep of period
``T = 1 / rate``.  Ring 0 is the lowest beam.

The noise model is covariance.range_bearing's (``sigma_range`` along the
ray, ``sigma_angle`` across it); clouds/drive.py casts the rays.
"""

from dataclasses import dataclass

import numpy as np

from lie_registration.errors import LieRegistrationError


class SensorError(LieRegistrationError, ValueError):
    """A sensor setting is out of range."""


@dataclass(frozen=True)
class Sensor:
    """
    A spinning LiDAR: beam elevations (rad, ascending), steps, limits.

    ``dropout``: the probability that a ray which hit returns nothing
    (dark or wet surfaces, a lost packet).
    """

    elevations: tuple
    azimuth_steps: int = 1024
    rate_hz: float = 10.0
    min_range: float = 1.0
    max_range: float = 120.0
    sigma_range: float = 0.02
    sigma_angle: float = 0.001
    dropout: float = 0.01

    def __post_init__(self):
        """Check the values."""
        el = np.asarray(self.elevations, dtype=float)
        if el.ndim != 1 or len(el) == 0 or np.any(np.diff(el) <= 0):
            raise SensorError("elevations must be a non-empty ascending "
                              "sequence (rad)")
        if self.azimuth_steps < 1 or not self.rate_hz > 0:
            raise SensorError("azimuth_steps must be >= 1, rate_hz > 0")
        if not 0 <= self.min_range < self.max_range:
            raise SensorError("ranges must satisfy 0 <= min_range < "
                              "max_range")
        if self.sigma_range < 0 or self.sigma_angle < 0:
            raise SensorError("sigma_range and sigma_angle must be >= 0")
        if not 0 <= self.dropout < 1:
            raise SensorError(f"dropout must be in [0, 1), got {self.dropout}")

    @property
    def period(self) -> float:
        """Return the sweep duration T = 1 / rate (s)."""
        return 1.0 / self.rate_hz

    def column_times(self) -> np.ndarray:
        """Return each column's firing time in the sweep (s), (N,)."""
        return np.arange(self.azimuth_steps) * (self.period /
                                                self.azimuth_steps)

    def directions(self) -> np.ndarray:
        """Return the unit rays (N columns, B beams, 3) in the sensor frame."""
        az = np.pi - 2 * np.pi * np.arange(self.azimuth_steps) / \
            self.azimuth_steps
        el = np.asarray(self.elevations)
        ce = np.cos(el)[None, :]
        return np.stack([ce * np.cos(az)[:, None], ce * np.sin(az)[:, None],
                         np.broadcast_to(np.sin(el), (len(az), len(el)))],
                        axis=-1)


def vlp16(azimuth_steps: int = 1800, **kw) -> Sensor:
    """Return a VLP-16-like sensor: 16 beams from -15 to +15 deg, 100 m."""
    kw.setdefault("max_range", 100.0)
    return Sensor(tuple(np.radians(np.linspace(-15.0, 15.0, 16))),
                  azimuth_steps, **kw)


def hdl64(azimuth_steps: int = 1024, **kw) -> Sensor:
    """
    Return an HDL-64E-like sensor: 64 beams from -24.8 to +2 deg, 120 m.

    The upper block of 32 beams spans +2 to -8.33 deg (1/3 deg apart), the
    lower block -8.83 to -24.8 deg (about 1/2 deg apart).
    """
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.8, 32)
    el = np.sort(np.radians(np.concatenate([upper, lower])))
    return Sensor(tuple(el), azimuth_steps, **kw)
