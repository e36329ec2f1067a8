"""
Registration configuration: the parameters people set, in six sections.

``RegistrationConfig`` holds what a user chooses about a registration:
which points count (``preprocess``), where covariances come from when a
cloud has none (``covariance``), how pairs are found (``correspondence``),
what is estimated (``estimation``) and how it starts (``outer``); in
sequence, what each frame estimates (``odometry``).  Field
``config.<section>.<field>`` is the ROS parameter ``<section>.<field>``
(the node adds its own ``node.*``: rosmsg/node_config.py); each is
declared once below with its default, range, unit and description, which
``--help``, the node's parameter descriptors and the YAML writer read
(parameters.py).  ``None`` (``auto`` in YAML and ROS) is derived from the
data: the voxel from the target cloud (defaults.py), the threads from the
machine.

Everything else is a named constant beside the code that uses it; a name
that was a parameter before is refused with a line saying where it went
(``RETIRED``).  Parameter files: parameter_files.py.
"""

from typing import Any, Dict, Literal

from pydantic import Field, PrivateAttr

from lie_registration.registration.errors import ConfigError
from lie_registration.registration.parameters import (AutoCount, AutoNumber,
                                                      Flag, Number,
                                                      Parameters,
                                                      retired, Section,
                                                      unit, vector)
from lie_registration.registration.parameters import retired_fixed as _fixed

# The longest length a setting in metres can need (voxels and distances
# derived from a cloud of continental extent, geodetic coordinates).
LONGEST = 1e7

__all__ = ["ConfigError", "RegistrationConfig", "LONGEST"]


class PreprocessConfig(Section):
    """Range filtering and voxel downsampling of both clouds."""

    voxel_size: AutoNumber = Field(
        None, gt=0.0, le=LONGEST, json_schema_extra=unit("m"),
        description="edge of the voxels both clouds are downsampled to for "
        "the ML stage; also the unit of the pair model's spread and of the "
        "pair distances; auto: derived from the target cloud (its extent / "
        "300, at least twice its point spacing)")
    min_range: Number = Field(
        0.0, ge=0.0, le=1e4, json_schema_extra=unit("m"),
        description="points closer to the sensor origin are dropped")
    max_range: Number = Field(
        100.0, ge=1e-3, le=1e8, json_schema_extra=unit("m"),
        description="points farther from the sensor origin are dropped (not "
        "with index correspondences; map or geodetic coordinates: up to 1e8)")


class CovarianceConfig(Section):
    """Where point covariances come from when a cloud has none."""

    model: Literal["isotropic", "range_bearing", "surface"] = Field(
        "range_bearing", description="covariance model for clouds without "
        "covariance fields (stereo clouds get theirs from disparity_node)")
    kind: Literal["absolute", "normalized"] = Field(
        "absolute", description="whether cloud covariances are absolute "
        "(m^2) or normalized (known up to scale)")
    sigma: Number = Field(
        0.02, ge=1e-9, le=1e3, json_schema_extra=unit("m"),
        description="the sensor's noise: range_bearing model: standard "
        "deviation along the ray; isotropic model: in every direction")
    sigma_angle: Number = Field(
        0.002, ge=1e-9, le=1.0, json_schema_extra=unit("rad"),
        description="range_bearing model: bearing standard deviation")
    origin: vector(3, -1e8, 1e8) = Field(
        default_factory=lambda: [0.0, 0.0, 0.0], json_schema_extra=unit("m"),
        description="range_bearing model: sensor origin in the cloud frame")

    def model_spec(self) -> Dict[str, Any]:
        """Return the covariance.model_from_config spec of the chosen model."""
        params = {
            "isotropic": {"sigma": self.sigma},
            "range_bearing": {"origin": list(self.origin),
                              "sigma_range": self.sigma,
                              "sigma_angle": self.sigma_angle},
            "surface": {},
        }[self.model]
        return dict(params, model=self.model)


class CorrespondenceConfig(Section):
    """Point pairs: found (KISS-ICP start, nearest neighbours) or given."""

    method: Literal["kiss-icp", "index"] = Field(
        "kiss-icp", description="kiss-icp (find pairs) or index (clouds of "
        "equal size, pair i with i)")


class EstimationConfig(Section):
    """What the maximum-likelihood estimator estimates."""

    model: Literal["similarity", "rigid", "rotation"] = Field(
        "similarity", description="similarity (R, t, s), rigid (s = 1) or "
        "rotation (t = 0, s = 1)")
    robust: Flag = Field(
        False, description="index correspondences: outliers among the given "
        "pairs (robust_similarity: consistency pruning, GNC, ML on the "
        "inliers)")


class OuterLoopConfig(Section):
    """How the registration starts, falls back, and how many threads."""

    initial: Literal["identity", "centroid", "global"] = Field(
        "identity", description="start: identity, centroid (centroids and "
        "spreads, for two scans of one whole object) or global (FPFH "
        "feature matches and a robust estimate with scale, no guess needed)")
    fallback: Literal["none", "global"] = Field(
        "global", description="global: when the verdict is failed (or no "
        "estimate could be made), register again from a global start and "
        "report that one; none: report the failure (the node's default: a "
        "stream does not wait for a global start unless asked)")
    threads: AutoCount = Field(
        None, ge=1, le=256, description="worker threads for KISS-ICP and "
        "KD-tree queries (auto: all cores)")


class OdometryConfig(Section):
    """Sequential mode: each cloud registered to a local map (odometry.py)."""

    model: Literal["rigid", "similarity"] = Field(
        "rigid", description="what each frame estimates: rigid (LiDAR) or "
        "similarity (visual and monocular clouds whose scale drifts; the "
        "accumulated scale goes on ~/scale)")


_CORR, _LOOP, _FEAT = ("registration/correspondence.py",
                       "registration/loop.py", "registration/features.py")
_DERIVED = ("derived from the target cloud and the voxel in "
            "registration/defaults.py")
_STEREO = ("stereo clouds get their covariances from disparity_node (baseline "
           "and focal length from CameraInfo), or in Python from "
           "clouds.covariance.rectified_stereo")
# Former parameters: name -> the one line that refuses it.
RETIRED = {name: text for name, text in [
    ("preprocess.downsample", _fixed("preprocess.downsample", "DOWNSAMPLE",
                                     "mean", "registration/preprocess.py")),
    ("covariance.sigma_range", "covariance.sigma_range is now "
     "covariance.sigma (the range_bearing model's range noise)"),
    *[(f"covariance.{k}", retired(f"covariance.{k}", _STEREO))
      for k in ("baseline", "focal_px", "sigma_disparity", "sigma_px")],
    ("covariance.surface_k", retired(
        "covariance.surface_k", "the surface model takes k = 20 neighbours "
        "(the default of clouds.covariance.surface)")),
    *[(f"correspondence.{k}", retired(f"correspondence.{k}", _DERIVED))
      for k in ("kiss_voxel_size", "initial_threshold",
                "min_motion_threshold")],
    *[(f"correspondence.{k}", _fixed(f"correspondence.{k}", c, v, _CORR))
      for k, c, v in (
          ("max_points_per_voxel", "MAX_POINTS_PER_VOXEL", 20),
          ("kiss_max_iterations", "KISS_MAX_ITERATIONS", 50),
          ("kiss_convergence", "KISS_CONVERGENCE", 1e-4),
          ("gating_probability", "GATING_PROBABILITY", 0.99),
          ("pair_model", "PAIR_MODEL", "surface"),
          ("pair_k", "PAIR_K", 10),
          ("surface_spread", "SURFACE_SPREAD", 2.0))],
    ("correspondence.distance_floor", _fixed(
        "correspondence.distance_floor", "DISTANCE_FLOOR", 2.0, _LOOP)),
    ("estimation.max_iterations", _fixed(
        "estimation.max_iterations", "MAX_ITERATIONS", 100,
        "estimation/similarity.py")),
    ("estimation.ftol", _fixed("estimation.ftol", "FTOL", 1e-10,
                               "estimation/similarity.py")),
    ("estimation.noise_bound", retired(
        "estimation.noise_bound", "estimation.robust bounds inliers by "
        "chi-square on absolute covariances; for another bound call "
        "robust_similarity(..., noise_bound=...)")),
    *[(f"outer.{k}", _fixed(f"outer.{k}", c, v, _LOOP)) for k, c, v in (
        ("max_iterations", "OUTER_ITERATIONS", 50),
        ("rotation_tolerance", "ROTATION_TOLERANCE", 1e-4),
        ("translation_tolerance", "TRANSLATION_TOLERANCE", 0.01),
        ("scale_tolerance", "SCALE_TOLERANCE", 1e-5),
        ("precision_tolerance", "PRECISION_TOLERANCE", 1.0),
        ("kiss_rounds", "KISS_ROUNDS", 4),
        ("round_iterations", "ROUND_ITERATIONS", 5),
        ("rescale_threshold", "RESCALE_THRESHOLD", 0.005))],
    ("features.voxel_size", retired(
        "features.voxel_size", "the feature voxel is a FEATURE_ACROSS-th "
        "of the target's extent, at least preprocess.voxel_size "
        "(registration/features.py)")),
    *[(f"features.{k}", _fixed(f"features.{k}", c, v, _FEAT))
      for k, c, v in (
          ("normal_radius", "NORMAL_RADIUS", 2.0),
          ("feature_radius", "FEATURE_RADIUS", 5.0),
          ("max_neighbours", "MAX_NEIGHBOURS", 100),
          ("mutual", "MUTUAL", True),
          ("ratio", "RATIO", 1.0),
          ("max_matches", "MAX_MATCHES", 3000),
          ("match_sigma", "MATCH_SIGMA", 0.25),
          ("scale_hypotheses", "SCALE_HYPOTHESES", 2),
          ("scale_factor", "SCALE_FACTOR", 1.25))],
]}


class RegistrationConfig(Parameters):
    """All settings of register(), in sections named as the ROS prefixes."""

    RETIRED = RETIRED

    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig)
    covariance: CovarianceConfig = Field(default_factory=CovarianceConfig)
    correspondence: CorrespondenceConfig = Field(
        default_factory=CorrespondenceConfig)
    estimation: EstimationConfig = Field(default_factory=EstimationConfig)
    outer: OuterLoopConfig = Field(default_factory=OuterLoopConfig)
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)

    # Lengths derived from the target cloud for one registration (KISS-ICP's
    # map voxel and thresholds, defaults.derive): not parameters.
    _lengths: Dict[str, float] = PrivateAttr(default_factory=dict)

    def relations(self) -> None:
        """min_range must stay below max_range."""
        p = self.preprocess
        if p.min_range >= p.max_range:
            raise ConfigError(
                f"preprocess.min_range ({p.min_range}) must be below "
                f"preprocess.max_range ({p.max_range})")
