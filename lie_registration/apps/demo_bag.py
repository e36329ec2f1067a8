"""
The demo's data: one simulated street seen by a LiDAR and a stereo rig.

``write_demo_bag`` writes a rosbag2 bag (mcap) deterministically: pairs of
16-beam LiDAR scans of clouds/simulate.py's urban scene with range-bearing
covariances, 5 % spurious returns and, for some pairs, a target frame of
another scale; and pairs of stereo reconstructions (points triangulated from
noisy pixels with N&K Appendix A covariances) that differ by the rig's motion
and a scale.  Each pair is a cloud on ``/source/points`` and one on
``/target/points`` with one stamp, a pair per second of bag time, and its truth
``target = s R source + t`` as JSON on ``/demo/truth`` (``read_truth``).
The bag follows the output rule of clouds/outputs.py.
"""

import json
import math
from dataclasses import dataclass
from typing import List

import numpy as np

from lie_registration.clouds import simulate, stereo
from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation.estimate import SimilarityEstimate

DEMO_SEED = 2026
SCENE_SEED = 7
STAMP0_NS = 1_767_225_600 * 10 ** 9      # 2026-01-01T00:00:00Z
PERIOD_NS = 10 ** 9
SOURCE_DELAY_NS = 30_000_000
TARGET_DELAY_NS = 40_000_000
SOURCE_TOPIC = "/source/points"
TARGET_TOPIC = "/target/points"
TRUTH_TOPIC = "/demo/truth"
BAG_NAME = "lie_registration_demo"

# (source position, source yaw, target position, target yaw, scale):
# poses of the LiDAR (world_from_sensor, simulate.pose) along the street.
LIDAR_PAIRS = (
    ((-20.0, 0.3, 1.8), 0.00, (-18.5, 0.6, 1.8), 0.06, 1.0),
    ((-8.0, -0.5, 1.8), 0.02, (-6.0, -0.2, 1.85), -0.08, 1.0),
    ((4.0, 0.2, 1.8), 0.00, (5.5, 0.5, 1.8), 0.10, 1.1),
    ((16.0, 0.0, 1.8), -0.03, (17.2, -0.6, 1.75), 0.05, 0.9),
)
# (rig x, rig y, viewing direction (deg from the street axis), pitch (rad),
#  motion along the street (m), yaw change (rad), scale).
STEREO_PAIRS = (
    (2.0, 0.0, 45.0, 0.15, 0.7, 0.05, 0.8),
    (12.0, 3.0, 90.0, 0.15, 0.7, 0.05, 1.25),
    (2.0, 3.0, 45.0, 0.15, 0.7, -0.05, 1.0),
)

# Camera axes (x right, y down, z forward) in the LiDAR-style sensor
# frame of simulate.pose (x forward, y left, z up): sensor_from_camera.
_SENSOR_FROM_CAMERA = np.array([[0.0, 0.0, 1.0],
                                [-1.0, 0.0, 0.0],
                                [0.0, -1.0, 0.0]])


@dataclass
class StereoRig:
    """
    Two calibrated pinhole cameras, the right one ``baseline`` m to the right.

    The cloud frame is the left camera's (x right, y down, z forward).
    Pixel noise is isotropic Gaussian with ``sigma_px``; ``f0`` is the
    image scale constant of stereo.camera_matrix.
    """

    focal_px: float = 800.0
    baseline: float = 1.0
    sigma_px: float = 0.2
    width: int = 1280
    height: int = 720
    f0: float = 600.0
    min_depth: float = 1.5
    max_range: float = 25.0

    def cameras(self):
        """Return the 3x4 projection matrices (left, right), N&K Eq. (37)."""
        left = stereo.camera_matrix(np.eye(3), np.zeros(3),
                                    self.focal_px, self.f0)
        right = stereo.camera_matrix(np.eye(3), [self.baseline, 0, 0],
                                     self.focal_px, self.f0)
        return left, right

    def observe(self, scene, world_from_camera: np.ndarray,
                rng: np.random.Generator, frame_id: str) -> Cloud:
        """
        Return the triangulated cloud, with covariances, of one stereo shot.

        The visible surface points (rays cast from the left camera, as
        simulate.lidar_scan does, kept inside the image) are projected into
        both cameras, the image points get noise, and the points are
        triangulated optimally with their first-order covariances.
        """
        sensor = world_from_camera.copy()
        sensor[:3, :3] = world_from_camera[:3, :3] @ _SENSOR_FROM_CAMERA.T
        surface = simulate.lidar_scan(
            scene, sensor, rng, beams=40, azimuth_steps=1600,
            max_range=self.max_range, sigma_range=0.0, sigma_angle=0.0)
        pts = surface.points @ _SENSOR_FROM_CAMERA       # camera frame
        pts = pts[pts[:, 2] > self.min_depth]
        f, z = self.focal_px, pts[:, 2]
        left = f * pts[:, :2] / z[:, None]
        inside = ((np.abs(left[:, 0]) < self.width / 2)
                  & (np.abs(left[:, 1]) < self.height / 2))
        pts, left = pts[inside], left[inside]
        right = left - np.stack([f * self.baseline / pts[:, 2],
                                 np.zeros(len(pts))], axis=1)
        left = left + rng.normal(scale=self.sigma_px, size=left.shape)
        right = right + rng.normal(scale=self.sigma_px, size=right.shape)
        cam_left, cam_right = self.cameras()
        points = stereo.triangulate(cam_left, cam_right, left, right,
                                    self.f0)
        covs = stereo.stereo(points, cam_left, cam_right, self.sigma_px,
                             self.f0)
        return Cloud(points, covs, frame_id=frame_id,
                     covariance_kind="absolute")


@dataclass
class DemoPair:
    """One generated pair: clouds, truth (S_target_source) and stamps."""

    index: int
    kind: str                   # "lidar" or "stereo"
    label: str
    stamp_ns: int
    source: Cloud
    target: Cloud
    truth: SimilarityEstimate

    def truth_dict(self) -> dict:
        """Return the JSON of ``/demo/truth`` for this pair."""
        return {"index": self.index, "kind": self.kind, "label": self.label,
                "stamp_ns": self.stamp_ns,
                "source_frame": self.source.frame_id,
                "target_frame": self.target.frame_id,
                "source_points": len(self.source),
                "target_points": len(self.target),
                "rotation": self.truth.rotation.tolist(),
                "translation": self.truth.translation.tolist(),
                "scale": float(self.truth.scale)}


def _relative(world_from_source: np.ndarray, world_from_target: np.ndarray,
              scale: float) -> SimilarityEstimate:
    """Return S_target_source when the target frame is scaled by ``scale``."""
    rel = np.linalg.inv(world_from_target) @ world_from_source
    return SimilarityEstimate(rotation=rel[:3, :3],
                              translation=scale * rel[:3, 3], scale=scale)


def _camera_pose(x: float, y: float, view_deg: float, pitch: float,
                 yaw: float = 0.0) -> np.ndarray:
    """Return world_from_camera of a camera at height 1.5 m."""
    sensor = simulate.pose(math.radians(view_deg) + yaw, (x, y, 1.5),
                           pitch=pitch)
    sensor[:3, :3] = sensor[:3, :3] @ _SENSOR_FROM_CAMERA
    return sensor


def demo_pairs(seed: int = DEMO_SEED) -> List[DemoPair]:
    """Generate the demo's pairs (deterministic for a given seed)."""
    scene = simulate.urban_scene(SCENE_SEED)
    pairs = []
    for k, (src_xyz, src_yaw, tgt_xyz, tgt_yaw, scale) in enumerate(
            LIDAR_PAIRS):
        rng = np.random.default_rng([seed, k])
        a = simulate.pose(src_yaw, src_xyz)
        b = simulate.pose(tgt_yaw, tgt_xyz, roll=0.01)
        src = simulate.lidar_scan(scene, a, rng, outlier_fraction=0.05,
                                  frame_id="lidar_source")
        tgt = simulate.lidar_scan(scene, b, rng, outlier_fraction=0.05,
                                  frame_id="lidar_target")
        truth = _relative(a, b, scale)
        tgt = tgt.transformed(SimilarityEstimate(scale=scale))
        move = np.linalg.norm(np.subtract(tgt_xyz, src_xyz))
        label = (f"LiDAR scans {move:.1f} m, "
                 f"{math.degrees(abs(tgt_yaw - src_yaw)):.1f} deg apart"
                 + (f", target scaled {scale:g}" if scale != 1.0 else ""))
        pairs.append(("lidar", label, src, tgt, truth))
    rig = StereoRig()
    for k, (x, y, view, pitch, step, yaw, scale) in enumerate(
            STEREO_PAIRS, start=len(LIDAR_PAIRS)):
        rng = np.random.default_rng([seed, k])
        a = _camera_pose(x, y, view, pitch)
        b = _camera_pose(x + step, y, view, pitch, yaw)
        src = rig.observe(scene, a, rng, "stereo_source")
        tgt = rig.observe(scene, b, rng, "stereo_target")
        truth = _relative(a, b, scale)
        tgt = tgt.transformed(SimilarityEstimate(scale=scale))
        label = (f"stereo rig moved {step:.1f} m, "
                 f"{math.degrees(abs(yaw)):.1f} deg; reconstruction "
                 f"scale {scale:g}")
        pairs.append(("stereo", label, src, tgt, truth))
    out = []
    for k, (kind, label, src, tgt, truth) in enumerate(pairs):
        stamp = STAMP0_NS + (k + 1) * PERIOD_NS
        src.stamp = tgt.stamp = stamp
        out.append(DemoPair(k + 1, kind, label, stamp, src, tgt, truth))
    return out


def write_demo_bag(path, *, storage: str = "mcap", seed: int = DEMO_SEED,
                   overwrite: bool = False) -> List[DemoPair]:
    """
    Write the demo bag at ``path`` (a new rosbag2 directory); return the pairs.

    The bag appears only when complete (bags.AtomicBagWriter); an
    existing ``path`` is refused (OutputError) before any work unless
    ``overwrite``, and then replaced only if it is a bag.
    """
    from lie_registration.rosmsg.bags import (AtomicBagWriter, POINTCLOUD2,
                                              typestore)
    from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2

    store = typestore()
    cloud_class = store.types[POINTCLOUD2]
    string = "std_msgs/msg/String"
    with AtomicBagWriter(path, storage, overwrite=overwrite,
                         store=store) as out:
        pairs = demo_pairs(seed)
        out.set_custom_data("lie_registration.demo_seed", str(seed))
        for pair in pairs:
            text = json.dumps(pair.truth_dict())
            out.write(TRUTH_TOPIC, string, pair.stamp_ns,
                      store.types[string](data=text))
            for topic, cloud, delay in (
                    (SOURCE_TOPIC, pair.source, SOURCE_DELAY_NS),
                    (TARGET_TOPIC, pair.target, TARGET_DELAY_NS)):
                msg = to_pointcloud2(cloud, cloud_class, typestore=store)
                out.write(topic, POINTCLOUD2, pair.stamp_ns + delay, msg)
    return pairs


def read_truth(path) -> List[dict]:
    """Return the truth records of a demo bag (``/demo/truth``), by stamp."""
    from lie_registration.rosmsg.bags import iter_messages, open_reader

    reader = open_reader(path)
    try:
        records = [json.loads(msg.data) for _, _, msg
                   in iter_messages(reader, [TRUTH_TOPIC])]
    finally:
        reader.close()
    return sorted(records, key=lambda r: r["stamp_ns"])


def truth_estimate(record: dict) -> SimilarityEstimate:
    """Return the SimilarityEstimate of a truth record."""
    return SimilarityEstimate(rotation=np.asarray(record["rotation"]),
                              translation=np.asarray(record["translation"]),
                              scale=float(record["scale"]))
