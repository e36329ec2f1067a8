#!/usr/bin/env python3
"""
Registration you can trust: verdict, uncertainty, scale, accuracy (issue 10).

Studies on clouds nobody here shaped for the algorithm, every source and
target sampled and noised independently (never the same points moved):

* ``basin``: rotations 5-90 deg about random axes, translations up to half
  the extent, scales 0.7-2 (log-uniform), from the identity start with the
  default configuration, on an object (Open3D primitives, 0.35 m), a room
  (6 x 5 x 2.7 m with furniture), the simulated street and the KITTI pair.
  A result is right when rotation < 2 deg, translation < 2 % of the extent
  and scale < 1 %.  Targets: >= 95 % of wrong results not "ok", <= 5 % of
  right results "failed".
* ``calibration``: >= 100 Monte Carlo trials per cloud kind (the street
  scanned with 16 and with 64 beams) with a fixed true transform and a
  new sampling and noise each trial: the median
  Mahalanobis d^2 of the error under ``estimate.covariance`` (7 dof) and
  under the node's PoseWithCovariance (6 dof, ROS order) against the
  chi-square median (target: within [0.5, 2] x).
* ``scale``: the median scale error at noise 1 % of the extent for
  s in {0.7, 1, 1.3, 2} (target |median| <= 0.1 %).
* ``accuracy``: median rotation and translation errors beside Open3D GICP on
  the same inputs (same voxel, same start), s = 1, and the room with 1 cm
  noise under default parameters (target <= 5 mm).
* ``scans`` (trust_scans.py) and ``mixed`` (trust_mixed.py): scale on
  range scans, accuracy at defaults on mixed shapes beside Open3D GICP.

Every run's evidence is kept in benchmarks/results/bench_trust_<study>.json
so that the verdict's thresholds can be studied offline.  ``--quick`` is a
smoke run; ``--runs N`` sets the runs per kind.
"""

import json
import os
import sys
import time

import numpy as np
from scipy.stats import chi2
from threadpoolctl import threadpool_limits

import harness
import trust_mixed
import trust_report
import trust_scans

from lie_registration.apps.datasets import shared_data_dir
from lie_registration.clouds import meshes, simulate
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.files import read_cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import (register,
                                                    RegistrationError)
from lie_registration.rosmsg.messages import pose_covariance, ROS_ORDER

KINDS = ("object", "indoor", "street", "kitti")
# The simulated street kinds and their scanners' beams (calibration: the
# 64-beam street draws the 16-beam one's poses).
STREETS = {"street": 16, "street64": 64}
RIGHT = {"rotation_deg": 2.0, "translation": 0.02, "scale": 0.01}


# -- scenes ------------------------------------------------------------------

class Kitti:
    """The KITTI pair of ../shared/data and its reference transform."""

    def __init__(self):
        """Read the pair once."""
        d = os.path.join(shared_data_dir(), "kitti_pair")
        self.source = Cloud(read_cloud(os.path.join(d, "source.ply")).points)
        self.target = Cloud(read_cloud(os.path.join(d, "target.ply")).points)
        self.reference = SimilarityEstimate.from_matrix(
            np.loadtxt(os.path.join(d, "T_target_source.txt")))
        self.extent = float(np.linalg.norm(np.ptp(self.target.points, 0)))


def street_pair(rng, seed: int, beams: int = 16):
    """Two simulated scans of one street (16 beams), poses 1-2 m apart."""
    yaw = rng.uniform(-0.1, 0.1)
    tgt_pose = simulate.pose(yaw, (rng.uniform(1.0, 2.0),
                                   rng.uniform(-0.4, 0.4), 1.8),
                             roll=rng.uniform(-0.01, 0.01))
    src_pose = simulate.pose(rng.uniform(-0.05, 0.05),
                             (rng.uniform(-0.3, 0.3), 0.0, 1.8))
    src, tgt, truth = simulate.lidar_pair(seed, source_pose=src_pose,
                                          target_pose=tgt_pose,
                                          outlier_fraction=0.05, beams=beams)
    return src, tgt, truth


def make_case(kind: str, rng, truth_motion: SimilarityEstimate,
              noise: float, kitti: Kitti = None, seed: int = 0,
              n_points: int = 30000, keep_covariances: bool = False):
    """
    Return (source, target, truth, extent, start).

    Mesh kinds: two independent noisy samplings (``noise`` of the extent),
    the source in the frame ``truth_motion`` maps into the target's; the
    start is the identity.  Street and KITTI: two scans in their own sensor
    frames (their covariance model needs the sensor at the origin, so the
    points are not moved), and the start is off from their truth by
    ``truth_motion``: ``start = truth o truth_motion^-1``.  Covariances are
    dropped: the pipeline's model gives them, as for a user's clouds
    without covariance fields; ``keep_covariances`` keeps the mesh clouds'
    own (each in its own units, as two sensors of different scale give).
    """
    if kind in meshes.KINDS:
        mesh = _MESHES.setdefault(kind, meshes.mesh(kind))
        src, tgt = meshes.mesh_pair(kind, truth_motion, rng,
                                    n_points=n_points, noise=noise,
                                    mesh_=mesh)
        extent = meshes.extent(mesh)
        if not keep_covariances:
            src, tgt = Cloud(src.points), Cloud(tgt.points)
        return src, tgt, truth_motion, extent, SimilarityEstimate()
    if kind in STREETS:
        src, tgt, truth = street_pair(rng, seed, STREETS[kind])
        src, tgt = Cloud(src.points), Cloud(tgt.points)
        extent = 100.0
    else:
        src, tgt, truth = kitti.source, kitti.target, kitti.reference
        extent = kitti.extent
    return src, tgt, truth, extent, truth @ truth_motion.inverse()


_MESHES = {}


def random_motion(rng, extent: float) -> SimilarityEstimate:
    """Draw the basin test's similarity: 5-90 deg, half the extent, 0.7-2."""
    angle = np.radians(rng.uniform(5.0, 90.0))
    shift = rng.uniform(0.0, 0.5) * extent
    scale = float(np.exp(rng.uniform(np.log(0.7), np.log(2.0))))
    return meshes.similarity_at(rng, angle, shift, scale)


def errors(est: SimilarityEstimate, truth: SimilarityEstimate,
           extent: float) -> dict:
    """Rotation (deg), translation (fraction of extent), scale errors."""
    return {"rotation_deg": float(np.degrees(so3.angle(
                est.rotation @ truth.rotation.T))),
            "translation": float(np.linalg.norm(
                est.translation - truth.translation) / extent),
            "scale": float(abs(est.scale / truth.scale - 1.0))}


def is_right(err: dict) -> bool:
    """Whether an error is within the basin test's tolerances."""
    return all(err[k] < RIGHT[k] for k in RIGHT)


def error_vector(est: SimilarityEstimate, truth: SimilarityEstimate):
    """(w, t, s) with R_true = exp([w]x) R_est (the covariance's order)."""
    return np.concatenate([so3.log(truth.rotation @ est.rotation.T),
                           truth.translation - est.translation,
                           [truth.scale - est.scale]])


def config_for(kind: str, noise: float, extent: float) -> RegistrationConfig:
    """Return the default configuration; mesh clouds get their true noise."""
    cfg = RegistrationConfig()
    if kind in meshes.KINDS:
        cfg.covariance.model = "isotropic"
        cfg.covariance.sigma = max(noise * extent, 1e-6)
        cfg.preprocess.max_range = 1e4
    return cfg


def run(kind, source, target, truth, extent, cfg, initial=None):
    """Register and return a record (errors, status, evidence, time)."""
    t0 = time.perf_counter()
    try:
        res = register(source, target, cfg, initial=initial)
    except RegistrationError as err:
        return {"kind": kind, "status": "error", "reasons": [str(err)],
                "right": False, "seconds": time.perf_counter() - t0}
    err = errors(res.estimate, truth, extent)
    return {"kind": kind, "status": res.status, "reasons": res.reasons,
            "evidence": res.evidence, "errors": err, "right": is_right(err),
            "converged": bool(res.converged),
            "seconds": time.perf_counter() - t0, "result": res}


# -- studies -----------------------------------------------------------------

def basin(runs: int, kitti: Kitti, seed: int = 100) -> dict:
    """Run the basin test (module doc)."""
    records = []
    for kind in KINDS:
        rng = np.random.default_rng(seed + KINDS.index(kind))
        for i in range(runs):
            noise = 0.003
            ext = (meshes.extent(_MESHES.setdefault(kind, meshes.mesh(kind)))
                   if kind in meshes.KINDS else
                   (100.0 if kind == "street" else kitti.extent))
            motion = random_motion(rng, ext)
            src, tgt, truth, ext, start = make_case(kind, rng, motion,
                                                    noise, kitti, seed=i)
            rec = run(kind, src, tgt, truth, ext,
                      config_for(kind, noise, ext), initial=start)
            rec.pop("result", None)
            rec["motion"] = {"angle_deg": float(np.degrees(so3.angle(
                motion.rotation))), "scale": motion.scale}
            records.append(rec)
            print(f"{kind:7s} {i:3d} {rec['status']:8s} right={rec['right']}"
                  f" {rec.get('errors', '')}", flush=True)
    return {"records": records, "summary": trust_report.basin_summary(
        records, KINDS)}


def calibration(runs: int, kitti: Kitti, seed: int = 200) -> dict:
    """Monte Carlo of the reported covariances (module doc)."""
    out = {}
    for kind in ("object", "indoor", "street", "street64"):
        rng = np.random.default_rng(seed + KINDS.index(
            "street" if kind in STREETS else kind))
        noise = 0.003
        ext = (meshes.extent(_MESHES.setdefault(kind, meshes.mesh(kind)))
               if kind in meshes.KINDS else 100.0)
        motion = meshes.similarity_at(rng, np.radians(5.0), 0.02 * ext,
                                      1.0)
        d7, d6, dg, rows = [], [], [], []
        for i in range(runs):
            src, tgt, truth, ext, _ = make_case(kind, rng, motion, noise,
                                                kitti, seed=1000 + i)
            rec = run(kind, src, tgt, truth, ext,
                      config_for(kind, noise, ext))
            if "result" not in rec:
                continue
            est = rec["result"].estimate
            e = error_vector(est, truth)
            cov = est.covariance
            free = np.flatnonzero(np.diag(cov) > 0)
            d7.append(float(e[free] @ np.linalg.solve(
                cov[np.ix_(free, free)], e[free])))
            e6 = e[ROS_ORDER]
            d6.append(float(e6 @ np.linalg.solve(pose_covariance(est), e6)))
            given = rec["result"].covariance_given_pairs[np.ix_(free, free)]
            dg.append(float(e[free] @ np.linalg.solve(given, e[free])))
            rows.append({"d2": d7[-1], "d2_pose": d6[-1],
                         "d2_given_pairs": dg[-1], "error": e.tolist(),
                         "sd": np.sqrt(np.diag(cov)).tolist(),
                         "errors": rec["errors"], "status": rec["status"]})
            print(f"{kind:7s} {i:3d} d2 {d7[-1]:7.2f} pose {d6[-1]:7.2f} "
                  f"{rec['status']}", flush=True)
        p = len(free)
        out[kind] = {"runs": len(d7), "dof": p,
                     "median_d2": float(np.median(d7)),
                     "chi2_median": float(chi2.median(p)),
                     "median_d2_pose": float(np.median(d6)),
                     "median_d2_given_pairs": float(np.median(dg)),
                     "chi2_median_pose": float(chi2.median(6)),
                     "axes": trust_report.axes(rows), "rows": rows}
    return out


def scale_study(runs: int, seed: int = 300) -> dict:
    """Median scale error at noise 1 % of the extent (module doc)."""
    out = {}
    for kind in meshes.KINDS:
        ext = meshes.extent(_MESHES.setdefault(kind, meshes.mesh(kind)))
        for s in (0.7, 1.0, 1.3, 2.0):
            rng = np.random.default_rng(seed + int(100 * s))
            errs = []
            for i in range(runs):
                motion = meshes.similarity_at(rng, np.radians(5.0),
                                              0.02 * ext, s)
                # Each cloud with its own covariances: a model of one
                # sigma for both would be wrong by s for one of them.
                src, tgt, truth, _, _ = make_case(kind, rng, motion, 0.01,
                                                  keep_covariances=True)
                rec = run(kind, src, tgt, truth, ext,
                          config_for(kind, 0.01, ext))
                if "result" in rec:
                    errs.append(rec["result"].estimate.scale / s - 1.0)
            out[f"{kind} s={s}"] = {"runs": len(errs),
                                    "median": float(np.median(errs)),
                                    "mad": float(np.median(np.abs(
                                        np.array(errs)
                                        - np.median(errs))))}
            print(f"{kind} s={s}: median scale error "
                  f"{100 * out[f'{kind} s={s}']['median']:+.3f} %",
                  flush=True)
    return out


def open3d_gicp(source: Cloud, target: Cloud, voxel: float):
    """Open3D's generalized ICP on voxel-downsampled clouds, identity start."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        source.points)).voxel_down_sample(voxel)
    pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        target.points)).voxel_down_sample(voxel)
    res = reg.registration_generalized_icp(
        ps, pt, 3.0 * voxel, np.eye(4),
        reg.TransformationEstimationForGeneralizedICP(),
        reg.ICPConvergenceCriteria(max_iteration=100, relative_fitness=1e-7,
                                   relative_rmse=1e-7))
    return SimilarityEstimate.from_matrix(res.transformation)


def accuracy(runs: int, kitti: Kitti, seed: int = 400) -> dict:
    """Ours beside Open3D GICP, same inputs and voxel, s = 1 (module doc)."""
    out = {}
    for kind in KINDS:
        rng = np.random.default_rng(seed + KINDS.index(kind))
        noise = 0.003
        rows = {"ours": [], "open3d_gicp": []}
        for i in range(runs if kind != "kitti" else 1):
            ext = (meshes.extent(_MESHES.setdefault(kind, meshes.mesh(kind)))
                   if kind in meshes.KINDS else 100.0)
            motion = meshes.similarity_at(rng, np.radians(3.0),
                                          0.01 * ext, 1.0)
            src, tgt, truth, ext, _ = make_case(kind, rng, motion, noise,
                                                kitti, seed=2000 + i)
            cfg = config_for(kind, noise, ext)
            cfg.estimation.model = "rigid"
            rec = run(kind, src, tgt, truth, ext, cfg)
            if "result" not in rec:
                continue
            voxel = rec["result"].config.preprocess.voxel_size
            rows["ours"].append(rec["errors"])
            g = open3d_gicp(src, tgt, voxel)
            rows["open3d_gicp"].append(errors(g, truth, ext))
        out[kind] = {m: {"rotation_deg": float(np.median(
            [r["rotation_deg"] for r in v])), "translation": float(np.median(
                [r["translation"] for r in v])), "runs": len(v)}
            for m, v in rows.items()}
        out[kind]["extent"] = ext
        print(kind, json.dumps(out[kind]), flush=True)
    # The mesh scene: a room, 30k points, 1 cm noise, defaults.
    rng = np.random.default_rng(seed)
    errs = []
    for i in range(runs):
        motion = meshes.similarity_at(rng, np.radians(10.0), 0.4, 1.0)
        ext = meshes.extent(_MESHES.setdefault("indoor",
                                               meshes.mesh("indoor")))
        src, tgt, truth, _, _ = make_case("indoor", rng, motion,
                                          0.01 / ext)
        res = register(src, tgt)
        errs.append(float(np.linalg.norm(res.estimate.translation
                                         - truth.translation)))
    out["room_1cm_defaults_translation_m"] = float(np.median(errs))
    print("room, 1 cm noise, defaults: median translation error "
          f"{1e3 * np.median(errs):.2f} mm", flush=True)
    return out


def main(argv=None) -> int:
    """Run the studies; print, write and publish each one's table."""
    parser = harness.arguments(__doc__.split("\n")[1])
    parser.add_argument("studies", nargs="*",
                        default=["basin", "calibration", "scale", "accuracy"])
    parser.add_argument("--runs", type=int, default=None)
    parser.add_argument("--seed", type=int, default=500,
                        help="basin seed (100 chose the verdict's "
                        "thresholds; the default 500 checks them)")
    args = parser.parse_args(argv)
    kitti = Kitti()
    defaults = {"basin": 50, "calibration": 100, "scale": 20, "accuracy": 10,
                "scans": 12, "mixed": 10}
    studies = {"basin": lambda n: basin(n, kitti, seed=args.seed),
               "calibration": lambda n: calibration(n, kitti),
               "scale": scale_study, "accuracy": lambda n: accuracy(n, kitti),
               "scans": trust_scans.scans, "mixed": trust_mixed.mixed}
    for study in args.studies:
        runs = args.runs or (2 if args.quick else defaults[study])
        load = harness.load_average()
        with threadpool_limits(1):
            t0 = time.perf_counter()
            data = studies[study](runs)
        table = {**trust_report.TABLES, "scans": trust_scans.scans_table,
                 "mixed": trust_mixed.mixed_table}[study]
        text = f"{runs} runs a kind, load average {load:.1f}.\n\n" + \
            table(data)
        harness.report(f"bench_trust_{study}", args, {
            "study": study, "runs": runs,
            "seconds": time.perf_counter() - t0, "data": data}, text,
            f"Trust: {study}", "accuracy.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
