"""
The demo: a generated bag through the node, over DDS, and a table of results.

``make demo`` / ``lie-registration demo`` / ``python -m
lie_registration.apps.demo``:

1. ``write_demo_bag`` generates a rosbag2 bag (mcap) deterministically
   (fixed seeds, nothing downloaded): one simulated street (simulate.py's
   urban scene) seen by

   * a 16-beam spinning LiDAR: ``LIDAR_PAIRS`` pairs of scans from two
     poses each, range-bearing noise with its covariances as the clouds'
     ``cov_*`` fields, 5 % spurious returns, and the target scan expressed
     in a frame of another scale for some pairs (a map in other units, or
     a drifted scale): truth ``target = s R source + t``;
   * a calibrated stereo rig (two cameras, ``StereoRig``): the scene's
     points are projected into both images, the pixels get Gaussian
     noise, and the points are triangulated optimally
     (stereo.triangulate) with their first-order covariances
     (stereo.stereo, N&K Appendix A): strongly anisotropic, long
     along the viewing ray.  The two reconstructions of each pair differ
     by the rig's motion and by a scale, as two monocular-like
     reconstructions do.

   Each pair is a cloud on ``/source/points`` and one on
   ``/target/points`` with the same header stamp, one pair per second of
   bag time, received 30 ms and 40 ms after the stamp; the truth of each
   pair is a JSON std_msgs/String on ``/demo/truth`` (``read_truth``).
2. ``run_demo`` starts RegistrationNode in this process with the default
   parameters (but a worker queue that holds every pair, so that a slow
   machine drops none), replays the bag into it through DDS (ros/replay.py),
   collects its outputs and prints, per pair, the estimated against the
   true rotation, translation and scale, sigma_hat and the node's latency
   (from the completing cloud's arrival to the outputs).
3. Then the GPS example (examples/gps_istanbul.py: N&K's Table 2).

DDS stays on this machine: the demo sets ROS_AUTOMATIC_DISCOVERY_RANGE
to LOCALHOST (and a ROS_DOMAIN_ID of its own when none is set) before it
creates its rclpy context.
"""

import argparse
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

from lie_registration.clouds import simulate, stereo
from lie_registration.estimation import so3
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

    The bag appears only when complete (bag.AtomicBagWriter).
    """
    from lie_registration.rosmsg.bags import (AtomicBagWriter, POINTCLOUD2,
                                              typestore)
    from lie_registration.rosmsg.pointcloud2 import to_pointcloud2

    store = typestore()
    cloud_class = store.types[POINTCLOUD2]
    string = "std_msgs/msg/String"
    pairs = demo_pairs(seed)
    with AtomicBagWriter(path, storage, overwrite=overwrite,
                         store=store) as out:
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


# ---------------------------------------------------------------------------
# Comparison and the table
# ---------------------------------------------------------------------------

def errors(estimate: SimilarityEstimate, truth: SimilarityEstimate) -> dict:
    """Return rotation (deg), translation (m) and scale errors."""
    angle = so3.axis_angle(estimate.rotation.T @ truth.rotation)[1]
    return {"rotation_deg": math.degrees(angle),
            "translation_m": float(np.linalg.norm(
                estimate.translation - truth.translation)),
            "scale": float(estimate.scale - truth.scale)}


def _vec(v) -> str:
    return "[" + " ".join(f"{x:+8.4f}" for x in v) + "]"


# (title, unit, width) of the table's columns after "# sensor row".
_COLUMNS = (("rotation", "(deg)", 9), ("translation", "(m)", 29),
            ("scale", "", 9), ("rot err", "(deg)", 8),
            ("trans err", "(mm)", 9), ("scale err", "", 9),
            ("sigma_hat", "", 9), ("latency", "(ms)", 8))


def _row(lead: str, cells: Sequence[str]) -> str:
    return lead + "  ".join(
        f"{c:^{w}}" if title == "translation" else f"{c:>{w}}"
        for c, (title, _, w) in zip(cells, _COLUMNS))


def format_table(truth: Sequence[dict], results: dict) -> str:
    """
    Return the per-pair table: estimate vs truth, errors, sigma_hat, latency.

    ``results`` maps a stamp to (SimilarityEstimate, diagnostics values).
    Two rows per pair: the node's estimate with its errors, then the truth
    with the pair's description.
    """
    lead = f"{'#':>2}  {'sensor':6}  {'':4}  "
    lines = [_row(lead, [c[0] for c in _COLUMNS]),
             _row(" " * len(lead), [c[1] for c in _COLUMNS])]
    lines.append("-" * len(lines[0]))
    for rec in truth:
        true = truth_estimate(rec)
        got = results.get(rec["stamp_ns"])
        first = f"{rec['index']:>2}  {rec['kind']:6}  {'est':4}  "
        if got is None:
            lines.append(first + "no output (the pair failed or was "
                         "dropped)")
        else:
            est, diag = got
            err = errors(est, true)
            lines.append(_row(first, [
                f"{math.degrees(so3.axis_angle(est.rotation)[1]):.4f}",
                _vec(est.translation), f"{est.scale:.6f}",
                f"{err['rotation_deg']:.4f}",
                f"{1e3 * err['translation_m']:.1f}",
                f"{err['scale']:+.1e}", diag.get("sigma_hat", "?"),
                diag.get("latency_ms", "?")]))
        lines.append(_row(f"{'':2}  {'':6}  {'true':4}  ", [
            f"{math.degrees(so3.axis_angle(true.rotation)[1]):.4f}",
            _vec(true.translation), f"{true.scale:.6f}"])
            + "  " + rec["label"])
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# Running it
# ---------------------------------------------------------------------------

def isolate_dds() -> None:
    """Keep DDS discovery on this machine (before any rclpy context)."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_STATIC_PEERS"] = ""
    os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 1))


def gps_example() -> Optional[Path]:
    """Return examples/gps_istanbul.py of the source tree, if present."""
    path = Path(__file__).resolve().parents[2] / "examples" / "gps_istanbul.py"
    return path if path.is_file() else None


def run_gps_example(out=None) -> bool:
    """Run the GPS Istanbul example's main(); False if it is not there."""
    import contextlib
    import importlib.util

    out = out or sys.stdout
    path = gps_example()
    if path is None:
        print("(examples/gps_istanbul.py is not installed with the package; "
              "run it from a source checkout)", file=out)
        return False
    spec = importlib.util.spec_from_file_location("gps_istanbul", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with contextlib.redirect_stdout(out):
        module.main()
    return True


def run_demo(bag: Optional[str] = None, *, rate: float = 1.0,
             gps: bool = True, generate_only: bool = False,
             out=None) -> int:
    """
    Generate the bag, run the node on it through DDS, print the table.

    ``bag``: where to write (and keep) the demo bag; default a temporary
    directory that is removed at the end.  Returns the exit status: 0
    when every pair came out of the node.  ``out``: where to print
    (default sys.stdout).
    """
    out = out or sys.stdout
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="lie_registration_demo_") as tmp:
        path = Path(bag) if bag else Path(tmp) / BAG_NAME
        pairs = write_demo_bag(path, overwrite=bool(bag))
        size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
        kinds = {k: sum(p.kind == k for p in pairs)
                 for k in ("lidar", "stereo")}
        print(f"demo bag: {path} ({size / 1e6:.1f} MB, {len(pairs)} pairs: "
              f"{kinds['lidar']} LiDAR, {kinds['stereo']} stereo; "
              f"generated in {time.perf_counter() - t_start:.1f} s)",
              file=out)
        if generate_only:
            return 0
        isolate_dds()
        from lie_registration.registration.config import RegistrationConfig
        from lie_registration.ros.online import replay_through_node

        # The defaults, except that a slow machine must not drop pairs
        # while the first registration warms up (newest pairs win).
        config = RegistrationConfig()
        config.set("node.worker_queue", max(2, len(pairs)))
        print(f"registration_node (default parameters, node.worker_queue="
              f"{config.node.worker_queue}) <- bag_replay at rate {rate:g}, "
              f"through DDS ...", file=out, flush=True)
        t_run = time.perf_counter()
        run = replay_through_node(path, config, rate=rate,
                                  expected=len(pairs))
        truth = read_truth(path)
    results = {o.stamp_ns: (o.estimate(), o.diagnostics)
               for o in run.outputs}
    print(f"{len(run.outputs)} of {len(pairs)} pairs registered in "
          f"{time.perf_counter() - t_run:.1f} s ({run.replay.messages} "
          f"clouds replayed)\n", file=out)
    print(format_table(truth, results), file=out)
    print("rotation: the angle of R; rot err: the angle of R_est^T R_true; "
          "trans err: |t_est - t_true|;\nsigma_hat: sqrt(2 J / (3N - 7)), "
          "the residuals against their modelled covariances (1: as "
          "modelled);\nlatency: from the arrival of the pair's second cloud "
          "to the outputs, in the node.\n", file=out, flush=True)
    for err in run.errors:
        print(f"node error: {err.get('error', err)}", file=out)
    if gps:
        run_gps_example(out)
    print(f"\ndemo finished in {time.perf_counter() - t_start:.1f} s",
          file=out)
    return 0 if len(results) == len(pairs) else 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the demo's options to ``parser``."""
    parser.add_argument("--bag", metavar="PATH",
                        help="write the demo bag here and keep it (replaced "
                        "if it exists; default: a temporary directory)")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="replay speed factor (default 1)")
    parser.add_argument("--generate-only", action="store_true",
                        help="only write the bag (with --bag), e.g. for "
                        "ros2 bag play or lie-registration bag")
    parser.add_argument("--no-gps", dest="gps", action="store_false",
                        help="skip the GPS Istanbul example")


def run_from_args(args) -> int:
    """Run the demo from parsed ``add_arguments`` options."""
    if args.generate_only and not args.bag:
        raise ValueError("--generate-only needs --bag PATH")
    if not args.rate > 0:
        raise ValueError(f"--rate must be > 0, got {args.rate}")
    return run_demo(args.bag, rate=args.rate, gps=args.gps,
                    generate_only=args.generate_only)


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``python -m lie_registration.apps.demo`` (make demo)."""
    parser = argparse.ArgumentParser(
        prog="python -m lie_registration.apps.demo",
        description="Generate the demo bag, run the node on it through DDS "
        "and print estimated against true transforms; then the GPS example.")
    add_arguments(parser)
    args = parser.parse_args(argv)
    from lie_registration.rosmsg.bags import BagError
    try:
        return run_from_args(args)
    except (BagError, ValueError) as err:
        print(f"demo: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
