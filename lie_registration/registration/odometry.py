"""
Odometry: each cloud registered to a local map, with a covariance per frame.

``odom = Odometry(config)``; ``step = odom.register_frame(cloud)`` for each
cloud of a sequence, in time order.  A frame goes through, in turn:

1. time: a stamp older than the last one (a bag looped or replayed)
   resets the odometry (``resets`` counts it, the step says why); the same
   stamp again is skipped;
2. deskew (``odometry.deskew``, deskew.py): per-point times and the
   constant-velocity motion map the sweep to the stamp's instant;
3. preprocess (preprocess.py): range filter, covariances from the model
   where the cloud has none, voxels (``odometry_voxels``);
4. prediction: the last pose moved by the last motion stretched to the
   time gap (constant velocity), or by an external ``prior`` motion;
5. registration to the map (scan_to_map.py) from the prediction, with
   KISS-ICP's adaptive threshold for the first pair distance;
6. degeneracy (degeneracy.py): along directions the scan does not
   constrain, the prediction (or the prior) is weighed in by both
   covariances and the step is "suspect", naming the direction;
7. update: the threshold, the motion, the scan into the map (localmap.py),
   voxels beyond ``preprocess.max_range`` of the sensor dropped.  A
   "failed" frame changes nothing: the next one predicts across the gap.

Frames.  The odometry frame is the base frame at the first cloud; poses are
``odom <- base`` with ``base <- sensor`` the ``sensor_to_base`` mount
(None: the sensor is the base).  ``step.pose`` carries the accumulated
covariance: each frame adds its registration's (the map it is registered
to is the reference).  ``step.motion`` (the step, ``previous <- current``)
carries the covariance of the relative motion, the two frames'
registrations taken as independent.  Covariances are of (w, t, s), left
perturbations in the parent frame (estimation/so3.py).

Time.  The pose refers to the cloud's stamp: deskewing maps every point to
that instant (point times are offsets from it), so ``step.stamp_ns`` is the
stamp.  A sequence without stamps (files) is taken as equally spaced.
"""

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.threads import single_blas_thread
from lie_registration.registration import defaults, degeneracy, deskew
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import KissFrontEnd
from lie_registration.registration.errors import RegistrationError
from lie_registration.registration.localmap import LocalMap
from lie_registration.registration.preprocess import preprocess
from lie_registration.registration.scan_to_map import (MapRegistration,
                                                       register_to_map)

# Derived voxels: the map's is the scan's extent over this, the scan's half
# of it (KISS-ICP: a 1 m map for a 100 m sweep, points added at 0.5 m).
MAP_VOXELS_ACROSS = 100.0
# The stiffness of association is measured on every this many frames and
# carried over between them (scan_to_map.carried_stiffness).
STIFFNESS_EVERY = 5
# The time gap assumed where stamps are missing (s).
NOMINAL_DT = 0.1


@dataclass
class OdometryStep:
    """One frame of the odometry (see the module docstring for frames)."""

    pose: SimilarityEstimate            # odom <- base, accumulated cov
    motion: SimilarityEstimate          # previous <- current: the step
    status: str                         # "ok" | "suspect" | "failed"
    reasons: List[str]
    stamp_ns: Optional[int]             # the instant the pose refers to
    index: int                          # frames since the (re)start
    registration: Optional[MapRegistration] = None
    timing: Dict[str, float] = field(default_factory=dict)
    deskewed: bool = False
    reset: bool = False                 # the odometry restarted here

    @property
    def ok(self) -> bool:
        """Whether the verdict is "ok"."""
        return self.status == "ok"

    @property
    def covariance(self) -> np.ndarray:
        """Return the pose's covariance: 6x6 of (w, t), 7x7 with s."""
        n = 7 if self.pose.model == "similarity" else 6
        return self.pose.covariance[:n, :n]


def odometry_voxels(cfg: RegistrationConfig, cloud: Cloud):
    """Return (scan voxel, map voxel) in m (module constants)."""
    v = cfg.preprocess.voxel_size
    if v > 0:
        return v, 2.0 * v
    span = defaults.extent(cloud.points)
    cell = span / MAP_VOXELS_ACROSS if span > 0 else 1.0
    return 0.5 * cell, cell


def scaled_motion(motion: SimilarityEstimate,
                  factor: float) -> SimilarityEstimate:
    """
    Return the constant-velocity prediction of a motion over factor x time.

    ``exp(factor log R)``, ``factor t``, ``s^factor``: the previous motion
    stretched to the new time gap (a busy worker may skip clouds).
    """
    if factor == 1.0:
        return motion
    return SimilarityEstimate(
        rotation=so3.exp(factor * so3.log(motion.rotation)),
        translation=factor * motion.translation,
        scale=float(motion.scale ** factor), model=motion.model)


def bare(est: SimilarityEstimate, model: Optional[str] = None
         ) -> SimilarityEstimate:
    """Return the motion of ``est`` alone (rotation re-orthogonalized)."""
    return SimilarityEstimate(rotation=so3.project(est.rotation),
                              translation=np.array(est.translation, float),
                              scale=float(est.scale),
                              model=model or est.model)


def as_estimate(value, name: str) -> Optional[SimilarityEstimate]:
    """Return a SimilarityEstimate from one or a 4x4 matrix (None stays)."""
    if value is None or isinstance(value, SimilarityEstimate):
        return value
    try:
        return SimilarityEstimate.from_matrix(value, model="rigid")
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None


class Odometry:
    """Scan-to-map odometry with a covariance per frame (module doc)."""

    def __init__(self, config: Optional[RegistrationConfig] = None,
                 sensor_to_base=None):
        """
        Set up an odometry; ``config.odometry`` and ``preprocess`` apply.

        :param sensor_to_base: the mount base <- sensor (SimilarityEstimate
            or 4x4); None: the sensor is the base.
        """
        cfg = config or RegistrationConfig()
        cfg.validate()
        self.config = cfg
        self.extrinsic = bare(as_estimate(sensor_to_base, "sensor_to_base")
                              or SimilarityEstimate(), "rigid")
        self.resets = 0
        self.skipped = 0
        self.reset()

    @property
    def model(self) -> str:
        """Return the model each frame estimates (``odometry.model``)."""
        return self.config.odometry.model

    def reset(self) -> None:
        """Forget the map and the motion: the next cloud starts again."""
        self.map: Optional[LocalMap] = None
        self.index = 0
        self._cfg = None
        self._voxel = 0.0
        self._front = None
        self._pose = None           # odom <- sensor, accumulated covariance
        self._registered = None     # the same, its registration covariance
        self._motion = SimilarityEstimate(model=self.model)
        self._last_stamp: Optional[int] = None
        self._last_dt: Optional[float] = None
        self._previous: Optional[MapRegistration] = None
        self._since_stiffness = STIFFNESS_EVERY

    def register_frame(self, cloud: Cloud, timestamps=None,
                       prior: Optional[SimilarityEstimate] = None
                       ) -> OdometryStep:
        """
        Register the next cloud of the sequence (module docstring).

        :param cloud: a Cloud in the sensor frame; its ``stamp`` (ns)
            orders the sequence and is the instant the pose refers to.
        :param timestamps: per-point times (N,), read by the rules of
            deskew.seconds; None: the cloud's time field, if any.
        :param prior: the motion ``previous <- current`` of the base (of
            the sensor without a mount) from another source, with its
            (7, 7) covariance of (w, t, s); all zero: as uncertain as the
            constant-velocity guess.
        :returns: OdometryStep.  A bad cloud or a registration that cannot
            run is a "failed" step; nothing is raised for them.
        """
        with single_blas_thread():      # see estimation/threads.py
            return self._frame(cloud, timestamps, prior)

    def _frame(self, cloud, timestamps, prior) -> OdometryStep:
        t_start = time.perf_counter()
        stamp = cloud.stamp
        reasons: List[str] = []
        restarted = False
        if stamp is not None and self._last_stamp is not None:
            if stamp == self._last_stamp:
                self.skipped += 1
                return self._failed(stamp, "the same stamp as the previous "
                                    "cloud: skipped")
            if stamp < self._last_stamp:
                back = (self._last_stamp - stamp) * 1e-9
                self.reset()
                self.resets += 1
                restarted = True
                reasons.append(f"time jumped back by {back:.3f} s (a bag "
                               f"looped or replayed?): the odometry "
                               f"restarted at this cloud")
        dt = None if stamp is None or self._last_stamp is None else \
            (stamp - self._last_stamp) * 1e-9
        timing: Dict[str, float] = {}
        try:
            cloud, deskewed = self._deskew(cloud, timestamps, timing)
            scan = self._preprocess(cloud, timing)
        except (RegistrationError, ValueError) as err:
            return self._failed(stamp, str(err))
        if self._pose is None:
            step = self._first(scan, stamp, reasons, timing)
        else:
            step = self._register(scan, stamp, dt, prior, reasons, timing)
        step.deskewed, step.reset = deskewed, restarted
        step.timing["total"] = time.perf_counter() - t_start
        return step

    # -- stages ------------------------------------------------------------
    def _deskew(self, cloud: Cloud, timestamps, timing):
        t0 = time.perf_counter()
        times = self._times(cloud, timestamps)
        if times is None or self._pose is None:
            return cloud, False
        span = self._last_dt or float(np.ptp(times)) or NOMINAL_DT
        points = deskew.deskew(cloud.points, times, self._motion, span)
        timing["deskew"] = time.perf_counter() - t0
        return Cloud.trusted(points, cloud.covariances, cloud.frame_id,
                             cloud.stamp, cloud.covariance_kind), True

    def _times(self, cloud: Cloud, timestamps) -> Optional[np.ndarray]:
        if not self.config.odometry.deskew:
            return None
        if timestamps is None:
            return deskew.point_times(cloud)
        values = np.asarray(timestamps)
        if values.shape != (len(cloud),):
            raise ValueError(f"timestamps must have one value per point "
                             f"({len(cloud)}), got shape {values.shape}")
        return deskew.seconds(values, cloud.stamp, "timestamps")

    def _preprocess(self, cloud: Cloud, timing) -> Cloud:
        t0 = time.perf_counter()
        if self._cfg is None:
            cfg = RegistrationConfig.from_dict(self.config.to_dict())
            cfg.estimation.model = self.model
            self._voxel, map_voxel = odometry_voxels(cfg, cloud)
            cfg.preprocess.voxel_size = self._voxel
            self._cfg, _ = defaults.derive(cfg, cloud)
            self.map = LocalMap(map_voxel,
                                cfg.correspondence.max_points_per_voxel,
                                cfg.preprocess.max_range)
            self._front = KissFrontEnd(self._cfg)
        scan, _ = preprocess(cloud, self._cfg, self._voxel)
        timing["preprocess"] = time.perf_counter() - t0
        if len(scan) < 3:
            raise RegistrationError(f"the cloud has {len(scan)} points after "
                                    f"range filtering and downsampling")
        return scan

    def _first(self, scan, stamp, reasons, timing) -> OdometryStep:
        self._pose = SimilarityEstimate(model=self.model)
        self._registered = SimilarityEstimate(model=self.model)
        self._insert(scan, self._pose, timing)
        self._last_stamp = stamp
        return self._step(self._pose, SimilarityEstimate(model=self.model),
                          "suspect" if reasons else "ok", reasons, stamp,
                          None, timing)

    def _register(self, scan, stamp, dt, prior, reasons, timing
                  ) -> OdometryStep:
        guess, guess_cov, source = self._prediction(dt, prior)
        carry = self._previous if self._since_stiffness < STIFFNESS_EVERY \
            else None
        try:
            reg = register_to_map(scan, self.map, guess,
                                  3.0 * self._front.sigma, self._cfg,
                                  self._voxel, carry)
        except RegistrationError as err:
            return self._failed(stamp, f"registration to the map: {err}")
        timing.update(reg.timing)
        est, status = reg.estimate, reg.status
        reasons = reasons + list(reg.reasons)
        radius = float(np.sqrt(np.mean(np.sum(scan.points ** 2, axis=1))))
        weak = degeneracy.weak_directions(est.covariance, radius, self.model)
        if len(weak):
            est = degeneracy.fuse(est, guess, guess_cov, weak)
            reasons += degeneracy.describe(weak, est.rotation, scan.frame_id,
                                           source)
        if reasons and status == "ok":
            status = "suspect"
        if status == "failed":
            return self._step(bare(guess), SimilarityEstimate(
                model=self.model), status, reasons, stamp, reg, timing)
        self._since_stiffness = 0 if carry is None else \
            self._since_stiffness + 1
        self._previous = reg
        return self._accept(scan, est, guess, stamp, dt, reg, status,
                            reasons, timing)

    def _prediction(self, dt, prior):
        """Return (guess, its covariance, what it is) for this frame."""
        last = bare(self._pose)
        if prior is not None:
            prior = as_estimate(prior, "prior")
            move = self.extrinsic.inverse() @ prior @ self.extrinsic
            cov = move.covariance
            if not np.any(cov):
                cov = degeneracy.constant_velocity_covariance(
                    dt or NOMINAL_DT)
            return bare(last @ bare(move, self.model)), cov, "prior"
        factor = dt / self._last_dt if dt and self._last_dt else 1.0
        move = scaled_motion(self._motion, factor)
        return (bare(last @ move),
                degeneracy.constant_velocity_covariance(dt or NOMINAL_DT),
                "constant-velocity prediction")

    def _accept(self, scan, est, guess, stamp, dt, reg, status, reasons,
                timing) -> OdometryStep:
        """Chain an accepted registration: threshold, motion, map."""
        self._front.update(guess, bare(est))
        previous = bare(self._pose)
        # The step given the past (for the accumulated covariance) and the
        # step between two independent registrations (the step's own).
        given_past = previous.inverse() @ est
        motion = self._registered.inverse() @ est
        self._pose = self._pose @ given_past
        self._pose.rotation = so3.project(self._pose.rotation)
        self._registered = est
        self._motion = bare(motion)
        self._last_stamp = stamp
        if dt:
            self._last_dt = dt
        self._insert(scan, est, timing)
        return self._step(self._pose, motion, status, reasons, stamp, reg,
                          timing)

    def _insert(self, scan: Cloud, pose: SimilarityEstimate, timing) -> None:
        t0 = time.perf_counter()
        self.map.insert(pose.apply(scan.points),
                        pose.apply_covariances(scan.covariances))
        self.map.remove_far(pose.translation)
        self.index += 1
        timing["map"] = time.perf_counter() - t0

    # -- outputs -----------------------------------------------------------
    def _base(self, est: SimilarityEstimate) -> SimilarityEstimate:
        """Return ``E est E^-1``: a sensor pose or motion as the base's."""
        return self.extrinsic @ est @ self.extrinsic.inverse()

    def _step(self, pose, motion, status, reasons, stamp, reg, timing
              ) -> OdometryStep:
        return OdometryStep(self._base(pose), self._base(motion), status,
                            reasons, stamp, self.index, reg, timing)

    def _failed(self, stamp, reason: str) -> OdometryStep:
        pose = bare(self._pose) if self._pose is not None else \
            SimilarityEstimate(model=self.model)
        return self._step(pose, SimilarityEstimate(model=self.model),
                          "failed", [reason], stamp, None, {})
