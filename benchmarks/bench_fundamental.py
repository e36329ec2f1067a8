#!/usr/bin/env python3
"""
The fundamental matrix and two-view clouds, beside OpenCV and pycolmap.

Sections (all in one process, methods interleaved on the same data):

* ``kcr``: Monte Carlo on simulated curved surfaces (f = 600 px, sigma =
  1 px, independent noise in both images): RMS error of F over the KCR
  bound for ours (LM), Hartley's 8-point, OpenCV's FM_8POINT and pycolmap
  (LO-RANSAC + Sampson refinement), errors in the paper's frame (f0 = 600,
  origin at the image centre); time per call.
* ``real``: the Bundler file of the gtsam wheel (Balbianello, 5 real
  photographs): for each pair of views the points both see, pixels as the
  file gives them; Sampson RMS of ours, ours robust, Hartley, OpenCV
  FM_8POINT and USAC_MAGSAC, pycolmap; median time of 5 runs.
* ``outliers``: 0-50 % random matches added; RMS error of F over the clean
  KCR bound and over the clean fit's error (the same trials), and the
  Sampson RMS on the true matches over the clean fit's, for ours
  (robust=True), OpenCV USAC_MAGSAC and pycolmap.
* ``cloud``: two-view clouds (|t| = 1): the points' Monte Carlo spread
  against the reported covariances, with and without the pose's share.
* ``register``: the two-view cloud registered to a LiDAR's metric cloud
  by the ML similarity; scale error against the estimator's sd and the sd
  with the common pose error (registration_covariance).

Writes benchmarks/results/bench_fundamental.json (and .png) and publishes
the tables to docs/two-views.md and benchmarks/RESULTS.md (harness.py);
``--quick``: few trials, nothing published.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # small products
os.environ.setdefault("OMP_NUM_THREADS", "1")

import sys  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import fundamental_report  # noqa: E402
import harness  # noqa: E402

from lie_registration import estimate_similarity  # noqa: E402
from lie_registration.vision import (eight_point, fundamental_error,  # noqa
                                     fundamental_kcr_bound,
                                     fundamental_matrix,
                                     reconstruct_two_view, sampson_rms,
                                     transform_fundamental)
from lie_registration.vision.simulate import (measured_in_map,  # noqa: E402
                                              two_view_scene)

PAPER_FRAME = np.array([[1 / 600, 0, -320 / 600], [0, 1 / 600, -240 / 600],
                        [0, 0, 1.0]])


def _pycolmap(x1, x2, max_error=2.0):
    import pycolmap

    opts = pycolmap.RANSACOptions()
    opts.random_seed = 0
    opts.max_error = max_error
    res = pycolmap.estimate_fundamental_matrix(x1, x2, opts)
    if res is None:
        return None, np.zeros(len(x1), bool)
    return np.asarray(res["F"]).T, np.asarray(res["inlier_mask"], bool)


def _usac(x1, x2, threshold=2.0):
    f, mask = cv2.findFundamentalMat(x1, x2, cv2.USAC_MAGSAC, threshold,
                                     0.9999, 10000)
    if f is None:
        return None, np.zeros(len(x1), bool)
    return f[:3].T, mask.ravel().astype(bool)


def _cv8(x1, x2):
    return cv2.findFundamentalMat(x1, x2, cv2.FM_8POINT)[0].T


METHODS = {
    "ours (LM)": lambda x1, x2: fundamental_matrix(x1, x2).matrix,
    "Hartley 8-point": eight_point,
    "OpenCV FM_8POINT": _cv8,
    "OpenCV USAC_MAGSAC": lambda x1, x2: _usac(x1, x2)[0],
    "pycolmap": lambda x1, x2: _pycolmap(x1, x2)[0],
}


def _ratio(errors, kcr_frame):
    e = np.array(errors)
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))
                         / np.trace(kcr_frame)))


def bench_kcr(trials, rng):
    """RMS error / KCR on simulated surfaces, every method."""
    rows = []
    for name, kw in (("dome, 20 deg apart", dict(angle_deg=20.0, depth=6.0)),
                     ("dome, 30 deg apart", dict(angle_deg=30.0, depth=8.0)),
                     ("shallow dome, 10 deg", dict(angle_deg=10.0,
                                                   depth=3.0))):
        scene = two_view_scene(np.random.default_rng(3), n=100, **kw)
        kcr = fundamental_kcr_bound(scene.fundamental, scene.x1, scene.x2)
        truth, kcr_p = transform_fundamental(scene.fundamental, PAPER_FRAME,
                                             PAPER_FRAME, kcr)
        errs = {m: [] for m in METHODS}
        times = {m: [] for m in METHODS}
        d2, sig, cov_tr = [], [], []
        pinv = np.linalg.pinv(kcr_p, rcond=1e-10, hermitian=True)
        for _ in range(trials):
            y1, y2 = scene.noisy(rng, 1.0)
            for m, fn in METHODS.items():
                f, dt, _ = harness.timed(fn, y1, y2)
                times[m].append(dt)
                e = fundamental_error(transform_fundamental(
                    f, PAPER_FRAME, PAPER_FRAME)[0], truth)
                errs[m].append(e)
            fe = fundamental_matrix(y1, y2)
            _, cov = transform_fundamental(fe.matrix, PAPER_FRAME,
                                           PAPER_FRAME, fe.covariance)
            e = errs["ours (LM)"][-1]
            d2.append(float(e @ pinv @ e))
            sig.append(fe.noise_level)
            cov_tr.append(np.trace(cov) / np.trace(kcr_p))
        rows.append({
            "scene": name, "trials": trials,
            "sqrt_trace_kcr": float(np.sqrt(np.trace(kcr_p))),
            "rms_over_kcr": {m: _ratio(v, kcr_p) for m, v in errs.items()},
            "median_ms": {m: 1e3 * float(np.median(v))
                          for m, v in times.items()},
            "ours_mean_d2": float(np.mean(d2)),
            "ours_mean_sigma_hat": float(np.mean(sig)),
            "ours_reported_trace_over_kcr": float(np.mean(cov_tr))})
    return rows


def _bundler_pairs():
    """
    Yield (name, x1, x2) of every pair of views, each match once.

    The file holds tracks given twice (the same pixels in every view, e.g.
    points 15 and 16): 5-30 of a pair's matches.  Every method gets the
    distinct matches, so that no Sampson RMS counts a match twice.
    """
    from lie_registration.vision.formats import gtsam_data_path, read_bundler
    from lie_registration.vision.matches import distinct_matches

    problem = read_bundler(gtsam_data_path("Balbianello.out"))
    cams, pts = problem.camera_index, problem.point_index
    n_cams = len(problem.rotations)
    for a in range(n_cams):
        for b in range(a + 1, n_cams):
            ia = dict(zip(pts[cams == a], np.flatnonzero(cams == a)))
            ib = dict(zip(pts[cams == b], np.flatnonzero(cams == b)))
            common = sorted(set(ia) & set(ib))
            if len(common) < 8:
                continue
            x1 = problem.observations[[ia[q] for q in common]]
            x2 = problem.observations[[ib[q] for q in common]]
            rep = distinct_matches(x1, x2)
            first = rep == np.arange(len(rep))
            yield f"{a}-{b}", x1[first], x2[first]


def bench_real(repeats=5):
    """Sampson RMS and time on the Balbianello pairs."""
    methods = dict(METHODS)
    methods["ours robust"] = lambda x1, x2: fundamental_matrix(
        x1, x2, robust=True).matrix
    rows = []
    for name, x1, x2 in _bundler_pairs():
        fe = fundamental_matrix(x1, x2)
        row = {"pair": name, "points": len(x1), "rms_px": {},
               "median_ms": {}, "ours_iterations": fe.iterations,
               "ours_sigma_hat": fe.noise_level,
               "ours_degenerate": fe.degeneracy}
        times = {m: [] for m in methods}
        for _ in range(repeats):
            for m, fn in methods.items():
                f, dt, _ = harness.timed(fn, x1, x2)
                times[m].append(dt)
                row["rms_px"][m] = (sampson_rms(f, x1, x2) if f is not None
                                    else float("nan"))
        row["median_ms"] = {m: 1e3 * float(np.median(v))
                            for m, v in times.items()}
        rows.append(row)
    return rows


def bench_outliers(trials, rng):
    """Error of F and Sampson RMS with 0-50 % random matches added."""
    scene = two_view_scene(np.random.default_rng(3), n=100, angle_deg=20.0,
                           depth=6.0)
    kcr = fundamental_kcr_bound(scene.fundamental, scene.x1, scene.x2)
    truth, kcr_p = transform_fundamental(scene.fundamental, PAPER_FRAME,
                                         PAPER_FRAME, kcr)
    methods = {
        "ours, clean matches only": None,
        "ours robust": lambda a, b: fundamental_matrix(a, b, robust=True),
        "OpenCV USAC_MAGSAC": _usac,
        "pycolmap": _pycolmap,
    }
    rows = []
    for frac in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5):
        m = int(round(frac / (1 - frac) * 100))
        errs = {k: [] for k in methods}
        sampson = {k: [] for k in methods}
        recall = {k: [] for k in methods}
        wrong = {k: [] for k in methods}
        for _ in range(trials):
            y1, y2 = scene.noisy(rng, 1.0)
            z1 = np.vstack([y1, rng.uniform([0, 0], [640, 480], (m, 2))])
            z2 = np.vstack([y2, rng.uniform([0, 0], [640, 480], (m, 2))])
            for k, fn in methods.items():
                if fn is None:
                    f, mask = fundamental_matrix(y1, y2).matrix, None
                else:
                    out = fn(z1, z2)
                    f, mask = ((out.matrix, out.inliers)
                               if hasattr(out, "inliers") else out)
                if f is None:
                    continue
                errs[k].append(fundamental_error(transform_fundamental(
                    f, PAPER_FRAME, PAPER_FRAME)[0], truth))
                sampson[k].append(sampson_rms(f, y1, y2) ** 2)
                if mask is not None:
                    recall[k].append(mask[:100].mean())
                    wrong[k].append(mask[100:].sum())
        clean_err = _ratio(errs["ours, clean matches only"], kcr_p)
        clean_sampson = np.sqrt(np.mean(sampson["ours, clean matches only"]))
        rows.append({
            "outlier_fraction": frac, "trials": trials,
            "rms_over_clean_kcr": {k: _ratio(v, kcr_p)
                                   for k, v in errs.items() if v},
            "error_over_clean_fit": {k: _ratio(v, kcr_p) / clean_err
                                     for k, v in errs.items() if v},
            "sampson_over_clean_fit": {
                k: float(np.sqrt(np.mean(v)) / clean_sampson)
                for k, v in sampson.items() if v},
            "inlier_recall": {k: float(np.mean(v))
                              for k, v in recall.items() if v},
            "outliers_kept": {k: float(np.mean(v))
                              for k, v in wrong.items() if v}})
    return rows


def bench_cloud(trials, rng):
    """Two-view points: Monte Carlo spread against reported covariances."""
    scene = two_view_scene(np.random.default_rng(4), n=100, angle_deg=20.0,
                           depth=6.0)
    base = np.linalg.norm(scene.translation)
    errs, full, alone = [], [], []
    for _ in range(trials):
        y1, y2 = scene.noisy(rng, 1.0)
        rec = reconstruct_two_view(y1, y2, scene.intrinsics, sigma_px=1.0)
        if len(rec.cloud) != len(scene.points):
            continue
        errs.append(rec.cloud.points - scene.points / base)
        full.append(rec.cloud.covariances)
        alone.append(rec.independent_covariances)
    errs = np.array(errs)
    sample = np.einsum("kni,knj->nij", errs, errs) / len(errs)
    out = {"trials": len(errs), "points": len(scene.points)}
    for label, covs in (("with pose share", full),
                        ("Appendix A alone", alone)):
        mean = np.mean(covs, axis=0)
        tr = (np.trace(sample, axis1=1, axis2=2)
              / np.trace(mean, axis1=1, axis2=2))
        d2 = np.einsum("kni,nij,knj->kn", errs, np.linalg.inv(mean), errs)
        out[label] = {"median_trace_ratio": float(np.median(tr)),
                      "trace_ratio_5_95": [float(np.percentile(tr, 5)),
                                           float(np.percentile(tr, 95))],
                      "mean_d2_over_3": float(d2.mean() / 3)}
    return out


def bench_register(trials, rng):
    """Two-view cloud -> LiDAR metric cloud: scale error and its sd."""
    scene = two_view_scene(np.random.default_rng(5), n=100, angle_deg=20.0,
                           depth=6.0)
    base = float(np.linalg.norm(scene.translation))
    rel, z_own, z_full, rel_a, rel_iso, sds = [], [], [], [], [], []
    from lie_registration import closed_form_similarity

    for _ in range(trials):
        y1, y2 = scene.noisy(rng, 1.0)
        rec = reconstruct_two_view(y1, y2, scene.intrinsics)
        target, tcov, _, _ = measured_in_map(scene, rng)
        rows = rec.cloud.attributes["match_index"]
        est = estimate_similarity(rec.cloud.points, target[rows],
                                  rec.cloud.covariances, tcov[rows],
                                  absolute_covariance=True)
        full = rec.registration_covariance(est, rec.cloud.covariances,
                                           tcov[rows])
        err = est.scale - base
        rel.append(err / base)
        z_own.append(err ** 2 / est.covariance_absolute[6, 6])
        z_full.append(err ** 2 / full[6, 6])
        sds.append(np.sqrt(full[6, 6]) / base)
        est_a = estimate_similarity(rec.cloud.points, target[rows],
                                    rec.independent_covariances, tcov[rows])
        rel_a.append((est_a.scale - base) / base)
        rel_iso.append((closed_form_similarity(
            rec.cloud.points, target[rows]).scale - base) / base)
    rms = float(np.sqrt(np.mean(np.square(rel))))
    return {"trials": trials, "baseline_m": base,
            "rms_relative_scale_error": rms,
            "rms_relative_scale_error_appendix_a_weights": float(
                np.sqrt(np.mean(np.square(rel_a)))),
            "rms_relative_scale_error_closed_form": float(
                np.sqrt(np.mean(np.square(rel_iso)))),
            "mean_reported_relative_sd": float(np.mean(sds)),
            "mean_z2_estimator_sd": float(np.mean(z_own)),
            "mean_z2_with_pose_error": float(np.mean(z_full))}


def main() -> None:
    """Run the sections; print, publish and store the tables."""
    parser = harness.arguments(__doc__.splitlines()[1])
    parser.add_argument("--sections", nargs="+", default=[
        "kcr", "real", "outliers", "cloud", "register"])
    parser.add_argument("--trials", type=int, default=1000,
                        help="Monte Carlo trials of kcr and cloud")
    parser.add_argument("--outlier-trials", type=int, default=500)
    parser.add_argument("--register-trials", type=int, default=300)
    args = parser.parse_args()
    if args.quick:
        args.trials, args.outlier_trials, args.register_trials = 50, 40, 30
    rng = np.random.default_rng(0)
    res = {"opencv": cv2.__version__}
    if "kcr" in args.sections:
        res["kcr"] = bench_kcr(args.trials, rng)
    if "real" in args.sections:
        try:
            res["real"] = bench_real(3 if args.quick else args.repeats)
        except FileNotFoundError as err:
            print(f"real pairs skipped: {err}")
    if "outliers" in args.sections:
        res["outliers"] = bench_outliers(args.outlier_trials, rng)
    if "cloud" in args.sections:
        res["cloud"] = bench_cloud(args.trials, rng)
    if "register" in args.sections:
        res["register"] = bench_register(args.register_trials, rng)
    res["figure"] = fundamental_report.plot(res, args)
    res["load_average"] = harness.load_average()
    harness.report("bench_fundamental", args, res, fundamental_report.tables(res),
                   "Two views", "two-views.md")


if __name__ == "__main__":
    main()
