"""
The sweeps of the odometry: times, deskewing, the start, turns (a mixin).

``Sweeps`` holds the stages of Odometry (odometry.py) that deal with a
sweep taking time: each cloud's per-point times (deskew.py's rules), the
gap between two sweeps' middles, deskewing to the sweep's middle, the
first two clouds registered again once a motion is known, a turn's sweep
deskewed again with the motion it was found to have, and the covariance
the sweep's unknown motion leaves in the pose.  Poses are estimated at the
sweep's middle (the time centroid of its points): a motion error then
stretches a deskewed sweep symmetrically and moves its pose there by
nothing to first order, where at an end it would move it by half the
error and feed that back into the next frame's motion.
"""

import time
from typing import Optional

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation.checks import MODELS
from lie_registration.registration import degeneracy, deskew
from lie_registration.registration.motion import (bare, over, scaled_motion,
                                                  twist)
from lie_registration.registration.scan_to_map import align_to_map
from lie_registration.registration.uncertainty import regularized

# Deviations of the motion from the prediction kept (frames), and how many
# make their spread count (before: the constant-velocity spread).
DEVIATIONS = 20
MIN_DEVIATIONS = 5
# A frame whose motion differs from the one its sweep was deskewed with by
# more than this (rad, m per frame) is deskewed and registered again: a
# turn's first and last sweeps (5 deg a frame at 12 m radius), not the
# suspension's sway (0.05-0.2 deg, the simulated drives).
REDESKEW = (np.radians(0.5), 0.05)
REDESKEW_ROUNDS = 2
RESTART_ROUNDS = 3
# The time gap assumed where stamps are missing (s).
NOMINAL_DT = 0.1


def spread(times: Optional[np.ndarray]) -> bool:
    """Whether per-point times say anything about motion in a sweep."""
    return times is not None and len(times) > 0 and np.ptp(times) > 0


class Sweeps:
    """The sweep stages of Odometry (module doc); needs its state."""

    def _gap(self, stamp, mid, times) -> float:
        """Return the seconds between the last sweep's middle and this one."""
        if stamp is None or self._last_stamp is None:
            return self._last_dt or (float(np.ptp(times)) if spread(times)
                                     else NOMINAL_DT)
        return (stamp - self._last_stamp) * 1e-9 + mid - self._last_mid

    def _scan(self, cloud: Cloud, times, mid, motion, dt, timing) -> Cloud:
        """
        Deskew to the sweep's middle (when times spread), preprocess.

        A deskewed scan carries each point's time from the middle as the
        attribute ``tau`` (s), for the covariance deskewing leaves.
        """
        if not spread(times):
            return self._preprocess(cloud, timing)[0]
        t0 = time.perf_counter()
        span = dt or float(np.ptp(times))
        points = deskew.deskew(cloud.points, times - mid, motion, span)
        cloud = Cloud.trusted(points, cloud.covariances, cloud.frame_id,
                              cloud.stamp, cloud.covariance_kind)
        timing["deskew"] = time.perf_counter() - t0
        scan, idx = self._preprocess(cloud, timing)
        scan.attributes["tau"] = times[idx] - mid
        return scan

    def _restart(self, cloud, times, mid, stamp, prior, reasons, timing
                 ):
        """
        Register the first two clouds again, both deskewed.

        The first sweep went into the map as it was (no motion known yet):
        its distortion would stay in the map's full voxels for good.  With
        the motion the second frame found, the map starts again from the
        first cloud deskewed, the second is aligned to it deskewed, and the
        motion found so is used again until it settles (RESTART_ROUNDS).
        """
        first, first_times, first_mid = self._start
        motion = bare(self._motion)
        self._last_stamp, self._last_mid = self._first_stamp, first_mid
        dt = self._gap(stamp, mid, times)
        # With a prior the motion is the fused one the frame already has
        # (a free direction would only drift in rounds of alignment alone).
        for _ in range(0 if prior is not None else RESTART_ROUNDS):
            self._begin(first, first_times, first_mid, motion, dt, timing)
            aligned = align_to_map(
                self._scan(cloud, times, mid, motion, dt, timing), self.map,
                bare(self._pose @ motion), 3.0 * self._front.sigma,
                self._cfg, self._voxel)
            found = bare(self._pose).inverse() @ bare(aligned.estimate)
            w, v = twist(motion.inverse() @ found)
            motion = found
            if np.linalg.norm(w) < REDESKEW[0] and \
                    np.linalg.norm(v) < 0.1 * REDESKEW[1]:
                break
        self._begin(first, first_times, first_mid, motion, dt, timing)
        self._motion, self._last_dt = motion, dt
        self._sweep = (cloud, times, mid)
        return self._register(self._scan(cloud, times, mid, motion, dt,
                                         timing), stamp, mid, dt, prior,
                              reasons, timing)

    def _begin(self, first, first_times, first_mid, motion, dt, timing):
        """Start the map from the first sweep deskewed with ``motion``."""
        self._pending = None            # the frame is registered again
        self.map.clear()
        self._history.clear()
        self.index = 0
        # Sweep 0's middle, from its stamp (the odometry frame's origin).
        self._pose = over(motion, first_mid, dt)
        self._registered = bare(self._pose)
        self._back = over(motion, -first_mid, dt)
        self._insert(self._scan(first, first_times, first_mid, motion, dt,
                                timing), self._pose, timing)

    def _times(self, cloud: Cloud, timestamps) -> Optional[np.ndarray]:
        if timestamps is None:
            return deskew.point_times(cloud)
        values = np.asarray(timestamps)
        if values.shape != (len(cloud),):
            raise ValueError(f"timestamps must have one value per point "
                             f"({len(cloud)}), got shape {values.shape}")
        return deskew.seconds(values, cloud.stamp, "timestamps")

    def _redeskew(self, scan, aligned, dt, timing):
        """
        Deskew again with the motion the frame found, while it differs.

        The sweep was deskewed with the last step's motion; where the car
        starts or ends a turn the sweep's own differs by degrees, the
        scan is bent by it and registers to a wrong place.  With the
        motion the registration found, deskew and align again (at most
        REDESKEW_ROUNDS times) until the two agree within REDESKEW.
        """
        if "tau" not in scan.attributes:
            return scan, aligned
        cloud, times, mid = self._sweep
        used = scaled_motion(self._motion, dt / self._last_dt
                             if self._last_dt else 1.0)
        for _ in range(REDESKEW_ROUNDS):
            found = bare(self._pose).inverse() @ bare(aligned.estimate)
            w, v = twist(bare(used).inverse() @ found)
            if np.linalg.norm(w) < REDESKEW[0] and \
                    np.linalg.norm(v) < REDESKEW[1]:
                break
            scan = self._scan(cloud, times, mid, found, dt, timing)
            aligned = align_to_map(scan, self.map, bare(aligned.estimate),
                                   3.0 * self._front.sigma, self._cfg,
                                   self._voxel)
            used = found
        return scan, aligned

    def _deskew_covariance(self, terms, tau, dt, reg) -> np.ndarray:
        """Return the pose's covariance from the sweep's unknown motion."""
        idx = np.asarray(MODELS[self.model])
        sub = np.ix_(idx, idx)
        a = np.zeros((7, 7))
        a[sub] = regularized(reg.stiffness[sub], reg.estimate.hessian[sub])[0]
        if len(self._deviations) >= MIN_DEVIATIONS:
            d = np.array(self._deviations)
            q = d.T @ d / len(d)
        else:
            q = degeneracy.constant_velocity_covariance(dt)[:6, :6]
        return deskew.deskew_covariance(terms, reg.estimate, tau, dt, a, q)
