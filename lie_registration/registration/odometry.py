"""
Odometry: each cloud registered to a local map, with a covariance per frame.

``odom = Odometry(config)``; ``step = odom.register_frame(cloud)`` for each
cloud of a sequence, in time order.  A frame goes through, in turn:

1. time: a stamp older than the last one (a bag looped or replayed)
   resets the odometry (``resets`` counts it, the step says why); the same
   stamp again is skipped;
2. deskew (deskew.py), where the cloud has per-point times: they and the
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

import collections
import time
from typing import Dict, List, Optional

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.threads import single_blas_thread
from lie_registration.registration import defaults, degeneracy
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import (
    KissFrontEnd, MAX_POINTS_PER_VOXEL)
from lie_registration.registration.errors import RegistrationError
from lie_registration.registration.localmap import LocalMap
from lie_registration.registration.motion import (as_estimate, bare, over,
                                                  scaled_motion, twist)
from lie_registration.registration.odometry_step import OdometryStep
from lie_registration.registration.preprocess import (fill_covariances,
                                                      preprocess)
from lie_registration.registration.scan_to_map import (align_to_map, finish,
                                                       MapRegistration,
                                                       pair_terms)
from lie_registration.registration.odometry_map import MapFrames
from lie_registration.registration.sweeps import DEVIATIONS, spread, Sweeps

# Derived voxels: the map's is the scan's extent over this, the scan's half
# of it (KISS-ICP: a 1 m map for a 100 m sweep, points added at 0.5 m).
MAP_VOXELS_ACROSS = 100.0
NOISE_VOXELS = 2.0
# KISS-ICP's adaptive threshold starts at this many map voxels.
INITIAL_THRESHOLD_VOXELS = 2.0
# The stiffness of association is measured on every this many frames and
# carried over between them (scan_to_map.carried_stiffness).
STIFFNESS_EVERY = 10
# A time gap this many times the last one (clouds skipped) starts from
# KISS-ICP's alignment, as the second cloud of a sequence does.
GAP = 1.5


def odometry_voxels(cfg: RegistrationConfig, cloud: Cloud):
    """
    Return (scan voxel, map voxel) in m.

    The map's voxel is the scan's extent over MAP_VOXELS_ACROSS, and at
    least NOISE_VOXELS times the points' typical standard deviation (the
    largest of each point's covariance, median): a voxel's mean stands for
    its surface only when the noise stays within the voxel (stereo depth,
    0.5 m at 5 m, would otherwise fill a shell of voxel centres).  The
    scan's voxel is half of it, or ``preprocess.voxel_size`` when set.
    """
    v = cfg.preprocess.voxel_size
    span = defaults.extent(cloud.points)
    cell = span / MAP_VOXELS_ACROSS if span > 0 else 1.0
    if len(cloud):
        some = cloud.select(np.arange(0, len(cloud),
                                      max(len(cloud) // 2000, 1)))
        covs = fill_covariances(some, cfg).covariances
        sd = float(np.sqrt(np.median(np.linalg.eigvalsh(covs)[:, 2])))
        cell = max(cell, NOISE_VOXELS * sd)
    if v is not None:
        return v, max(2.0 * v, cell)
    return 0.5 * cell, cell


class Odometry(Sweeps, MapFrames):
    """Scan-to-map odometry with a covariance per frame (module doc)."""

    def __init__(self, config: Optional[RegistrationConfig] = None,
                 sensor_to_base=None):
        """
        Set up an odometry; ``config.odometry`` and ``preprocess`` apply.

        :param sensor_to_base: the mount base <- sensor (SimilarityEstimate
            or 4x4); None: the sensor is the base.
        """
        self.config = config or RegistrationConfig()
        self.config.validate()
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
        # Poses odom <- sensor at each sweep's middle (module doc): the
        # accumulated covariance, the registration's; the motion between
        # the last two middles over dt (s); the shift middle -> stamp.
        self._pose = None
        self._registered = None
        self._motion = SimilarityEstimate(model=self.model)
        self._last_dt: Optional[float] = None
        self._back = SimilarityEstimate(model=self.model)
        self._last_stamp: Optional[int] = None
        self._last_mid = 0.0
        self._previous: Optional[MapRegistration] = None
        self._since_stiffness = STIFFNESS_EVERY
        # What the last accepted frame left for flush(): (its alignment if
        # a stiffness is due, else None; the scan, its pose, its index).
        self._pending = None
        self._start = None          # the first cloud, times, middle
        # Recent deviations of the motion from the prediction, (w, v) per
        # frame: the spread of a sweep's motion around the one deskewing
        # assumes.
        self._deviations = collections.deque(maxlen=DEVIATIONS)
        # Frame index -> (position, accumulated covariance) of the frames
        # whose voxels are in the map.
        self._history: Dict[int, tuple] = {}
        self._first_stamp: Optional[int] = None

    def register_frame(self, cloud: Cloud, timestamps=None,
                       prior: Optional[SimilarityEstimate] = None,
                       defer: bool = False) -> OdometryStep:
        """
        Register the next cloud of the sequence (module docstring).

        :param cloud: a Cloud in the sensor frame; its ``stamp`` (ns)
            orders the sequence and is the instant the pose refers to.
        :param timestamps: per-point times (N,), read by the rules of
            deskew.seconds; None: the cloud's time field, if any.
        :param prior: the base's motion ``previous <- current`` from
            another source, with its (7, 7) covariance of (w, t, s); all
            zero: as uncertain as the constant-velocity guess.
        :param defer: leave the frame's map update, and the stiffness
            measurement when one is due, for ``flush`` (the node runs it
            after its outputs are out); the next frame flushes first.
        :returns: OdometryStep.  A bad cloud or a registration that cannot
            run is a "failed" step; nothing is raised for them.
        """
        with single_blas_thread():      # see estimation/threads.py
            self.flush()                # the last frame's, if still due
            step = self._frame(cloud, timestamps, prior)
            if not defer:               # added to _begin's, if any
                step.timing["map"] = step.timing.get("map", 0.0) + \
                    self.flush()
            return step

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
                               f"looped or replayed?): restarted here")
        timing: Dict[str, float] = {}
        try:
            times = self._times(cloud, timestamps)
            mid = float(np.mean(times)) if spread(times) else 0.0
            moving = self._pose is not None
            scan = self._scan(cloud, times if moving else None, mid,
                              self._motion, self._last_dt, timing)
        except (RegistrationError, ValueError) as err:
            return self._failed(stamp, str(err))
        if not moving:
            step = self._first(scan, stamp, reasons, timing)
            self._start = (cloud, times, mid) if spread(times) else None
        else:
            dt = self._gap(stamp, mid, times)
            self._sweep = (cloud, times, mid)
            step = self._register(scan, stamp, mid, dt, prior, reasons,
                                  timing)
            if self._start is not None and step.status != "failed":
                step = self._restart(cloud, times, mid, stamp, prior,
                                     reasons, timing)
            self._start = None
        step.deskewed, step.reset = moving and spread(times), restarted
        step.timing["total"] = time.perf_counter() - t_start
        return step

    # -- stages ------------------------------------------------------------
    def _preprocess(self, cloud: Cloud, timing) -> Cloud:
        t0 = time.perf_counter()
        if self._cfg is None:
            cfg = self.config.model_copy(deep=True)
            cfg.estimation.model = self.model
            self._voxel, map_voxel = odometry_voxels(cfg, cloud)
            cfg.preprocess.voxel_size = self._voxel
            # A frame starts from its prediction: KISS-ICP's 2 m for its 1 m
            # map (the pair registration's 20th of the extent kept the first
            # pairs 5-20 m apart for dozens of frames); only KISS-ICP's start
            # without a known motion reaches as far (``_start_sigma``).
            cfg = defaults.derive(cfg, cloud)[0]
            self._start_sigma = defaults.length(cfg, "initial_threshold")
            self._cfg = defaults.with_length(
                cfg, "initial_threshold", INITIAL_THRESHOLD_VOXELS * map_voxel)
            self.map = LocalMap(map_voxel, MAX_POINTS_PER_VOXEL,
                                cfg.preprocess.max_range)
            self._front = KissFrontEnd(self._cfg)
        scan, idx = preprocess(cloud, self._cfg, self._voxel)
        timing["preprocess"] = time.perf_counter() - t0
        if len(scan) < 3:
            raise RegistrationError(f"the cloud has {len(scan)} points after "
                                    f"range filtering and downsampling")
        return scan, idx

    def _first(self, scan, stamp, reasons, timing) -> OdometryStep:
        self._pose = SimilarityEstimate(model=self.model)
        self._registered = SimilarityEstimate(model=self.model)
        self._back = SimilarityEstimate(model=self.model)
        self._insert(scan, self._pose, timing)
        self._last_stamp = self._first_stamp = stamp
        self._last_mid = 0.0
        return self._step(self._pose, SimilarityEstimate(model=self.model),
                          "suspect" if reasons else "ok", reasons, stamp,
                          None, timing)

    def _register(self, scan, stamp, mid, dt, prior, reasons, timing
                  ) -> OdometryStep:
        guess, guess_cov, source = self._prediction(dt, prior)
        if prior is None and (self._last_dt is None
                              or dt > GAP * self._last_dt):
            # No motion known yet, or clouds were skipped: KISS-ICP's
            # robust ICP against the map's means finds the basin first.
            t0 = time.perf_counter()
            guess = bare(self._front.align(
                scan.points, self.map.gaussians()[0], guess,
                max(self._start_sigma, self._front.sigma)), self.model)
            timing["kiss_icp"] = time.perf_counter() - t0
        carry = self._previous          # None: nothing measured yet
        try:
            aligned = align_to_map(scan, self.map, guess,
                                   3.0 * self._front.sigma, self._cfg,
                                   self._voxel)
            scan, aligned = self._redeskew(scan, aligned, dt, timing)
            reg = finish(aligned, carry)
        except RegistrationError as err:
            return self._failed(stamp, f"registration to the map: {err}")
        timing.update(reg.timing)
        est, status = reg.estimate, reg.status
        reasons = reasons + list(reg.reasons)
        radius = float(np.sqrt(np.mean(np.sum(scan.points ** 2, axis=1))))
        terms = pair_terms(reg, scan, self.map)
        shapes = degeneracy.local_shapes(scan.points, terms.source)
        weak = degeneracy.weak_directions(
            degeneracy.geometric_covariance(terms, est.rotation, shapes,
                                            self.model),
            est.covariance, guess_cov, radius, self.model)
        if len(weak):
            est = degeneracy.fuse(est, guess, guess_cov, weak)
            reasons += degeneracy.describe(weak, est.rotation, scan.frame_id,
                                           source)
        tau = scan.attributes.get("tau")
        if tau is not None and reg.stiffness is not None:
            # After the geometric test: the sweep's motion is no direction
            # the scene leaves free.
            est.covariance = est.covariance + self._deskew_covariance(
                terms, tau, dt, reg)
        if reasons and status == "ok":
            status = "suspect"
        if status == "failed":
            return self._step(bare(guess), SimilarityEstimate(
                model=self.model), status, reasons, stamp, reg, timing)
        self._since_stiffness = 0 if carry is None else \
            self._since_stiffness + 1
        self._previous = reg
        due = carry is not None and self._since_stiffness > STIFFNESS_EVERY
        return self._accept(scan, est, guess, stamp, mid, dt, reg, status,
                            reasons, timing, aligned if due else None)

    def _prediction(self, dt, prior):
        """Return (guess, its covariance, what it is) for this frame."""
        last = bare(self._pose)
        if prior is not None:
            prior = as_estimate(prior, "prior")
            move = self.extrinsic.inverse() @ prior @ self.extrinsic
            cov = move.covariance
            if not np.any(cov):
                cov = degeneracy.constant_velocity_covariance(dt)
            return bare(last @ bare(move, self.model)), cov, "prior"
        factor = dt / self._last_dt if self._last_dt else 1.0
        move = scaled_motion(self._motion, factor)
        return (bare(last @ move),
                degeneracy.constant_velocity_covariance(dt),
                "constant-velocity prediction")

    def _accept(self, scan, est, guess, stamp, mid, dt, reg, status,
                reasons, timing, due) -> OdometryStep:
        """
        Chain an accepted registration: threshold, motion, map (flush).

        ``due``: the alignment whose stiffness flush measures, or None.
        """
        self._front.update(guess, bare(est))
        self._deviations.append(np.concatenate(twist(bare(guess).inverse()
                                                     @ bare(est))))
        # The step between two independent registrations (the step's own
        # covariance); the pose's accumulated one from the map's frames.
        motion = self._registered.inverse() @ est
        self._pose = bare(est)
        self._pose.covariance = self._map_covariance(est, reg) + \
            est.covariance
        self._registered = est
        self._motion = bare(motion)
        back = over(self._motion, -mid, dt)
        # Outputs at the stamps: middle -> stamp shifts with zero covariance.
        step_out = self._back.inverse() @ motion @ back
        self._back = back
        self._last_stamp, self._last_mid, self._last_dt = stamp, mid, dt
        self._pending = (due, scan, est, self._record(est))
        return self._step(self._pose @ back, step_out, status, reasons,
                          stamp, reg, timing)

    # -- outputs -----------------------------------------------------------
    def _base(self, est: SimilarityEstimate) -> SimilarityEstimate:
        """Return ``E est E^-1``: a sensor pose or motion as the base's."""
        out = self.extrinsic @ est @ self.extrinsic.inverse()
        out.model = est.model
        return out

    def _step(self, pose, motion, status, reasons, stamp, reg, timing
              ) -> OdometryStep:
        return OdometryStep(self._base(pose), self._base(motion), status,
                            reasons, stamp, self.index, reg, timing)

    def _failed(self, stamp, reason: str) -> OdometryStep:
        pose = bare(self._pose @ self._back) if self._pose is not None else \
            SimilarityEstimate(model=self.model)
        return self._step(pose, SimilarityEstimate(model=self.model),
                          "failed", [reason], stamp, None, {})
