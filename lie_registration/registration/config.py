"""
Registration configuration: typed sections, documented defaults and units.

``RegistrationConfig`` mirrors the node's ROS parameters 1:1: the parameter
``<section>.<field>`` (for example ``preprocess.voxel_size``) is the field
``config.<section>.<field>``.  Each field's metadata carries its description,
unit and valid range or choices; the node declares its parameters from it,
and ``validate`` gives the reason a value is refused.

YAML: the same file the node reads with ``--params-file``::

    /**:
      ros__parameters:
        preprocess:
          voxel_size: 1.0
        ...

(a node-name key instead of ``/**`` works too, and so does a bare mapping
of sections).  ``to_yaml`` writes that form, so the configuration actually
used can be written next to results and fed back to the node.
"""

import math
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Dict, Iterator, List, Optional, Tuple

import yaml

from lie_registration.errors import LieRegistrationError


class ConfigError(LieRegistrationError, ValueError):
    """A configuration value is refused; the message names it and says why."""


def _f(default, description: str, unit: str = "", lo=None, hi=None,
       choices: Optional[Tuple[str, ...]] = None, length: Optional[int] = None):
    # A list whose default is empty is optional: empty means "not given".
    meta = {"description": description, "unit": unit, "range": (lo, hi),
            "choices": choices, "length": length,
            "optional": isinstance(default, list) and not default}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class PreprocessConfig:
    """Range filtering and voxel downsampling of both clouds."""

    voxel_size: float = _f(
        0.0, "edge of the voxels both clouds are downsampled to for the ML "
        "stage; also the unit of the pair model's spread and of the pair "
        "distances; 0: derived from the target cloud (its extent / 300, at "
        "least twice its point spacing)", "m", 0.0, 100.0)
    min_range: float = _f(0.0, "points closer to the sensor origin are "
                          "dropped", "m", 0.0, 1e4)
    max_range: float = _f(100.0, "points farther from the sensor origin are "
                          "dropped (not with index correspondences; map or "
                          "geodetic coordinates: up to 1e8)", "m", 1e-3, 1e8)
    downsample: str = _f(
        "mean", "what a voxel keeps: mean (centroid, covariance sum V / n^2), "
        "first (the first point, KISS-ICP's rule) or nearest (the point "
        "nearest the centroid), the last two with their own covariance",
        choices=("mean", "first", "nearest"))


@dataclass
class CovarianceConfig:
    """Where point covariances come from when a cloud has none."""

    model: str = _f("range_bearing", "covariance model for clouds without "
                    "covariance fields", choices=(
                        "isotropic", "range_bearing", "rectified_stereo",
                        "surface"))
    kind: str = _f("absolute", "whether cloud covariances are absolute "
                   "(m^2) or normalized (known up to scale)",
                   choices=("absolute", "normalized"))
    sigma: float = _f(0.02, "isotropic model: standard deviation", "m",
                      1e-9, 1e3)
    sigma_range: float = _f(0.02, "range_bearing model: range standard "
                            "deviation", "m", 1e-9, 1e3)
    sigma_angle: float = _f(0.002, "range_bearing model: bearing standard "
                            "deviation", "rad", 1e-9, 1.0)
    origin: List[float] = _f([0.0, 0.0, 0.0], "range_bearing model: sensor "
                             "origin in the cloud frame", "m", -1e8, 1e8,
                             length=3)
    baseline: float = _f(0.12, "rectified_stereo model: baseline", "m",
                         1e-6, 1e3)
    focal_px: float = _f(600.0, "rectified_stereo model: focal length",
                         "px", 1e-3, 1e6)
    sigma_disparity: float = _f(0.5, "rectified_stereo model: disparity "
                                "standard deviation", "px", 1e-9, 1e3)
    sigma_px: float = _f(0.5, "rectified_stereo model: image coordinate "
                         "standard deviation", "px", 1e-9, 1e3)
    surface_k: int = _f(20, "surface model: neighbours per point", "",
                        3, 1000)

    def model_spec(self) -> Dict[str, Any]:
        """Return the covariance.model_from_config spec of the chosen model."""
        params = {
            "isotropic": {"sigma": self.sigma},
            "range_bearing": {"origin": list(self.origin),
                              "sigma_range": self.sigma_range,
                              "sigma_angle": self.sigma_angle},
            "rectified_stereo": {"baseline": self.baseline,
                                 "focal_px": self.focal_px,
                                 "sigma_disparity": self.sigma_disparity,
                                 "sigma_px": self.sigma_px},
            "surface": {"k": self.surface_k},
        }[self.model]
        return dict(params, model=self.model)


@dataclass
class CorrespondenceConfig:
    """Point pairs: KISS-ICP front end, nearest neighbours, gating."""

    method: str = _f("kiss-icp", "kiss-icp (find pairs) or index (clouds "
                     "of equal size, pair i with i)",
                     choices=("kiss-icp", "index"))
    kiss_voxel_size: float = _f(
        0.0, "voxel of the KISS-ICP map and of its source downsampling; 0: "
        "the larger of twice preprocess.voxel_size and a 40th of the "
        "target's extent",
        "m", 0.0, 100.0)
    initial_threshold: float = _f(
        0.0, "KISS-ICP adaptive threshold before any motion is seen; pairs "
        "farther than 3x the threshold are not formed; 0: the larger of 4 "
        "voxels and a 20th of the target's extent", "m",
        0.0, 1e3)
    min_motion_threshold: float = _f(
        0.0, "KISS-ICP: motions smaller than this do not update the "
        "threshold; 0: 0.2 voxels", "m", 0.0, 1e3)
    max_points_per_voxel: int = _f(20, "KISS-ICP voxel map capacity", "",
                                   1, 1000)
    kiss_max_iterations: int = _f(
        50, "KISS-ICP ICP iteration limit (a start that has not converged "
        "in 50 gains nothing from 450 more)", "", 1, 100000)
    kiss_convergence: float = _f(1e-4, "KISS-ICP ICP convergence "
                                 "criterion", "", 1e-12, 1.0)
    gating_probability: float = _f(
        0.99, "pairs whose Mahalanobis distance exceeds this chi-square "
        "(3 d.o.f.) quantile are rejected", "", 0.5, 0.999999)
    pair_model: str = _f(
        "surface", "error of a nearest-neighbour pair: surface (an offset "
        "along the local surface added to every point's covariance) or none "
        "(measurement covariances alone)", choices=("surface", "none"))
    pair_k: int = _f(10, "neighbours that define a point's local surface",
                     "", 3, 1000)
    surface_spread: float = _f(
        2.0, "standard deviation of the along-surface offset of a pair, per "
        "cloud, in voxels", "voxels", 0.0, 100.0)
    distance_floor: float = _f(
        2.0, "the pair distance shrinks with the residuals (3 RMS) but not "
        "below this many voxels", "voxels", 0.1, 1000.0)


@dataclass
class EstimationConfig:
    """The maximum-likelihood estimator (estimation/similarity.py)."""

    model: str = _f("similarity", "similarity (R, t, s), rigid (s = 1) or "
                    "rotation (t = 0, s = 1)",
                    choices=("similarity", "rigid", "rotation"))
    max_iterations: int = _f(100, "Levenberg-Marquardt iteration limit per "
                             "estimate", "", 1, 100000)
    ftol: float = _f(1e-10, "relative change of J that ends the iterations",
                     "", 0.0, 1.0)
    robust: bool = _f(
        False, "index correspondences: outliers among the given pairs "
        "(robust_similarity: consistency pruning, GNC, ML on the inliers)")
    noise_bound: float = _f(
        0.0, "robust estimates: largest Mahalanobis distance of an inlier "
        "pair (0: 4.03, chi-square 99.9 % for absolute covariances)", "",
        0.0, 1e6)


@dataclass
class OuterLoopConfig:
    """Re-association under the current estimate until stable."""

    initial: str = _f("identity", "start: identity, centroid (centroids "
                      "and spreads, for two scans of one whole object) or "
                      "global (FPFH feature matches and a robust estimate "
                      "with scale, no guess needed; see features.*)",
                      choices=("identity", "centroid", "global"))
    fallback: str = _f(
        "none", "global: when the verdict is failed (or no estimate could be "
        "made), register again from a global start and report that one",
        choices=("none", "global"))
    max_iterations: int = _f(50, "outer (associate + estimate) iteration "
                             "limit", "", 1, 10000)
    rotation_tolerance: float = _f(1e-4, "stop when the rotation changes "
                                   "less", "rad", 0.0, 1.0)
    translation_tolerance: float = _f(
        0.0, "stop when the translation changes less; 0: a hundredth of a "
        "voxel", "m", 0.0, 1e3)
    scale_tolerance: float = _f(1e-5, "stop when the scale changes less",
                                "", 0.0, 1.0)
    precision_tolerance: float = _f(
        1.0, "also stop when the estimate changes by less than this many "
        "of its standard deviations (given its pairs, a lower bound of the "
        "real ones): iterating further moves it less than its error",
        "sd", 0.0, 10.0)
    kiss_rounds: int = _f(
        4, "similarity model: KISS-ICP runs again on the rescaled source "
        "while the ML stage still changes the scale, at most this many "
        "times in all", "", 1, 100)
    round_iterations: int = _f(5, "outer iterations between KISS-ICP runs",
                               "", 1, 1000)
    rescale_threshold: float = _f(
        0.005, "relative scale change that sends the estimate back to "
        "KISS-ICP", "", 0.0, 1.0)
    threads: int = _f(0, "worker threads for KISS-ICP and KD-tree queries "
                      "(0: all cores)", "", 0, 256)


@dataclass
class FeaturesConfig:
    """Global start from FPFH feature matches (registration/features.py)."""

    voxel_size: float = _f(
        0.0, "voxel of the feature clouds, in target units (0: "
        "preprocess.voxel_size); the source's is divided by each scale "
        "hypothesis", "m", 0.0, 100.0)
    normal_radius: float = _f(2.0, "normals from neighbours within this "
                              "many voxels", "voxels", 0.5, 100.0)
    feature_radius: float = _f(5.0, "FPFH histograms over neighbours within "
                               "this many voxels", "voxels", 0.5, 100.0)
    max_neighbours: int = _f(100, "FPFH: at most this many neighbours",
                             "", 5, 10000)
    mutual: bool = _f(True, "keep a feature match only when it is the "
                      "nearest both ways")
    ratio: float = _f(1.0, "keep a match when its nearest descriptor is "
                      "nearer than this times the second (Lowe; 1: off)",
                      "", 0.1, 1.0)
    max_matches: int = _f(3000, "at most this many matches (best ratio "
                          "first) enter the robust estimate", "", 10, 100000)
    match_sigma: float = _f(
        0.5, "standard deviation of a match's position (two independent "
        "samplings of one surface), added to both clouds' covariances",
        "voxels", 0.0, 100.0)
    scale_hypotheses: int = _f(
        2, "similarity: source features at scale prior * factor^k, k up to "
        "this many steps each way (prior: ratio of the clouds' spreads)",
        "", 0, 20)
    scale_factor: float = _f(1.25, "ratio between scale hypotheses", "",
                             1.01, 4.0)


@dataclass
class NodeConfig:
    """ROS node behaviour (ros/registration_node.py, rosmsg/session.py)."""

    mode: str = _f("pair", "pair: register source/points to target/points; "
                   "sequential: each points cloud to the previous one",
                   choices=("pair", "sequential"))
    queue_size: int = _f(10, "approximate-time queue length per topic", "",
                         1, 10000)
    slop: float = _f(0.05, "largest stamp difference of a pair", "s", 0.0,
                     3600.0)
    reliable: bool = _f(False, "subscribe with reliable QoS instead of "
                        "sensor-data (best effort)")
    publish_tf: bool = _f(True, "pair mode: broadcast target <- source on "
                          "/tf (tf2_ros, or the tf2_msgs make venv builds)")
    publish_aligned: bool = _f(False, "publish the source cloud mapped into "
                               "the target frame on ~/aligned")
    odom_frame: str = _f(
        "odom_lidar", "sequential mode: parent frame of the odometry (the "
        "base frame's pose at the first cloud); not odom, which wheel "
        "odometry or an EKF publishes")
    worker_queue: int = _f(2, "pairs waiting for the registration worker; "
                           "newest win, older ones are dropped and counted",
                           "", 1, 1000)
    queue_megabytes: float = _f(
        256.0, "largest total size of the clouds waiting to be paired; "
        "beyond it the oldest are dropped and counted", "MB", 1.0, 1e5)
    diagnostics_period: float = _f(
        1.0, "period of the steady /diagnostics status with the counters "
        "(each pair also gets its own)", "s", 0.05, 3600.0)
    base_frame: str = _f("", "sequential mode: the frame whose motion every "
                         "output gives, child of odom_frame (empty: the "
                         "cloud's frame); its mount comes from tf (tf2_ros) "
                         "or else from sensor_to_base")
    sensor_to_base: List[float] = _f(
        [], "sequential mode: pose of the sensor in base_frame, x y z qx qy "
        "qz qw (m, unit quaternion), where tf2_ros is not importable; empty: "
        "not given", "", -1e8, 1e8, length=7)
    publish_odom_tf: bool = _f(True, "sequential mode: broadcast "
                               "odom_frame -> base_frame on /tf")
    invert_odom_tf: bool = _f(
        False, "sequential mode: broadcast base_frame -> odom_frame instead "
        "(for a base that already has a parent, e.g. from an EKF)")
    prior_frame: str = _f(
        "", "sequential mode: a frame whose tf to base_frame (e.g. an EKF's "
        "odom) gives the motion prior between clouds (needs tf2_ros); empty: "
        "constant velocity")
    publish_extrinsic_tf: bool = _f(
        False, "sequential mode: broadcast sensor_to_base on /tf_static "
        "(base_frame -> cloud frame), for set-ups without "
        "robot_state_publisher")


@dataclass
class OdometryConfig:
    """Sequential mode: each cloud registered to a local map (odometry.py)."""

    model: str = _f(
        "rigid", "what each frame estimates: rigid (LiDAR) or similarity "
        "(visual and monocular clouds whose scale drifts; the accumulated "
        "scale goes on ~/scale)", choices=("rigid", "similarity"))
    deskew: bool = _f(
        True, "correct the motion during a sweep from per-point times (field "
        "t, time, timestamp or offset_time) with the constant-velocity "
        "motion; clouds without times are registered as they are")


# Lengths whose default 0 means "derived from the cloud"
# (registration/defaults.py).
AUTO = ("preprocess.voxel_size", "correspondence.kiss_voxel_size",
        "correspondence.initial_threshold",
        "correspondence.min_motion_threshold", "outer.translation_tolerance")

SECTIONS = ("preprocess", "covariance", "correspondence", "estimation",
            "outer", "features", "odometry", "node")


@dataclass
class RegistrationConfig:
    """All settings, in sections named as the ROS parameters' prefixes."""

    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    covariance: CovarianceConfig = field(default_factory=CovarianceConfig)
    correspondence: CorrespondenceConfig = field(
        default_factory=CorrespondenceConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    outer: OuterLoopConfig = field(default_factory=OuterLoopConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    node: NodeConfig = field(default_factory=NodeConfig)

    # -- introspection -------------------------------------------------
    def parameters(self) -> Iterator[Tuple[str, Any, dict]]:
        """Yield (ROS parameter name, value, metadata) for every field."""
        for sec in SECTIONS:
            part = getattr(self, sec)
            for f in fields(part):
                yield f"{sec}.{f.name}", getattr(part, f.name), dict(
                    f.metadata, type=f.type)

    def flat(self) -> Dict[str, Any]:
        """Return {"section.field": value} (the node's parameter table)."""
        return {name: value for name, value, _ in self.parameters()}

    def to_dict(self) -> Dict[str, Dict[str, Any]]:
        """Return the nested {section: {field: value}} form."""
        out: Dict[str, Dict[str, Any]] = {}
        for name, value, _ in self.parameters():
            sec, key = name.split(".", 1)
            out.setdefault(sec, {})[key] = (list(value) if isinstance(
                value, list) else value)
        return out

    # -- construction --------------------------------------------------
    @classmethod
    def from_dict(cls, values: Dict[str, Any]) -> "RegistrationConfig":
        """
        Build from nested sections or flat "section.field" names.

        Unknown names and invalid values raise ConfigError.
        """
        cfg = cls()
        for name, value in _flatten(values).items():
            cfg.set(name, value)
        cfg.validate()
        return cfg

    @classmethod
    def from_yaml(cls, path, node_name: Optional[str] = None
                  ) -> "RegistrationConfig":
        """Read a ROS 2 parameter file (``/**: ros__parameters:``)."""
        try:
            with open(path) as f:
                doc = yaml.safe_load(f)
        except OSError as err:
            raise ConfigError(f"{path}: cannot read: {err}") from None
        except yaml.YAMLError as err:
            raise ConfigError(f"{path}: not valid YAML: {err}") from None
        return cls.from_dict(_ros_parameters(doc or {}, path, node_name))

    def to_yaml(self, path=None, node_name: str = "/**",
                comments: bool = True) -> str:
        """
        Return (and write, when path is given) the parameter file.

        With ``comments`` every parameter is preceded by its description
        and unit, as in config/registration.yaml.
        """
        lines = [f"{node_name}:", "  ros__parameters:"]
        for name, value, meta in self.parameters():
            sec, key = name.split(".", 1)
            if key == fields(getattr(self, sec))[0].name:
                lines.append(f"    {sec}:")
            if comments:
                unit = f" [{meta['unit']}]" if meta.get("unit") else ""
                lines.append(f"      # {meta['description']}{unit}")
            text = yaml.safe_dump(value, default_flow_style=True)
            text = text.replace("\n...\n", "").strip()
            lines.append(f"      {key}: {text}")
        out = "\n".join(lines) + "\n"
        if path is not None:
            with open(path, "w") as f:
                f.write(out)
        return out

    # -- single values -------------------------------------------------
    def get(self, name: str) -> Any:
        """Return the value of ``section.field``."""
        self.metadata(name)
        sec, key = name.split(".", 1)
        return getattr(getattr(self, sec), key)

    def set(self, name: str, value: Any) -> None:
        """Set ``section.field`` after checking type and range."""
        meta = self.metadata(name)
        sec, key = name.split(".", 1)
        setattr(getattr(self, sec), key, check_value(name, value, meta))

    def metadata(self, name: str) -> dict:
        """Return the metadata of one parameter; ConfigError if unknown."""
        sec, _, key = name.partition(".")
        part = getattr(self, sec, None) if sec in SECTIONS else None
        if part is None or not is_dataclass(part):
            raise ConfigError(f"unknown parameter {name!r} (sections: "
                              f"{', '.join(SECTIONS)})")
        for f in fields(part):
            if f.name == key:
                return dict(f.metadata, type=f.type)
        raise ConfigError(f"unknown parameter {name!r}; {sec} has "
                          f"{', '.join(x.name for x in fields(part))}")

    def validate(self) -> None:
        """Check every value and the relations between them."""
        for name, value, meta in self.parameters():
            check_value(name, value, meta)
        q = self.node.sensor_to_base[3:]
        norm = math.sqrt(sum(v * v for v in q))
        if q and abs(norm - 1.0) > 1e-3:
            raise ConfigError(
                f"node.sensor_to_base: the quaternion {q} has norm {norm:.9g}"
                f", not 1 (within 1e-3)")
        if self.preprocess.min_range >= self.preprocess.max_range:
            raise ConfigError(
                f"preprocess.min_range ({self.preprocess.min_range}) must be "
                f"below preprocess.max_range ({self.preprocess.max_range})")


def check_value(name: str, value: Any, meta: dict) -> Any:
    """Return value coerced to the field's type, or raise ConfigError."""
    typ = meta["type"]
    if typ in (float, "float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        value = float(value)
        if value != value:
            raise ConfigError(f"{name} must not be NaN")
    elif typ in (int, "int"):
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(f"{name} must be an integer, got "
                                  f"{value!r}")
    elif typ in (bool, "bool"):
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
    elif typ in (str, "str"):
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}")
    else:  # a list of numbers
        if (not isinstance(value, (list, tuple))
                or not all(isinstance(v, (int, float))
                           and not isinstance(v, bool) for v in value)):
            raise ConfigError(f"{name} must be a list of numbers, got "
                              f"{value!r}")
        value = [float(v) for v in value]
        empty = meta.get("optional") and not value
        if meta.get("length") and len(value) != meta["length"] and not empty:
            raise ConfigError(f"{name} must have {meta['length']} values"
                              + (" (or none)" if meta.get("optional")
                                 else "") + f", got {len(value)}")
        for k, v in enumerate(value):
            if not math.isfinite(v):
                raise ConfigError(f"{name}[{k}] must be finite, got {v!r}")
    choices = meta.get("choices")
    if choices and value not in choices:
        raise ConfigError(f"{name} must be one of {', '.join(choices)}; got "
                          f"{value!r}")
    lo, hi = meta.get("range", (None, None))
    if lo is not None and isinstance(value, list):
        for k, v in enumerate(value):
            if not lo <= v <= hi:
                unit = f" {meta['unit']}" if meta.get("unit") else ""
                raise ConfigError(f"{name}[{k}] = {v!r} is out of range "
                                  f"[{lo}, {hi}]{unit}")
    if lo is not None and isinstance(value, (int, float)):
        if not lo <= value <= hi:
            unit = f" {meta['unit']}" if meta.get("unit") else ""
            raise ConfigError(f"{name} = {value!r} is out of range "
                              f"[{lo}, {hi}]{unit}")
    return value


def _flatten(values: Dict[str, Any], prefix: str = "") -> Dict[str, Any]:
    out = {}
    if not isinstance(values, dict):
        raise ConfigError(f"expected a mapping of parameters, got "
                          f"{type(values).__name__}")
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def _ros_parameters(doc: dict, path, node_name: Optional[str]) -> dict:
    """Pick the ros__parameters block for this node out of a params file."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    blocks = {k: v for k, v in doc.items()
              if isinstance(v, dict) and "ros__parameters" in v}
    if not blocks:
        return doc          # a bare mapping of sections
    merged: Dict[str, Any] = {}
    for key in ("/**", node_name, f"/{node_name}" if node_name else None):
        if key in blocks:
            merged.update(_flatten(blocks[key]["ros__parameters"]))
    if not merged and len(blocks) == 1:
        merged = _flatten(next(iter(blocks.values()))["ros__parameters"])
    # ROS parameters of the node that are not ours (use_sim_time, qos...).
    return {k: v for k, v in merged.items()
            if k.split(".", 1)[0] in SECTIONS}
