#!/usr/bin/env python3
"""
Bundle adjustment: ours (LM on the Lie algebra) beside GTSAM's LM and SciPy.

All in one process, methods interleaved (harness.compare), each call whole
(set-up, iterations and stopping rule), medians with the load average:

* ``real``: gtsam's BAL (dubrovnik-*) and Bundler (Balbianello) problems
  from real photographs, no robust loss: initial / final RMS reprojection
  error (px), iterations, time, and whether ours ends at GTSAM's final RMS
  or lower.  Peers: GTSAM's LevenbergMarquardtOptimizer on
  GeneralSFMFactor2Cal3Bundler (the same f, k1, k2 model and gauge as
  ours: a prior on camera 0's pose and a range factor on the distance of
  cameras 0-1, sigma 1e-4; relative error tolerance 1e-10, 100 steps at
  most, ours' defaults), its graph built once outside the timing, and
  SciPy's least_squares (trf, the Jacobian's sparsity, camera 0 held).
  Ours is also timed with its point covariances (``covariances``).
* ``streets``: synthetic streets of 10 ... 1000 cameras
  (vision/simulate.py, 1 px noise, f, k1, k2 free per camera): the whole
  call of ours and GTSAM's, and the time per LM step.  On 1000 cameras
  GTSAM's 100 steps take minutes: it runs once, between two runs of ours.
* ``monte_carlo``: noisy instances of one street: each point's error
  against its reported covariance, median d^2 over the chi-square median
  (3 dof), for the paper gauge and for the free gauge (errors projected
  onto the points' inner-constraint gauge).

Writes benchmarks/results/bench_bundle.json (and .png), publishes the
tables to docs/bundle-adjustment.md and benchmarks/RESULTS.md.
``--quick``: fewer problems, sizes and trials, nothing published.
``--sizes``: the streets to run; ``--sizes 1000 --add`` runs that street
alone and adds its row to the results of a run at the same commit (GTSAM's
100 steps there take minutes: a timing run of its own), e.g.::

    flock /work/notes/bench.lock python benchmarks/bench_bundle.py \
        --sizes 10 30 100 300
    flock /work/notes/bench.lock python benchmarks/bench_bundle.py \
        --sizes 1000 --add
"""

import json
import os
import sys
import tempfile

import numpy as np
from scipy import stats
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import harness  # noqa: E402

from lie_registration.estimation import so3  # noqa: E402
from lie_registration.vision import (bundle_adjust, read_bal,  # noqa: E402
                                     read_bundler, write_bal)
from lie_registration.vision.bundle_covariance import (  # noqa: E402
    _gauge_null_space)
from lie_registration.vision.schur_kernels import warm_up  # noqa: E402
from lie_registration.vision.simulate import (perturbed,  # noqa: E402
                                              street_views)

REAL = [("dubrovnik-1-1-pre.txt", "bal"), ("dubrovnik-3-7-pre.txt", "bal"),
        ("dubrovnik-3-7-18-pre.txt", "bal"), ("Balbianello.out", "bundler")]
SIZES = [10, 30, 100, 300, 1000]
# GTSAM's stopping rule: ours' relative tolerance and step limit.
GTSAM_TOLERANCE, GTSAM_STEPS = 1e-10, 100


class Gtsam:
    """GTSAM's LM on a problem file: the graph built once, then timed runs."""

    def __init__(self, path: str, kind: str):
        """Build the factor graph (projection factors, gauge priors)."""
        import gtsam
        from gtsam.symbol_shorthand import K, P, X
        sd = (gtsam.SfmData.FromBalFile(path) if kind == "bal"
              else gtsam.SfmData.FromBundlerFile(path))
        self.graph = gtsam.NonlinearFactorGraph()
        self.proj = gtsam.NonlinearFactorGraph()
        noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
        self.init = gtsam.Values()
        self.m = 0
        for j in range(sd.numberTracks()):
            track = sd.track(j)
            for k in range(track.numberMeasurements()):
                i, uv = track.measurement(k)
                f = gtsam.GeneralSFMFactor2Cal3Bundler(uv, noise, X(i), P(j),
                                                       K(i))
                self.graph.add(f)
                self.proj.add(f)
                self.m += 1
            self.init.insert(P(j), track.point3())
        for i in range(sd.numberCameras()):
            self.init.insert(X(i), sd.camera(i).pose())
            self.init.insert(K(i), sd.camera(i).calibration())
        if sd.numberCameras() > 1:
            p0, p1 = sd.camera(0).pose(), sd.camera(1).pose()
            tight = 1e-4
            self.graph.add(gtsam.PriorFactorPose3(
                X(0), p0, gtsam.noiseModel.Isotropic.Sigma(6, tight)))
            d = float(np.linalg.norm(p1.translation() - p0.translation()))
            self.graph.add(gtsam.RangeFactorPose3(
                X(0), X(1), d, gtsam.noiseModel.Isotropic.Sigma(1, tight)))
        self.params = gtsam.LevenbergMarquardtParams()
        self.params.setRelativeErrorTol(GTSAM_TOLERANCE)
        self.params.setAbsoluteErrorTol(1e-12)
        self.params.setMaxIterations(GTSAM_STEPS)

    def run(self):
        """Return (values, steps) of one LM run from the start."""
        import gtsam
        opt = gtsam.LevenbergMarquardtOptimizer(self.graph, self.init,
                                                self.params)
        return opt.optimize(), opt.iterations()

    def rms(self, values) -> float:
        """Return the RMS reprojection error (px) per observation."""
        return float(np.sqrt(2 * self.proj.error(values) / self.m))


def run_scipy(prob):
    """Return SciPy least_squares' result as (rms0, rms, evaluations)."""
    c, p = prob.n_cameras, prob.n_points
    cams0 = np.column_stack([so3.log(prob.rotations), prob.translations,
                             prob.focal, prob.k1, prob.k2])
    x0 = np.concatenate([cams0[1:].ravel(), prob.points.ravel()])
    ci, pi = prob.camera_index, prob.point_index

    def fun(x):
        cams = np.vstack([cams0[:1], x[:9 * (c - 1)].reshape(c - 1, 9)])
        q = prob.with_parameters(rotations=so3.exp(cams[:, :3]),
                                 translations=cams[:, 3:6],
                                 focal=cams[:, 6], k1=cams[:, 7],
                                 k2=cams[:, 8],
                                 points=x[9 * (c - 1):].reshape(p, 3))
        return q.residuals().ravel()

    sparsity = lil_matrix((2 * len(ci), len(x0)), dtype=int)
    rows = np.arange(len(ci))
    sel = ci > 0
    for k in range(9):
        for r in (0, 1):
            sparsity[2 * rows[sel] + r, 9 * (ci[sel] - 1) + k] = 1
    for k in range(3):
        for r in (0, 1):
            sparsity[2 * rows + r, 9 * (c - 1) + 3 * pi + k] = 1
    out = least_squares(fun, x0, jac_sparsity=sparsity, method="trf",
                        x_scale="jac", ftol=1e-10, xtol=1e-12, gtol=1e-12,
                        max_nfev=200)
    m = len(ci)
    return (np.sqrt(np.sum(fun(x0) ** 2) / m),
            np.sqrt(np.sum(out.fun ** 2) / m), out.nfev)


def _with_covariances(prob):
    ba = bundle_adjust(prob)
    try:
        ba.point_covariances
    except np.linalg.LinAlgError:   # more unknowns than equations
        pass
    return ba


def real_problems(repeats: int, quick: bool):
    """Run gtsam's real problems; return table rows."""
    rows = []
    for name, kind in REAL[1:] if quick else REAL:
        path = harness.gtsam_data(name)
        if path is None:
            print(f"skipping {name}: not in the gtsam wheel")
            continue
        prob = read_bal(path) if kind == "bal" else read_bundler(path)
        row = dict(problem=name, cameras=prob.n_cameras,
                   points=prob.n_points, observations=prob.n_observations)
        if prob.n_cameras < 2:
            rows.append(dict(row, note="one camera: nothing to adjust"))
            continue
        peer = Gtsam(path, kind)
        t = harness.compare({
            "ours": lambda: bundle_adjust(prob),
            "gtsam": peer.run,
            "ours_covariances": lambda: _with_covariances(prob),
            "ours_free": lambda: bundle_adjust(prob, gauge="free")},
            repeats)
        ours, (g_values, g_steps) = t["ours"].result, t["gtsam"].result
        free = t["ours_free"].result
        row.update(
            initial_rms=ours.initial_rms, ours_rms=ours.rms_reprojection_error,
            ours_steps=ours.iterations, ours_ms=1e3 * t["ours"].median,
            gtsam_rms=peer.rms(g_values), gtsam_steps=g_steps,
            gtsam_ms=1e3 * t["gtsam"].median,
            ours_covariances_ms=1e3 * t["ours_covariances"].median,
            free_rms=free.rms_reprojection_error, free_steps=free.iterations,
            free_ms=1e3 * t["ours_free"].median,
            ratio=harness.ratio(t, "ours", "gtsam"),
            load=harness.load_average())
        row["ours_at_or_below_gtsam_rms"] = bool(
            row["ours_rms"] <= row["gtsam_rms"])
        if not quick:
            s = harness.compare({"scipy": lambda: run_scipy(prob)}, 1)
            row.update(scipy_rms=float(s["scipy"].result[1]),
                       scipy_evaluations=int(s["scipy"].result[2]),
                       scipy_ms=1e3 * s["scipy"].median)
        rows.append(row)
        print(f"  {name}: ours {row['ours_ms']:.2f} ms, GTSAM "
              f"{row['gtsam_ms']:.2f} ms, ratio {row['ratio']:.2f}")
    return rows


def streets(sizes, repeats: int):
    """Whole calls and time per step on synthetic streets; table rows."""
    rows = []
    for n in sizes:
        start, _ = street_views(n, np.random.default_rng(n),
                                points_per_camera=10)
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "street.txt")
            write_bal(start, path)
            peer = Gtsam(path, "bal")
        methods = {"ours": lambda: bundle_adjust(start), "gtsam": peer.run}
        if n >= 1000:                  # GTSAM's minutes: once, bracketed
            t = {"ours": harness.Timing(), "gtsam": harness.Timing()}
            for key in ("ours", "gtsam", "ours"):
                out, wall, cpu = harness.timed(methods[key])
                t[key].wall.append(wall)
                t[key].cpu.append(cpu)
                t[key].result = out
        else:
            t = harness.compare(methods, repeats)
        ours, (g_values, g_steps) = t["ours"].result, t["gtsam"].result
        row = dict(cameras=n, points=start.n_points,
                   observations=start.n_observations,
                   initial_rms=ours.initial_rms,
                   ours_rms=ours.rms_reprojection_error,
                   ours_steps=ours.iterations, ours_s=t["ours"].median,
                   gtsam_rms=peer.rms(g_values), gtsam_steps=g_steps,
                   gtsam_s=t["gtsam"].median,
                   ratio=harness.ratio(t, "ours", "gtsam"),
                   runs=len(t["gtsam"].wall), load=harness.load_average())
        row["ours_ms_per_step"] = 1e3 * row["ours_s"] / max(
            row["ours_steps"], 1)
        row["gtsam_ms_per_step"] = 1e3 * row["gtsam_s"] / max(g_steps, 1)
        row["ours_at_or_below_gtsam_rms"] = bool(
            row["ours_rms"] <= row["gtsam_rms"])
        rows.append(row)
        print(f"  {n} cameras: ours {row['ours_s']:.3f} s "
              f"({row['ours_steps']} steps), GTSAM {row['gtsam_s']:.3f} s "
              f"({g_steps} steps), ratio {row['ratio']:.2f}, load "
              f"{row['load']:.1f}")
    return rows


def monte_carlo(trials: int, rng):
    """Point errors against reported covariances; return a summary."""
    _, truth = street_views(10, rng, points_per_camera=30, sigma_px=0.0)
    d2 = {"paper": [], "free": []}
    for _ in range(trials):
        start = perturbed(truth, rng)
        for gauge in d2:
            ba = bundle_adjust(start, gauge=gauge)
            err = ba.problem.points - truth.points
            if gauge == "free":
                _, n_p = _gauge_null_space(ba._state, ba.problem.n_cameras,
                                           ba._model.nc, ba.problem.n_points)
                k = np.linalg.inv(np.einsum("pia,pib->ab", n_p, n_p))
                err = err - n_p @ (k @ np.einsum("pia,pi->a", n_p, err))
            d2[gauge].append(np.einsum("pi,pij,pj->p", err, np.linalg.inv(
                ba.point_covariances), err))
    chi2_med = stats.chi2.median(3)
    return {gauge: dict(trials=trials, points=int(truth.n_points),
                        ratio_to_chi2_median=float(np.median(np.concatenate(
                            v)) / chi2_med)) for gauge, v in d2.items()}


def _digits(rows):
    """Return rows with RMS values as 9-digit strings and yes / no flags."""
    out = []
    for r in rows:
        r = dict(r)
        for key in ("initial_rms", "ours_rms", "gtsam_rms", "scipy_rms"):
            if key in r:
                r[key] = f"{r[key]:.9g}"
        if "ours_at_or_below_gtsam_rms" in r:
            r["at_or_below"] = "yes" if r["ours_at_or_below_gtsam_rms"] \
                else "no"
        out.append(r)
    return out


def _tables(real, scale, mc) -> str:
    real, scale = _digits(real), _digits(scale)
    text = ["Real problems (gtsam wheel), whole calls, medians of "
            "interleaved runs; GTSAM's graph is built outside the timing:",
            "", harness.markdown_table(
                [r for r in real if "ours_ms" in r],
                ["problem", "cameras", "observations", "initial_rms",
                 "ours_rms", "ours_steps", "ours_ms", "gtsam_rms",
                 "gtsam_steps", "gtsam_ms", "ratio", "at_or_below",
                 "ours_covariances_ms", "scipy_rms", "scipy_ms", "load"],
                ["problem", "cameras", "obs.", "initial RMS (px)",
                 "ours: RMS", "steps", "ms", "GTSAM LM: RMS", "steps", "ms",
                 "ours / GTSAM", "ours' RMS <= GTSAM's",
                 "ours + point covariances (ms)", "SciPy: RMS", "ms",
                 "load"]),
            "", "Synthetic streets (1 px noise, f, k1, k2 free per camera), "
            "whole calls (ours' stopping rule; GTSAM: relative tolerance "
            "1e-10, 100 steps at most):", "",
            harness.markdown_table(scale, [
                "cameras", "observations", "ours_rms", "ours_steps",
                "ours_s", "ours_ms_per_step", "gtsam_rms", "gtsam_steps",
                "gtsam_s", "gtsam_ms_per_step", "ratio", "at_or_below",
                "runs", "load"], [
                "cameras", "obs.", "ours: RMS (px)", "steps", "s",
                "ms / step", "GTSAM: RMS", "steps", "s", "ms / step",
                "ours / GTSAM", "ours' RMS <= GTSAM's", "runs", "load"])]
    if mc:
        text += ["", "Point covariances, " + ", ".join(
            f"gauge {g}: median d^2 / chi-square median "
            f"{r['ratio_to_chi2_median']:.3f}" for g, r in mc.items())
            + f" ({mc['paper']['trials']} noisy instances of a 10-camera "
            f"street, {mc['paper']['points']} points)."]
    return "\n".join(text)


def _plot(rows, args):
    plt = harness.pyplot()
    if plt is None or not rows:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    obs = [r["observations"] for r in rows]
    ax.loglog(obs, [r["ours_s"] for r in rows], "o-",
              label="ours (LM on the Lie algebra, Schur, compiled)")
    ax.loglog(obs, [r["gtsam_s"] for r in rows], "s--", label="GTSAM LM")
    ax.set_xlabel("observations")
    ax.set_ylabel("seconds per whole call")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    harness.save_figure(fig, "bench_bundle", args)


def _earlier_run(args) -> dict:
    """Return the results file of a run at this commit (for ``--add``)."""
    path = os.path.join(harness.RESULTS_DIR,
                        f"{harness.result_name('bench_bundle', args)}.json")
    try:
        with open(path, encoding="utf-8") as f:
            old = json.load(f)
    except FileNotFoundError:
        sys.exit(f"--add: no {path}; run without --add first")
    head = harness.machine()["commit"]
    if old["machine"]["commit"] != head:
        sys.exit(f"--add: {path} is of commit {old['machine']['commit'][:7]}"
                 f", not {head[:7]}; run without --add first")
    return old


def main() -> None:
    """Run the sections, print and publish the tables."""
    parser = harness.arguments(__doc__.splitlines()[1])
    parser.add_argument("--trials", type=int, default=200,
                        help="Monte Carlo instances")
    parser.add_argument("--sizes", nargs="+", type=int, default=None,
                        help="street sizes (cameras; default: all, "
                        "--quick: the three smallest)")
    parser.add_argument("--add", action="store_true",
                        help="run the streets of --sizes only and add their "
                        "rows to the results of a run at this commit (a row "
                        "of GTSAM's minutes runs under a lock of its own)")
    args = parser.parse_args()
    repeats = 3 if args.quick else args.repeats
    sizes = args.sizes or (SIZES[:3] if args.quick else SIZES)
    warm_up()
    extra = {}
    if args.add:
        old = _earlier_run(args)
        real, mc = old["real"], old["monte_carlo"]
        extra["added_to"] = dict(arguments=old["arguments"],
                                 machine=old["machine"])
        scale = sorted([r for r in old["streets"] if r["cameras"] not in
                        sizes] + streets(sizes, repeats),
                       key=lambda r: r["cameras"])
    else:
        real = real_problems(repeats, args.quick)
        scale = streets(sizes, repeats)
        mc = monte_carlo(20 if args.quick else args.trials,
                         np.random.default_rng(0))
    _plot(scale, args)
    harness.report("bench_bundle", args,
                   dict(real=real, streets=scale, monte_carlo=mc, **extra),
                   _tables(real, scale, mc), "Bundle adjustment",
                   "bundle-adjustment.md")


if __name__ == "__main__":
    main()
