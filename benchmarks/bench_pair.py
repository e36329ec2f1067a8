#!/usr/bin/env python3
"""
Pair registration: this pipeline beside small_gicp, Open3D and KISS-ICP.

Every method gets the same raw points, the same downsampling voxel, the
same thread count and the same identity start, in one process:

* ``ours rigid`` / ``ours similarity``: ``pipeline.register`` with
  ``preprocess.voxel_size`` = the voxel and everything else at its default
  (KISS-ICP front end, surface pair model, ML estimate).  Clouds without
  covariances (KITTI) get them from the default range_bearing model;
* ``small_gicp GICP``: ``small_gicp.align`` (its own voxel grid, k = 10
  covariances, KD-tree; peers.small_gicp_gicp);
* ``Open3D GICP``: ``registration_generalized_icp`` on voxel-downsampled
  clouds with k = 20 neighbourhood covariances (peers.open3d_icp);
* ``Open3D ICP+scale``: point-to-point ICP with
  ``TransformationEstimationPointToPoint(with_scaling=True)``;
* ``KISS-ICP``: KISS-ICP alone (``correspondence.KissFrontEnd``, its
  voxel hash map and robust point-to-point ICP, map voxel = the voxel).

Cases: the KITTI pair in ../shared/data/kitti_pair against its reference
``T_target_source`` (voxel 0.5 m and 0.25 m), and synthetic urban scans
(``simulate.lidar_pair``: 16 beams, range noise 0.05 m, bearing noise
0.002 rad, so the noise is range-dominated near the sensor and lateral
far from it, 10 % outliers) from a random pose per seed; with scale
changes s != 1 for the scale-capable methods only.

Metrics (harness.pose_errors): rotation error (angle of R_est R_ref^T,
deg), translation error (m), relative scale error, wall time end to end
from numpy points (median of warm repeats, methods interleaved so machine
noise hits all alike).  Synthetic: mean / median / max over seeds and the
success rate (rotation < 0.01 rad, translation < 0.1 m and, for a method
that estimates scale, |s_est / s - 1| < 1e-3).  The pair-model ablation
(surface vs none) reports sigma_hat (noise_level) and the Mahalanobis
distance d^2 of the 7-vector error (w, t, s) under est.covariance (and
under covariance_absolute = H^-1): an honest covariance gives d^2 below
the chi-square 95 % quantile for p free parameters in about 95 % of cases.
"""

import os
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import numpy as np

import harness
import pair_report
import peers
from lie_registration.clouds import simulate
from lie_registration.clouds.cloud import Cloud
from lie_registration.registration import defaults, prepared
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import KissFrontEnd
from lie_registration.registration.pipeline import register
from lie_registration.estimation.checks import MODELS
from lie_registration.estimation.estimate import SimilarityEstimate

SUCCESS = {"rotation_deg": float(np.degrees(0.01)), "translation_m": 0.1,
           "scale_rel": 1e-3}
MAX_DISTANCE, ITERATIONS = 1.0, 50      # the ICP peers' limits
SIGMA_RANGE, SIGMA_ANGLE, OUTLIERS = 0.05, 0.002, 0.1   # synthetic scans
GROUPS = ("kitti", "synthetic s=1", "synthetic s!=1")


@dataclass
class Case:
    """One registration problem with its reference S_target_source."""

    name: str
    group: str                  # one of GROUPS
    source: Cloud
    target: Cloud
    truth: SimilarityEstimate
    seed: Optional[int] = None


@dataclass
class Method:
    """A registration method: run(source, target) -> (estimate, extra)."""

    name: str
    run: Callable
    scale_capable: bool
    threads: str                # how the thread count reaches it
    params: dict = field(default_factory=dict)


# -- methods -----------------------------------------------------------------

def _ours(model: str, pair_model: str, voxel: float, threads: int) -> Method:
    cfg = RegistrationConfig()
    cfg.preprocess.voxel_size = voxel
    cfg.estimation.model = model
    cfg.outer.threads = threads
    cfg.validate()

    def run(source: Cloud, target: Cloud):
        kept, prepared.PAIR_MODEL = prepared.PAIR_MODEL, pair_model
        try:
            result = register(source, target, cfg)
        finally:
            prepared.PAIR_MODEL = kept
        return result.estimate, {
            "num_inliers": int(result.num_inliers),
            "num_source": int(result.num_source),
            "outer_iterations": int(result.outer_iterations),
            "converged": bool(result.converged),
            "timing": {k: float(v) for k, v in result.timing.items()}}

    suffix = "" if pair_model == "surface" else ", pairs: none"
    return Method(f"ours {model}{suffix}", run, model == "similarity",
                  "outer.threads (KISS-ICP, KD-tree queries)",
                  {"config": cfg.to_dict(), "pair_model": pair_model})


def _kiss(voxel: float, threads: int) -> Method:
    cfg = RegistrationConfig()
    cfg.preprocess.voxel_size = voxel
    cfg.outer.threads = threads
    cfg.validate()

    def run(source: Cloud, target: Cloud):
        # KISS-ICP's map voxel at the voxel, its thresholds as derived.
        derived = defaults.with_length(defaults.derive(cfg, target)[0],
                                       "kiss_voxel_size", voxel)
        front = KissFrontEnd(derived)
        return front.align(source.points, target.points,
                           SimilarityEstimate()), {}

    return Method("KISS-ICP", run, False, "max_num_threads",
                  {"kiss_voxel_size": voxel})


def methods(voxel: float, threads: int) -> List[Method]:
    """Return every method at one voxel, ablation variants included."""
    sg = peers.small_gicp_gicp(voxel, threads, MAX_DISTANCE, ITERATIONS)
    gicp, icp = (peers.open3d_icp(kind, voxel, MAX_DISTANCE, ITERATIONS)
                 for kind in ("gicp", "icp_scale"))
    omp = "ignored (no argument; OpenMP, OMP_NUM_THREADS)"
    return [*(_ours(model, pairs, voxel, threads)
              for pairs in ("surface", "none")
              for model in ("rigid", "similarity")),
            Method("small_gicp GICP", sg, False, "num_threads", sg.params),
            Method("Open3D GICP", gicp, False, omp, gicp.params),
            Method("Open3D ICP+scale", icp, True, omp, icp.params),
            _kiss(voxel, threads)]


# -- cases -------------------------------------------------------------------

def kitti_case() -> Optional[Case]:
    """Return the KITTI pair with its reference transform (None: no data)."""
    kitti = harness.kitti_pair()
    if kitti is None:
        return None
    source, target, ref = kitti
    return Case("kitti", "kitti", source, target,
                SimilarityEstimate.from_matrix(ref))


def synthetic_case(seed: int, scale: float) -> Case:
    """Return two scans of one urban scene from a seeded random motion."""
    rng = np.random.default_rng(10_000 + seed)
    target_pose = simulate.pose(
        yaw=rng.uniform(-0.08, 0.08),
        xyz=(rng.uniform(0.5, 2.0), rng.uniform(-0.3, 0.3), 1.8),
        roll=rng.uniform(-0.01, 0.01), pitch=rng.uniform(-0.01, 0.01))
    source, target, truth = simulate.lidar_pair(
        seed, scale=scale, target_pose=target_pose,
        sigma_range=SIGMA_RANGE, sigma_angle=SIGMA_ANGLE,
        outlier_fraction=OUTLIERS)
    group = "synthetic s=1" if scale == 1.0 else "synthetic s!=1"
    return Case(f"seed {seed}, s={scale:g}", group, source, target, truth,
                seed)


# -- metrics -----------------------------------------------------------------

def coverage(est: SimilarityEstimate, e7: np.ndarray) -> dict:
    """Return sigma_hat and d^2 of the error under the reported covariances."""
    free = list(MODELS[est.model])
    return {"noise_level": float(est.noise_level), "dof": len(free),
            "d2": harness.mahalanobis2(e7, est.covariance, free),
            "d2_absolute": harness.mahalanobis2(
                e7, est.covariance_absolute, free)}


def success(row: dict, scale_capable: bool) -> bool:
    """Return whether one result meets the success thresholds."""
    if not row["ok"]:
        return False
    good = (row["rotation_deg"] < SUCCESS["rotation_deg"]
            and row["translation_m"] < SUCCESS["translation_m"])
    if scale_capable:
        good = good and abs(row["scale_rel"]) < SUCCESS["scale_rel"]
    return bool(good)


# -- running -----------------------------------------------------------------

def _call(method: Method, case: Case):
    try:
        est, extra = method.run(case.source, case.target)
    except Exception as err:        # a failing method is a result too
        return None, {"error": f"{type(err).__name__}: {err}"}
    if est is None:
        return None, dict(extra, error="not a similarity transform")
    return est, extra


def run_case(case: Case, chosen: List[Method], repeats: int,
             voxel: float) -> List[dict]:
    """Run every method on one case: a warm-up, then timed interleaved."""
    rows = {}
    for m in chosen:
        est, extra = _call(m, case)
        row = {"case": case.name, "group": case.group, "seed": case.seed,
               "voxel": voxel, "method": m.name, "true_scale":
               float(case.truth.scale), "ok": est is not None,
               "extra": extra}
        if est is not None:
            e7 = harness.error_vector(est, case.truth)
            row.update(harness.pose_errors(est, case.truth), error7=e7,
                       matrix=est.matrix())
            if m.name.startswith("ours"):
                row.update(coverage(est, e7))
        row["success"] = success(row, m.scale_capable)
        rows[m.name] = row
    timings = harness.compare(
        {m.name: lambda m=m: _call(m, case) for m in chosen
         if rows[m.name]["ok"]}, repeats, warmup=0)
    for row in rows.values():
        t = timings.get(row["method"])
        row["times"] = t.wall if t else []
        row["cpu_times"] = t.cpu if t else []
        row["time"] = t.median if t else float("nan")
    return list(rows.values())


def _stats(values) -> dict:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=float)
    if not len(v):
        return {"mean": None, "median": None, "max": None}
    return {"mean": float(v.mean()), "median": float(np.median(v)),
            "max": float(v.max())}


def summarize(rows: List[dict], by_scale: bool = False) -> List[dict]:
    """Aggregate rows per (group, voxel, method[, true scale]) over seeds."""
    def key(r):
        return (r["group"], r["voxel"], r["method"],
                r["true_scale"] if by_scale else None)
    out = []
    keys = []
    for r in rows:
        if key(r) not in keys:
            keys.append(key(r))
    for k in keys:
        sel = [r for r in rows if key(r) == k]
        ok = [r for r in sel if r["ok"]]
        s = {"group": k[0], "voxel": k[1], "method": k[2],
             "true_scale": k[3], "cases": len(sel),
             "failed": len(sel) - len(ok),
             "success_rate": float(np.mean([r["success"] for r in sel])),
             "rotation_deg": _stats([r["rotation_deg"] for r in ok]),
             "translation_m": _stats([r["translation_m"] for r in ok]),
             "scale_rel": _stats([abs(r["scale_rel"]) for r in ok]),
             "time": _stats([r["time"] for r in ok])}
        if ok and "noise_level" in ok[0]:
            s["noise_level"] = _stats([r["noise_level"] for r in ok])
            for d2 in ("d2", "d2_absolute"):
                s[d2] = harness.d2_summary([r[d2] for r in ok],
                                           ok[0]["dof"])
        out.append(s)
    return out


def _header(args, num_synthetic: int) -> str:
    """Return the summary of the configuration above the tables."""
    return (
        f"{os.cpu_count()} CPUs, {args.threads} threads per method, "
        f"identity start. Ours: RegistrationConfig defaults with "
        f"preprocess.voxel_size = voxel, outer.threads = {args.threads}. "
        f"ICP peers: max correspondence distance {MAX_DISTANCE:g} m, "
        f"{ITERATIONS} iterations; KISS-ICP: map voxel = voxel. "
        f"Synthetic: {num_synthetic} pairs, sigma_range {SIGMA_RANGE:g} m,"
        f" sigma_angle {SIGMA_ANGLE:g} rad, {OUTLIERS:.0%} outliers, voxel "
        f"{args.voxel:g} m; success: rot < {SUCCESS['rotation_deg']:.3g} "
        f"deg, t < {SUCCESS['translation_m']:g} m, |s_est/s - 1| < "
        f"{SUCCESS['scale_rel']:g}. Times: medians of {args.repeats} "
        f"(KITTI) / {args.synthetic_repeats} (synthetic) warm runs, "
        f"interleaved.")


def _arguments():
    parser = harness.arguments(__doc__.splitlines()[1])
    parser.add_argument("--voxel", type=float, default=0.5)
    parser.add_argument("--kitti-voxels", type=float, nargs="+",
                        default=[0.5, 0.25])
    parser.add_argument("--seeds", type=int, default=10,
                        help="synthetic seeds with s = 1")
    parser.add_argument("--scale-seeds", type=int, default=4,
                        help="synthetic seeds per scale change")
    parser.add_argument("--scales", type=float, nargs="+",
                        default=[0.95, 1.05, 1.2])
    parser.add_argument("--synthetic-repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.quick:
        args.seeds, args.scale_seeds, args.scales = 3, 1, [1.05]
        args.repeats = args.synthetic_repeats = 2
        args.kitti_voxels = [args.voxel]
    return args


def main() -> None:
    """Run the benchmark, print and publish its tables, write JSON and plot."""
    args = _arguments()
    # Open3D takes no thread argument: its OpenMP pool reads this at import.
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    rows: List[dict] = []
    catalog: Dict[str, Method] = {}
    per_voxel = {}
    for voxel in sorted(set(args.kitti_voxels) | {args.voxel}):
        per_voxel[voxel] = methods(voxel, args.threads)
        catalog.update({m.name: m for m in per_voxel[voxel]})
    case = kitti_case()
    if case is not None:
        for voxel in args.kitti_voxels:
            rows += run_case(case, per_voxel[voxel], args.repeats, voxel)
    cases = [synthetic_case(seed, 1.0) for seed in range(args.seeds)]
    cases += [synthetic_case(seed, s) for s in args.scales
              for seed in range(args.scale_seeds)]
    for case in cases:
        chosen = [m for m in per_voxel[args.voxel]
                  if case.truth.scale == 1.0 or m.scale_capable]
        rows += run_case(case, chosen, args.synthetic_repeats, args.voxel)
    summary = summarize(rows) + summarize(
        [r for r in rows if r["group"] == "synthetic s!=1"], by_scale=True)
    tables = pair_report.tables(rows, summary, catalog)
    text = _header(args, len(cases)) + "".join(
        f"\n\n{pair_report.TITLES[key]}\n\n{table}"
        for key, table in tables.items())
    png = pair_report.plot(summary, list(catalog), args, SUCCESS, GROUPS)
    harness.report("bench_pair", args, {
        "success_thresholds": SUCCESS, "icp_peers": {
            "max_distance": MAX_DISTANCE, "iterations": ITERATIONS},
        "synthetic": {"sigma_range": SIGMA_RANGE, "sigma_angle":
                      SIGMA_ANGLE, "outliers": OUTLIERS},
        "methods": {f"voxel {voxel:g}": {
            m.name: {"scale_capable": m.scale_capable,
                     "threads": m.threads, "params": m.params}
            for m in chosen} for voxel, chosen in per_voxel.items()},
        "summary": summary, "rows": rows, "tables": tables,
        "figure": png}, text, heading="Pair registration",
        docs="accuracy.md")


if __name__ == "__main__":
    main()
