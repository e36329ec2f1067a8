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
  covariances, KD-tree);
* ``Open3D GICP``: ``registration_generalized_icp`` on voxel-downsampled
  clouds with k = 20 neighbourhood covariances;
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

Metrics: rotation error (angle of R_est R_ref^T, rad), translation error
(m), relative scale error, wall time end to end from numpy points (median
of warm repeats, methods interleaved so machine noise hits all alike).
Synthetic: mean / median / max over seeds and the success rate (rotation
< 0.01 rad, translation < 0.1 m and, for a method that estimates scale,
|s_est / s - 1| < 1e-3).  The pair-model ablation (surface vs none)
reports sigma_hat (noise_level) and the Mahalanobis distance d^2 of the
7-vector error (w, t, s) under est.covariance (and under
covariance_absolute = H^-1): an honest covariance gives d^2 below the
chi-square 95 % quantile for p free parameters in about 95 % of cases.

Prints markdown tables and writes benchmarks/results/bench_pair.json and
benchmarks/results/bench_pair.png.  ``--quick`` is a smoke run.
"""

import argparse
from dataclasses import dataclass, field
import json
import os
import platform
import time
from typing import Callable, Dict, List, Optional

import numpy as np
from scipy.stats import chi2

from lie_registration.clouds import simulate
from lie_registration.estimation import so3
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.files import read_cloud
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import KissFrontEnd
from lie_registration.apps.datasets import shared_data_dir
from lie_registration.registration.pipeline import register
from lie_registration.estimation.checks import MODELS
from lie_registration.estimation.estimate import SimilarityEstimate

HERE = os.path.dirname(os.path.abspath(__file__))
try:
    KITTI = os.path.join(shared_data_dir(), "kitti_pair")
except FileNotFoundError:
    KITTI = os.path.join(HERE, "..", "..", "shared", "data", "kitti_pair")
SUCCESS = {"rotation": 0.01, "translation": 0.1, "scale": 1e-3}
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

def _ours_config(model: str, pair_model: str, voxel: float,
                 threads: int) -> RegistrationConfig:
    cfg = RegistrationConfig()
    cfg.preprocess.voxel_size = voxel
    cfg.estimation.model = model
    cfg.correspondence.pair_model = pair_model
    cfg.outer.threads = threads
    cfg.validate()
    return cfg


def _ours(model: str, pair_model: str, voxel: float, threads: int) -> Method:
    cfg = _ours_config(model, pair_model, voxel, threads)

    def run(source: Cloud, target: Cloud):
        result = register(source, target, cfg)
        return result.estimate, {
            "num_inliers": int(result.num_inliers),
            "num_source": int(result.num_source),
            "outer_iterations": int(result.outer_iterations),
            "converged": bool(result.converged),
            "timing": {k: float(v) for k, v in result.timing.items()}}

    suffix = "" if pair_model == "surface" else ", pairs: none"
    return Method(f"ours {model}{suffix}", run, model == "similarity",
                  "outer.threads (KISS-ICP, KD-tree queries)",
                  {"config": cfg.to_dict()})


def _matrix_estimate(m: np.ndarray) -> SimilarityEstimate:
    return SimilarityEstimate.from_matrix(np.asarray(m, dtype=float))


def _small_gicp(voxel: float, threads: int, distance: float,
                iterations: int) -> Method:
    import small_gicp

    def run(source: Cloud, target: Cloud):
        res = small_gicp.align(
            target.points, source.points, registration_type="GICP",
            downsampling_resolution=voxel,
            max_correspondence_distance=distance, num_threads=threads,
            max_iterations=iterations)
        return _matrix_estimate(res.T_target_source), {
            "converged": bool(res.converged),
            "iterations": int(res.iterations),
            "num_inliers": int(res.num_inliers)}

    return Method("small_gicp GICP", run, False, "num_threads",
                  {"downsampling_resolution": voxel,
                   "max_correspondence_distance": distance,
                   "num_threads": threads, "max_iterations": iterations})


def _open3d_cloud(points: np.ndarray, voxel: float):
    import open3d as o3d
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return cloud.voxel_down_sample(voxel)


def _open3d(kind: str, voxel: float, distance: float, iterations: int,
            knn: int = 20) -> Method:
    import open3d as o3d
    reg = o3d.pipelines.registration
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-6,
                                          relative_rmse=1e-6,
                                          max_iteration=iterations)

    def run(source: Cloud, target: Cloud):
        src = _open3d_cloud(source.points, voxel)
        tgt = _open3d_cloud(target.points, voxel)
        if kind == "gicp":
            search = o3d.geometry.KDTreeSearchParamKNN(knn)
            src.estimate_covariances(search)
            tgt.estimate_covariances(search)
            res = reg.registration_generalized_icp(
                src, tgt, distance, np.eye(4),
                reg.TransformationEstimationForGeneralizedICP(), criteria)
        else:
            res = reg.registration_icp(
                src, tgt, distance, np.eye(4),
                reg.TransformationEstimationPointToPoint(with_scaling=True),
                criteria)
        return _matrix_estimate(res.transformation), {
            "fitness": float(res.fitness),
            "inlier_rmse": float(res.inlier_rmse),
            "num_inliers": len(res.correspondence_set)}

    params = {"voxel_down_sample": voxel,
              "max_correspondence_distance": distance,
              "max_iteration": iterations}
    threads = "ignored (no argument; OpenMP, OMP_NUM_THREADS)"
    if kind == "gicp":
        return Method("Open3D GICP", run, False, threads,
                      dict(params, covariance_knn=knn))
    return Method("Open3D ICP+scale", run, True, threads, params)


def _kiss(voxel: float, threads: int) -> Method:
    cfg = RegistrationConfig()
    cfg.correspondence.kiss_voxel_size = voxel
    cfg.outer.threads = threads
    cfg.validate()

    def run(source: Cloud, target: Cloud):
        front = KissFrontEnd(cfg)
        return front.align(source.points, target.points,
                           SimilarityEstimate()), {}

    return Method("KISS-ICP", run, False, "max_num_threads",
                  {"correspondence": cfg.to_dict()["correspondence"]})


def methods(voxel: float, threads: int, distance: float,
            iterations: int) -> List[Method]:
    """Return every method at one voxel, ablation variants included."""
    return [_ours("rigid", "surface", voxel, threads),
            _ours("similarity", "surface", voxel, threads),
            _ours("rigid", "none", voxel, threads),
            _ours("similarity", "none", voxel, threads),
            _small_gicp(voxel, threads, distance, iterations),
            _open3d("gicp", voxel, distance, iterations),
            _open3d("icp_scale", voxel, distance, iterations),
            _kiss(voxel, threads)]


# -- cases -------------------------------------------------------------------

def kitti_case(directory: str) -> Case:
    """Return the KITTI pair with its reference transform."""
    source = read_cloud(os.path.join(directory, "source.ply"))
    target = read_cloud(os.path.join(directory, "target.ply"))
    ref = np.loadtxt(os.path.join(directory, "T_target_source.txt"))
    return Case("kitti", "kitti", source, target,
                SimilarityEstimate.from_matrix(ref))


def synthetic_case(seed: int, scale: float, sigma_range: float,
                   sigma_angle: float, outliers: float) -> Case:
    """Return two scans of one urban scene from a seeded random motion."""
    rng = np.random.default_rng(10_000 + seed)
    target_pose = simulate.pose(
        yaw=rng.uniform(-0.08, 0.08),
        xyz=(rng.uniform(0.5, 2.0), rng.uniform(-0.3, 0.3), 1.8),
        roll=rng.uniform(-0.01, 0.01), pitch=rng.uniform(-0.01, 0.01))
    source, target, truth = simulate.lidar_pair(
        seed, scale=scale, target_pose=target_pose,
        sigma_range=sigma_range, sigma_angle=sigma_angle,
        outlier_fraction=outliers)
    group = "synthetic s=1" if scale == 1.0 else "synthetic s!=1"
    return Case(f"seed {seed}, s={scale:g}", group, source, target, truth,
                seed)


# -- metrics -----------------------------------------------------------------

def errors(est: SimilarityEstimate, truth: SimilarityEstimate) -> dict:
    """Return rotation, translation, scale errors and the 7-vector error."""
    w = so3.log(truth.rotation @ est.rotation.T)      # R_ref = exp([w]x) R
    e7 = np.concatenate([w, truth.translation - est.translation,
                         [truth.scale - est.scale]])
    return {"rotation": float(so3.angle(est.rotation @ truth.rotation.T)),
            "translation": float(np.linalg.norm(e7[3:6])),
            "scale": float(est.scale / truth.scale - 1.0),
            "error7": e7}


def _mahalanobis2(e7: np.ndarray, cov: Optional[np.ndarray], free) -> float:
    if cov is None:
        return float("nan")
    c = np.asarray(cov)[np.ix_(free, free)]
    try:
        return float(e7[free] @ np.linalg.solve(c, e7[free]))
    except np.linalg.LinAlgError:
        return float("nan")


def coverage(est: SimilarityEstimate, e7: np.ndarray) -> dict:
    """Return sigma_hat and d^2 of the error under the reported covariances."""
    free = list(MODELS[est.model])
    return {"noise_level": float(est.noise_level), "dof": len(free),
            "chi2_95": float(chi2.ppf(0.95, len(free))),
            "d2": _mahalanobis2(e7, est.covariance, free),
            "d2_absolute": _mahalanobis2(e7, est.covariance_absolute, free)}


def success(row: dict, scale_capable: bool) -> bool:
    """Return whether one result meets the success thresholds."""
    if not row["ok"]:
        return False
    good = (row["rotation"] < SUCCESS["rotation"]
            and row["translation"] < SUCCESS["translation"])
    if scale_capable:
        good = good and abs(row["scale"]) < SUCCESS["scale"]
    return bool(good)


# -- running -----------------------------------------------------------------

def _call(method: Method, case: Case):
    t0 = time.perf_counter()
    try:
        est, extra = method.run(case.source, case.target)
    except Exception as err:        # a failing method is a result too
        return None, {"error": f"{type(err).__name__}: {err}"}, None
    return est, extra, time.perf_counter() - t0


def run_case(case: Case, chosen: List[Method], repeats: int,
             voxel: float) -> List[dict]:
    """Run every method on one case: a warm-up, then timed interleaved."""
    rows = {}
    for m in chosen:
        est, extra, _ = _call(m, case)
        row = {"case": case.name, "group": case.group, "seed": case.seed,
               "voxel": voxel, "method": m.name, "true_scale":
               float(case.truth.scale), "ok": est is not None,
               "times": [], "extra": extra}
        if est is not None:
            err = errors(est, case.truth)
            e7 = err.pop("error7")
            row.update(err, error7=e7.tolist(), matrix=est.matrix().tolist())
            if m.name.startswith("ours"):
                row.update(coverage(est, e7))
        row["success"] = success(row, m.scale_capable)
        rows[m.name] = row
    for _ in range(repeats):
        for m in chosen:
            if rows[m.name]["ok"]:
                _, _, dt = _call(m, case)
                if dt is not None:
                    rows[m.name]["times"].append(dt)
    for row in rows.values():
        row["time"] = float(np.median(row["times"])) if row["times"] \
            else float("nan")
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
             "rotation": _stats([r["rotation"] for r in ok]),
             "translation": _stats([r["translation"] for r in ok]),
             "scale": _stats([abs(r["scale"]) for r in ok]),
             "time": _stats([r["time"] for r in ok])}
        if ok and "noise_level" in ok[0]:
            s["noise_level"] = _stats([r["noise_level"] for r in ok])
            s["d2"] = _stats([r["d2"] for r in ok])
            s["d2_absolute"] = _stats([r["d2_absolute"] for r in ok])
            s["covered"] = float(np.mean([r["d2"] <= r["chi2_95"]
                                          for r in ok]))
            s["covered_absolute"] = float(np.mean(
                [r["d2_absolute"] <= r["chi2_95"] for r in ok]))
            s["dof"] = ok[0]["dof"]
        out.append(s)
    return out


# -- output ------------------------------------------------------------------

def _f(x, factor=1.0, fmt="{:.2f}") -> str:
    return "fail" if x is None or not np.isfinite(x) else fmt.format(
        x * factor)


def kitti_table(rows: List[dict], catalog: Dict[str, Method]) -> str:
    """Return the KITTI markdown table."""
    lines = ["| method | voxel (m) | rot. error (mrad) | transl. error (mm) "
             "| scale error | time (ms) | threads |",
             "|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        if r["group"] != "kitti":
            continue
        m = catalog[r["method"]]
        scale = _f(r.get("scale"), fmt="{:+.1e}") if m.scale_capable \
            else "-"
        lines.append(
            f"| {r['method']} | {r['voxel']:g} | "
            f"{_f(r.get('rotation'), 1e3)} | "
            f"{_f(r.get('translation'), 1e3, '{:.1f}')} | {scale} | "
            f"{_f(r['time'], 1e3, '{:.0f}')} | {m.threads} |")
    return "\n".join(lines)


def synthetic_table(summary: List[dict], group: str,
                    catalog: Dict[str, Method]) -> str:
    """Return the markdown table of one synthetic group (per true scale)."""
    lines = ["| method | s | success | rot. error mean / median / max "
             "(mrad) | transl. error mean / median / max (mm) "
             "| max scale error | median time (ms) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    chosen = [s for s in summary if s["group"] == group]
    if group != "synthetic s=1":
        chosen = [s for s in chosen if s["true_scale"] is not None]
    order = list(catalog)
    chosen.sort(key=lambda s: (order.index(s["method"]),
                               s["true_scale"] or 0.0))
    for s in chosen:
        def three(k, factor, fmt):
            return " / ".join(_f(s[k][q], factor, fmt)
                              for q in ("mean", "median", "max"))
        scale = _f(s["scale"]["max"], fmt="{:.1e}") \
            if catalog[s["method"]].scale_capable else "-"
        rate = f"{round(s['success_rate'] * s['cases'])}/{s['cases']}"
        if s["failed"]:
            rate += f" ({s['failed']} raised)"
        lines.append(
            f"| {s['method']} | {s['true_scale'] or 1.0:g} | {rate} | "
            f"{three('rotation', 1e3, '{:.2f}')} "
            f"| {three('translation', 1e3, '{:.1f}')} | {scale} | "
            f"{_f(s['time']['median'], 1e3, '{:.0f}')} |")
    return "\n".join(lines)


def ablation_table(summary: List[dict]) -> str:
    """Return the pair-model ablation table (ours only)."""
    lines = ["| case | voxel (m) | model | pair model | rot. error median "
             "(mrad) | transl. error median (mm) | sigma_hat median "
             "| d^2 median (p dof) | covered 95 % (cov / H^-1) |",
             "|---|---:|---|---|---:|---:|---:|---:|---:|"]
    for s in summary:
        if "noise_level" not in s or s["true_scale"] is not None:
            continue
        model = "similarity" if "similarity" in s["method"] else "rigid"
        pairs = "none" if "none" in s["method"] else "surface"
        lines.append(
            f"| {s['group']} | {s['voxel']:g} | {model} | {pairs} | "
            f"{_f(s['rotation']['median'], 1e3)} | "
            f"{_f(s['translation']['median'], 1e3, '{:.1f}')} | "
            f"{_f(s['noise_level']['median'])} | "
            f"{_f(s['d2']['median'], fmt='{:.3g}')} ({s['dof']}) | "
            f"{s['covered']:.0%} / {s['covered_absolute']:.0%} |")
    return "\n".join(lines)


def plot(summary: List[dict], order: List[str], path: str) -> None:
    """
    Plot median error against median time, one panel per case group.

    Bars reach up to the largest error over the seeds.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    summary = [s for s in summary if s["true_scale"] is None
               and s["time"]["median"] is not None]
    panels = sorted({(s["group"], s["voxel"]) for s in summary},
                    key=lambda k: (GROUPS.index(k[0]), -k[1]))
    style = {name: (marker, color) for name, marker, color in zip(
        order, "^PvXsD*oh<>", plt.cm.tab10.colors)}
    fig, axes = plt.subplots(2, len(panels), squeeze=False, sharey="row",
                             figsize=(3.6 * len(panels), 6.6))
    for col, (group, voxel) in enumerate(panels):
        for row, (key, unit) in enumerate((("translation", "m"),
                                           ("rotation", "rad"))):
            ax = axes[row, col]
            for s in summary:
                if (s["group"], s["voxel"]) != (group, voxel):
                    continue
                marker, color = style[s["method"]]
                x, y = s["time"]["median"] * 1e3, s[key]["median"]
                ax.errorbar(x, y, yerr=[[0.0], [s[key]["max"] - y]],
                            fmt=marker, color=color, ms=7, capsize=2,
                            lw=0.8, label=s["method"])
            ax.axhline(SUCCESS[key], color="grey", lw=0.8, ls="--")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.xaxis.set_major_formatter(ScalarFormatter())
            ax.xaxis.set_minor_formatter(NullFormatter())
            ax.grid(True, which="both", alpha=0.3)
            if row == 1:
                ax.set_xlabel("median wall time (ms)")
            if col == 0:
                ax.set_ylabel(f"{key} error ({unit})")
            ax.set_title(f"{group}, voxel {voxel:g} m", fontsize=10)
    labels = {}
    for ax in axes.flat:
        for h, label in zip(*ax.get_legend_handles_labels()):
            labels.setdefault(label, h)
    names = [n for n in order if n in labels]
    fig.legend([labels[n] for n in names], names, loc="lower center",
               ncol=4, fontsize=8)
    fig.suptitle("accuracy against time (median; bar: max over seeds; "
                 "dashed: success threshold)", fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


TITLES = {
    "kitti": "KITTI pair (reference: the data set's T_target_source, itself "
             "good to a few mrad and cm)",
    "synthetic s=1": "Synthetic LiDAR pairs, s = 1 (all methods)",
    "synthetic s!=1": "Synthetic LiDAR pairs, s != 1 (scale-capable methods)",
    "ablation": "Pair-model ablation of this pipeline: surface vs none "
                "(measurement covariances alone)",
}


def _header(args, num_synthetic: int) -> str:
    """Return the printed summary of the configuration."""
    return (
        f"pair registration benchmark: {os.cpu_count()} CPUs, "
        f"{args.threads} threads per method, identity start\n"
        f"ours: RegistrationConfig defaults with preprocess.voxel_size = "
        f"voxel, outer.threads = {args.threads}\n"
        f"ICP peers: max correspondence distance {args.max_distance:g} m, "
        f"{args.iterations} iterations; KISS-ICP: map voxel = voxel\n"
        f"synthetic: {num_synthetic} pairs, sigma_range "
        f"{args.sigma_range:g} m, sigma_angle {args.sigma_angle:g} rad, "
        f"{args.outliers:.0%} outliers, voxel {args.voxel:g} m; success: "
        f"rot < {SUCCESS['rotation']:g} rad, t < "
        f"{SUCCESS['translation']:g} m, |s_est/s - 1| < {SUCCESS['scale']:g}"
        f"\ntimes: medians of {args.repeats} (KITTI) / "
        f"{args.synthetic_repeats} (synthetic) warm runs, interleaved")


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version
    out = {}
    for pkg in ("numpy", "scipy", "open3d", "kiss-icp", "small_gicp"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    return x


def _arguments():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: 3 seeds, 2 repeats, voxel 0.5 only")
    parser.add_argument("--voxel", type=float, default=0.5)
    parser.add_argument("--kitti-voxels", type=float, nargs="+",
                        default=[0.5, 0.25])
    parser.add_argument("--seeds", type=int, default=10,
                        help="synthetic seeds with s = 1")
    parser.add_argument("--scale-seeds", type=int, default=4,
                        help="synthetic seeds per scale change")
    parser.add_argument("--scales", type=float, nargs="+",
                        default=[0.95, 1.05, 1.2])
    parser.add_argument("--repeats", type=int, default=5,
                        help="timed runs per method and case (KITTI)")
    parser.add_argument("--synthetic-repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--max-distance", type=float, default=1.0,
                        help="max correspondence distance of the ICP peers")
    parser.add_argument("--iterations", type=int, default=50,
                        help="iteration limit of the ICP peers")
    parser.add_argument("--sigma-range", type=float, default=0.05)
    parser.add_argument("--sigma-angle", type=float, default=0.002)
    parser.add_argument("--outliers", type=float, default=0.1)
    parser.add_argument("--kitti", default=KITTI)
    parser.add_argument("--out", default=os.path.join(HERE, "results",
                                                      "bench_pair.json"))
    args = parser.parse_args()
    if args.quick:
        args.seeds, args.scale_seeds, args.scales = 3, 1, [1.05]
        args.repeats = args.synthetic_repeats = 2
        args.kitti_voxels = [args.voxel]
    return args


def main() -> None:
    """Run the benchmark, print its tables, write its JSON and plot."""
    args = _arguments()
    # Open3D takes no thread argument: its OpenMP pool reads this at import.
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    t_start = time.perf_counter()
    rows: List[dict] = []
    catalog: Dict[str, Method] = {}
    per_voxel = {}
    for voxel in sorted(set(args.kitti_voxels) | {args.voxel}):
        per_voxel[voxel] = methods(voxel, args.threads, args.max_distance,
                                   args.iterations)
        catalog.update({m.name: m for m in per_voxel[voxel]})
    if os.path.isdir(args.kitti):
        case = kitti_case(args.kitti)
        for voxel in args.kitti_voxels:
            rows += run_case(case, per_voxel[voxel], args.repeats, voxel)
    else:
        print(f"no KITTI pair at {args.kitti}: skipped")
    noise = dict(sigma_range=args.sigma_range, sigma_angle=args.sigma_angle,
                 outliers=args.outliers)
    cases = [synthetic_case(seed, 1.0, **noise) for seed in range(args.seeds)]
    cases += [synthetic_case(seed, s, **noise) for s in args.scales
              for seed in range(args.scale_seeds)]
    for case in cases:
        chosen = [m for m in per_voxel[args.voxel]
                  if case.truth.scale == 1.0 or m.scale_capable]
        rows += run_case(case, chosen, args.synthetic_repeats, args.voxel)
    summary = summarize(rows) + summarize(
        [r for r in rows if r["group"] == "synthetic s!=1"], by_scale=True)
    tables = {"kitti": kitti_table(rows, catalog)}
    for group in ("synthetic s=1", "synthetic s!=1"):
        tables[group] = synthetic_table(summary, group, catalog)
    tables["ablation"] = ablation_table(summary)
    print(_header(args, len(cases)))
    for key, table in tables.items():
        print(f"\n### {TITLES[key]}\n\n{table}")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    png = os.path.splitext(args.out)[0] + ".png"
    plot(summary, list(catalog), png)
    with open(args.out, "w") as f:
        json.dump(_jsonable({
            "benchmark": "pair", "machine": platform.platform(),
            "cpus": os.cpu_count(), "versions": _versions(),
            "arguments": vars(args), "success_thresholds": SUCCESS,
            "methods": {f"voxel {voxel:g}": {
                m.name: {"scale_capable": m.scale_capable,
                         "threads": m.threads, "params": m.params}
                for m in chosen} for voxel, chosen in per_voxel.items()},
            "summary": summary, "rows": rows, "tables": tables,
            "wall_time": time.perf_counter() - t_start}), f, indent=1)
    print(f"\nwrote {args.out} and {png} "
          f"({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
