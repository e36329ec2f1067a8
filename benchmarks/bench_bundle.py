#!/usr/bin/env python3
"""
Bundle adjustment: ours (LM on the Lie algebra) beside GTSAM and SciPy.

Three parts, all in one process (machine noise hits every method alike):

* ``real``: gtsam's BAL (dubrovnik-*) and Bundler (Balbianello) problems
  from real photographs, no robust loss: initial / final RMS reprojection
  error (px), iterations, time (median of interleaved runs), and the time
  ours needs to reach GTSAM's final RMS.  Peers: GTSAM's
  LevenbergMarquardtOptimizer on GeneralSFMFactor2Cal3Bundler (the same
  f, k1, k2 model, the same gauge as ours: a prior on camera 0's pose and a
  range factor on the distance of cameras 0-1, sigma 1e-4) and SciPy's
  least_squares (trf, 2-point Jacobian with its sparsity, camera 0 held).
* ``scaling``: synthetic streets of 10 ... 1000 cameras (vision/simulate.py,
  1 px noise): time per iteration against observations for ours and GTSAM
  (5 iterations each), our peak memory (tracemalloc), plot.
* ``monte_carlo``: >= 200 noisy instances of one street: each point's error
  against its reported covariance, median d^2 over the chi-square median
  (3 dof), for the paper gauge and for the free gauge (errors projected
  onto the points' inner-constraint gauge).

Prints tables, writes benchmarks/results/bench_bundle.json and .png.
"""

import argparse
import json
import os
import platform
import tempfile
import time
import tracemalloc

import numpy as np
from scipy import stats
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from lie_registration.estimation import so3
from lie_registration.vision import (bundle_adjust, gtsam_data_path,
                                     read_bal, read_bundler, write_bal)
from lie_registration.vision.bundle_covariance import _gauge_null_space
from lie_registration.vision.simulate import perturbed, street_views

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
REAL = [("dubrovnik-1-1-pre.txt", "bal"), ("dubrovnik-3-7-pre.txt", "bal"),
        ("dubrovnik-3-7-18-pre.txt", "bal"), ("Balbianello.out", "bundler")]


def _gtsam_graph(path: str, kind: str):
    """Return (graph, projection factors, initial values, observations)."""
    import gtsam
    from gtsam.symbol_shorthand import K, P, X
    sd = (gtsam.SfmData.FromBalFile(path) if kind == "bal"
          else gtsam.SfmData.FromBundlerFile(path))
    graph, proj = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    init = gtsam.Values()
    m = 0
    for j in range(sd.numberTracks()):
        track = sd.track(j)
        for k in range(track.numberMeasurements()):
            i, uv = track.measurement(k)
            f = gtsam.GeneralSFMFactor2Cal3Bundler(uv, noise, X(i), P(j), K(i))
            graph.add(f)
            proj.add(f)
            m += 1
        init.insert(P(j), track.point3())
    for i in range(sd.numberCameras()):
        init.insert(X(i), sd.camera(i).pose())
        init.insert(K(i), sd.camera(i).calibration())
    if sd.numberCameras() > 1:
        p0, p1 = sd.camera(0).pose(), sd.camera(1).pose()
        tight = 1e-4
        graph.add(gtsam.PriorFactorPose3(
            X(0), p0, gtsam.noiseModel.Isotropic.Sigma(6, tight)))
        d = float(np.linalg.norm(p1.translation() - p0.translation()))
        graph.add(gtsam.RangeFactorPose3(
            X(0), X(1), d, gtsam.noiseModel.Isotropic.Sigma(1, tight)))
    return graph, proj, init, m


def run_gtsam(path, kind, max_iterations=100, tol=1e-10):
    """Return GTSAM's LM result as (rms0, rms, iterations, seconds)."""
    import gtsam
    graph, proj, init, m = _gtsam_graph(path, kind)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(tol)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(max_iterations)
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
    res = opt.optimize()
    dt = time.perf_counter() - t0
    return (np.sqrt(2 * proj.error(init) / m),
            np.sqrt(2 * proj.error(res) / m), opt.iterations(), dt)


def run_scipy(prob):
    """Return SciPy least_squares' result as (rms0, rms, evaluations, s)."""
    c, p = prob.n_cameras, prob.n_points
    cams0 = np.column_stack([so3.log(prob.rotations), prob.translations,
                             prob.focal, prob.k1, prob.k2])
    x0 = np.concatenate([cams0[1:].ravel(), prob.points.ravel()])
    ci, pi = prob.camera_index, prob.point_index

    def unpack(x):
        cams = np.vstack([cams0[:1], x[:9 * (c - 1)].reshape(c - 1, 9)])
        return cams, x[9 * (c - 1):].reshape(p, 3)

    def fun(x):
        cams, pts = unpack(x)
        q = prob.with_parameters(rotations=so3.exp(cams[:, :3]),
                                 translations=cams[:, 3:6],
                                 focal=cams[:, 6], k1=cams[:, 7],
                                 k2=cams[:, 8], points=pts)
        return q.residuals().ravel()

    sparsity = lil_matrix((2 * len(ci), len(x0)), dtype=int)
    rows = np.arange(len(ci))
    for k in range(9):
        sel = ci > 0
        for r in (0, 1):
            sparsity[2 * rows[sel] + r, 9 * (ci[sel] - 1) + k] = 1
    for k in range(3):
        for r in (0, 1):
            sparsity[2 * rows + r, 9 * (c - 1) + 3 * pi + k] = 1
    t0 = time.perf_counter()
    out = least_squares(fun, x0, jac_sparsity=sparsity, method="trf",
                        x_scale="jac", ftol=1e-10, xtol=1e-12, gtol=1e-12,
                        max_nfev=200)
    dt = time.perf_counter() - t0
    m = len(ci)
    return (np.sqrt(np.sum(fun(x0) ** 2) / m),
            np.sqrt(np.sum(out.fun ** 2) / m), out.nfev, dt)


def real_problems(rounds: int):
    """Run the real problems; return table rows."""
    rows = []
    for name, kind in REAL:
        try:
            path = gtsam_data_path(name)
        except FileNotFoundError as err:
            print(f"skipping {name}: {err}")
            continue
        prob = read_bal(path) if kind == "bal" else read_bundler(path)
        if prob.n_cameras < 2:
            print(f"{name}: {prob.n_cameras} camera, nothing to adjust")
            rows.append(dict(problem=name, cameras=prob.n_cameras,
                             points=prob.n_points,
                             observations=prob.n_observations,
                             note="one camera: no adjustment possible"))
            continue
        runs = {"ours": [], "ours_free": [], "gtsam": [], "scipy": []}
        fns = {"ours": lambda: bundle_adjust(prob),
               "ours_free": lambda: bundle_adjust(prob, gauge="free"),
               "gtsam": lambda: run_gtsam(path, kind),
               "scipy": lambda: run_scipy(prob)}
        for f in fns.values():
            f()                                             # warm-up
        for _ in range(rounds):
            for key, f in fns.items():
                t0 = time.perf_counter()
                out = f()
                runs[key].append((time.perf_counter() - t0, out))
        row = dict(problem=name, cameras=prob.n_cameras,
                   points=prob.n_points, observations=prob.n_observations)
        for key, items in runs.items():
            out = items[-1][1]
            t = float(np.median([dt for dt, _ in items]))
            if key.startswith("ours"):
                row[key] = dict(initial_rms=out.initial_rms,
                                final_rms=out.rms_reprojection_error,
                                iterations=out.iterations,
                                converged=out.converged, seconds=t)
            else:
                row[key] = dict(initial_rms=float(out[0]),
                                final_rms=float(out[1]),
                                iterations=int(out[2]), seconds=t)
        # Time for ours to reach GTSAM's final RMS (where GTSAM stops on a
        # long creep, e.g. on the underdetermined dubrovnik problems).
        hist = np.sqrt(runs["ours"][-1][1].history / prob.n_observations)
        reach = np.flatnonzero(hist <= row["gtsam"]["final_rms"] *
                               (1 + 1e-9))
        if len(reach):
            k = int(reach[0])
            times = []
            for _ in range(rounds):
                t0 = time.perf_counter()
                bundle_adjust(prob, max_iterations=k)
                times.append(time.perf_counter() - t0)
            row["ours_to_gtsam_rms"] = dict(iterations=k, seconds=float(
                np.median(times)))
        rows.append(row)
    return rows


def scaling(sizes, rng):
    """Time per iteration against observations; return rows."""
    rows = []
    for n in sizes:
        start, _ = street_views(n, rng, points_per_camera=10)
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "street.txt")
            write_bal(start, path)
            bundle_adjust(start, max_iterations=1)          # warm-up
            tracemalloc.start()
            t0 = time.perf_counter()
            ba = bundle_adjust(start, max_iterations=5)
            dt = time.perf_counter() - t0
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            _, _, g_it, g_dt = run_gtsam(path, "bal", max_iterations=5)
        rows.append(dict(cameras=n, points=start.n_points,
                         observations=start.n_observations,
                         ours_iterations=ba.iterations,
                         ours_s_per_iteration=dt / max(ba.iterations, 1),
                         ours_peak_mb=peak / 2 ** 20,
                         ours_final_rms=ba.rms_reprojection_error,
                         gtsam_iterations=g_it,
                         gtsam_s_per_iteration=g_dt / max(g_it, 1)))
        print(f"  {n} cameras, {start.n_observations} observations: "
              f"ours {rows[-1]['ours_s_per_iteration'] * 1e3:.0f} ms/it, "
              f"GTSAM {rows[-1]['gtsam_s_per_iteration'] * 1e3:.0f} ms/it")
    return rows


def monte_carlo(trials: int, rng):
    """Point errors against reported covariances; return a summary."""
    _, truth = street_views(10, rng, points_per_camera=30, sigma_px=0.0)
    d2 = {"paper": [], "free": []}
    chi2_med = stats.chi2.median(3)
    for _ in range(trials):
        start = perturbed(truth, rng)
        for gauge in d2:
            ba = bundle_adjust(start, gauge=gauge)
            err = ba.problem.points - truth.points
            if gauge == "free":
                _, n_p = _gauge_null_space(ba._state, ba.problem.n_cameras,
                                           ba._model.nc, ba.problem.n_points)
                k = np.linalg.inv(np.einsum("pia,pib->ab", n_p, n_p))
                coef = k @ np.einsum("pia,pi->a", n_p, err)
                err = err - n_p @ coef
            d2[gauge].append(np.einsum("pi,pij,pj->p", err, np.linalg.inv(
                ba.point_covariances), err))
    out = {}
    for gauge, vals in d2.items():
        vals = np.concatenate(vals)
        out[gauge] = dict(trials=trials, points=int(truth.n_points),
                          median_d2=float(np.median(vals)),
                          ratio_to_chi2_median=float(np.median(vals) /
                                                     chi2_med),
                          mean_d2=float(np.mean(vals)))
    return out


def _plot(rows, path):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    obs = [r["observations"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.loglog(obs, [r["ours_s_per_iteration"] for r in rows], "o-",
              label="ours (LM on the Lie algebra, Schur)")
    ax.loglog(obs, [r["gtsam_s_per_iteration"] for r in rows], "s--",
              label="GTSAM LM")
    for r in rows:
        ax.annotate(f"{r['cameras']} cams", (r["observations"],
                                             r["ours_s_per_iteration"]),
                    fontsize=7)
    ax.set_xlabel("observations")
    ax.set_ylabel("seconds per iteration")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    """Run the benchmark and write its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+",
                        default=[10, 30, 100, 300, 1000])
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--out", default=os.path.join(RESULTS,
                                                      "bench_bundle.json"))
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    real = real_problems(args.rounds)
    print(f"{'problem':26s} {'method':10s} {'RMS0':>8s} {'RMS':>12s} "
          f"{'iter':>5s} {'ms':>8s}")
    for row in real:
        for key in ("ours", "ours_free", "gtsam", "scipy"):
            if key not in row:
                continue
            r = row[key]
            print(f"{row['problem']:26s} {key:10s} {r['initial_rms']:8.3f} "
                  f"{r['final_rms']:12.9f} {r['iterations']:5d} "
                  f"{r['seconds'] * 1e3:8.2f}")
        if "ours_to_gtsam_rms" in row:
            r = row["ours_to_gtsam_rms"]
            print(f"{row['problem']:26s} ours to GTSAM's RMS: "
                  f"{r['iterations']} iterations, "
                  f"{r['seconds'] * 1e3:.2f} ms")
    print("scaling (5 iterations each):")
    scale = scaling(args.sizes, rng)
    print("Monte Carlo of point covariances:")
    mc = monte_carlo(args.trials, rng)
    for gauge, r in mc.items():
        print(f"  gauge {gauge}: median d^2 / chi2 median = "
              f"{r['ratio_to_chi2_median']:.3f} ({r['trials']} trials x "
              f"{r['points']} points)")
    result = dict(machine=platform.platform(), real=real, scaling=scale,
                  monte_carlo=mc)
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=2)
    _plot(scale, args.out.replace(".json", ".png"))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
