#!/usr/bin/env python3
"""
Outliers among given pairs: robust_similarity beside its peers.

N = 1000 pairs on an object composed of Open3D primitives (0.2 m,
clouds/meshes.py): each pair is one surface point measured twice with
independent anisotropic noise (sd 0.05 % and 0.5 % of the extent, a random
long axis per point), a random similarity (any rotation, s log-uniform in
[0.5, 2]), and a fraction of the targets replaced by wrong matches that
land elsewhere on the surface.  Outlier rates 0 ... 99 %, ``--trials`` per
rate.  Methods, same pairs, same process, one BLAS thread:

* ``ours``: robust_similarity with the covariances and its default bound;
* ``ML all``: estimate_similarity on every pair (no outlier handling);
* ``Umeyama``: closed_form_similarity on every pair;
* ``RANSAC+refit``: Open3D's registration_ransac_based_on_correspondence
  (3-point, with scaling, its default 100,000 iterations / 0.999), its
  inliers = pairs within the Euclidean bound of its transform, then our ML
  on those (Open3D's own correspondence_set is nearest-neighbour based,
  not the given pairs); at most ``--ransac-trials`` per rate from 90 %
  outliers on, where it needs many iterations a run;
* ``oracle``: estimate_similarity on the true inliers alone, the
  reference for the error of a success.

Success: rotation < 2 deg, translation < 2 % of the extent, scale < 1 %.
For ours, the RMS errors over its successes divided by the oracle's on the
same trials (1 is the oracle's accuracy), and the median time of a run.

Rigid table (s = 1): ours with model "rigid", KISS-Matcher's
``prune_and_solve`` (ROBIN + GNC; its wheel's solver for given pairs, noise
bound = the Euclidean bound; coordinates scaled so that its voxel is 1,
since it refuses small voxels), RANSAC rigid + refit, Umeyama rigid.
"""

import numpy as np
from threadpoolctl import threadpool_limits

import harness
import peers
from lie_registration.clouds import meshes
from lie_registration.estimation.closed_form import closed_form_similarity
from lie_registration.estimation.robust import robust_estimate
from lie_registration.estimation.robust_kernels import warm_up
from lie_registration.estimation.similarity import estimate_similarity

RATES = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 0.95, 0.99)
SD = (0.0005, 0.005)
CHI = 4.0331                   # the default bound, chi-square(3) 99.9 %


FAILED = (180.0, np.inf, np.inf)


def errors(est, c):
    """Return (rotation deg, translation / (s extent), |scale error|)."""
    e = harness.pose_errors(est, c.truth, c.extent)
    return e["rotation_deg"], e["translation_rel"], abs(e["scale_rel"])


def success(err) -> bool:
    """Return the success test (module doc)."""
    return err[0] < 2.0 and err[1] < 0.02 and err[2] < 0.01


def euclidean_bound(c) -> float:
    """Largest inlier residual: CHI times both long sds (target units)."""
    return CHI * SD[1] * c.extent * np.sqrt(1.0 + c.truth.scale ** 2)


def ransac_refit(c, model):
    """Open3D 3-point RANSAC on the pairs, then our ML on its inliers."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    n = len(c.source)
    pairs = o3d.utility.Vector2iVector(
        np.stack([np.arange(n)] * 2, axis=1).astype(np.int32))
    bound = euclidean_bound(c)
    res = reg.registration_ransac_based_on_correspondence(
        peers.o3d_cloud(c.source), peers.o3d_cloud(c.target), pairs, bound,
        reg.TransformationEstimationPointToPoint(model == "similarity"), 3,
        [], reg.RANSACConvergenceCriteria(100000, 0.999))
    m = res.transformation
    mapped = c.source @ m[:3, :3].T + m[:3, 3]
    inl = np.linalg.norm(c.target - mapped, axis=1) <= bound
    if inl.sum() < 3:
        return peers.to_estimate(m)
    return estimate_similarity(c.source[inl], c.target[inl],
                               c.source_cov[inl], c.target_cov[inl],
                               model=model)


def kiss_matcher_rigid(c):
    """KISS-Matcher's prune_and_solve (ROBIN + GNC) on the given pairs."""
    m = peers.kiss_matcher(c.source, c.target, 1.0 / euclidean_bound(c),
                           given_pairs=True, voxel_size=1.0,
                           robin_noise_bound_gain=1.0,
                           solver_noise_bound_gain=1.0)
    return peers.to_estimate(m)


def _attempt(fn):
    try:
        return fn()
    except ValueError:
        return None


def run_rate(mesh, rate, trials, ransac_trials, rng, model, n):
    """Return per-method lists of (errors, seconds) and ours' reports."""
    out = {k: [] for k in ("ours", "ML all", "Umeyama", "RANSAC+refit",
                           "KISS-Matcher", "oracle")}
    reports = []
    for k in range(trials):
        truth = None
        if model == "rigid":
            truth = meshes.random_similarity(rng, 0.2, (1.0, 1.0))
        c = meshes.correspondences(mesh, n, rng, outlier_rate=rate, sd=SD,
                                   truth=truth)
        i = c.inliers
        runs = {
            "ours": lambda: robust_estimate(c.source, c.target,
                                            c.source_cov, c.target_cov,
                                            model=model),
            "ML all": lambda: estimate_similarity(
                c.source, c.target, c.source_cov, c.target_cov, model=model),
            "Umeyama": lambda: closed_form_similarity(
                c.source, c.target, with_scale=model == "similarity"),
            "oracle": lambda: estimate_similarity(
                c.source[i], c.target[i], c.source_cov[i], c.target_cov[i],
                model=model),
        }
        if k < ransac_trials:
            runs["RANSAC+refit"] = lambda: ransac_refit(c, model)
        if model == "rigid":
            runs["KISS-Matcher"] = lambda: kiss_matcher_rigid(c)
        for name, fn in runs.items():
            est, sec, _ = harness.timed(_attempt, fn)
            if name == "ours" and est is not None:
                est, rep = est
                reports.append({"clique": rep.clique, "scanned": rep.scanned,
                                "found": int((est.inliers & i).sum()),
                                "false": int((est.inliers & ~i).sum()),
                                "inliers": int(i.sum()),
                                "degenerate": bool(est.degenerate),
                                "timing": rep.timing})
            err = errors(est, c) if est is not None else FAILED
            out[name].append((err, sec))
    return out, reports


def summarize(out):
    """Return per-method success, median time and ours/oracle RMS ratios."""
    row = {}
    for name, runs in out.items():
        if not runs:
            continue
        ok = [success(e) for e, _ in runs]
        row[name] = {"success": int(sum(ok)), "trials": len(runs),
                     "median_ms": 1e3 * float(np.median([s for _, s in runs])),
                     "errors": [list(e) for e, _ in runs]}
    ours, oracle = out["ours"], out["oracle"]
    good = [k for k, (e, _) in enumerate(ours) if success(e)]
    if good:
        a = np.array([ours[k][0] for k in good])
        b = np.array([oracle[k][0] for k in good])
        rms = np.sqrt(np.mean(a ** 2, axis=0))
        ref = np.sqrt(np.mean(b ** 2, axis=0))
        with np.errstate(invalid="ignore"):     # rigid: 0 / 0 in scale
            row["ours"]["rms_over_oracle"] = (rms / ref).tolist()
    return row


def _cell(row, name):
    r = row.get(name)
    if r is None:
        return "-"
    return f"{r['success']}/{r['trials']}, {r['median_ms']:.0f} ms"


def table(rows, names) -> str:
    """Return one markdown table of success and time per rate."""
    cells = []
    for rate, row in rows:
        ratio = row["ours"].get("rms_over_oracle")
        cells.append({"rate": f"{100 * rate:.0f} %",
                      **{n: _cell(row, n) for n in names},
                      "ratio": "-" if ratio is None else
                      ", ".join(f"{x:.2f}" for x in ratio)})
    return harness.markdown_table(
        cells, ["rate", *names, "ratio"],
        ["outliers", *names, "ours RMS error / oracle's (rot, transl, "
         "scale)"])


def plot(args, sim_rows, rigid_rows):
    """Success rate against outlier rate, and ours' median time."""
    plt = harness.pyplot()
    if plt is None:
        return None
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for a, rows, title in ((ax[0], sim_rows, "similarity, s in [0.5, 2]"),
                           (ax[1], rigid_rows, "rigid (s = 1)")):
        names = sorted({n for _, r in rows for n in r if n != "oracle"})
        for name in names:
            xs = [100 * rate for rate, r in rows if name in r]
            ys = [r[name]["success"] / r[name]["trials"] for _, r in rows
                  if name in r]
            a.plot(xs, ys, "o-", label=name)
        a.set_xlabel("outliers (%)")
        a.set_ylabel("success rate")
        a.set_title(title)
        a.legend()
    xs = [100 * rate for rate, _ in sim_rows]
    ax[2].semilogy(xs, [r["ours"]["median_ms"] for _, r in sim_rows], "o-",
                   label="ours")
    ax[2].axhline(100.0, color="k", lw=0.5)
    ax[2].set_xlabel("outliers (%)")
    ax[2].set_ylabel("median time (ms)")
    ax[2].legend()
    return harness.save_figure(fig, "bench_robust", args, dpi=90)


def main() -> None:
    """Run the benchmark, print and publish the tables, write JSON and PNG."""
    parser = harness.arguments(__doc__.splitlines()[1])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--ransac-trials", type=int, default=5)
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--rates", type=float, nargs="+", default=RATES)
    args = parser.parse_args()
    if args.quick:
        args.trials, args.ransac_trials = 2, 1
        args.rates = [0.5, 0.95]
    warm_up()
    mesh = meshes.object_mesh()
    rng = np.random.default_rng(2026)
    sim_rows, rigid_rows, reports = [], [], {}
    with threadpool_limits(1):
        for rate in args.rates:
            slow = rate >= 0.9
            rt = args.ransac_trials if slow else args.trials
            out, rep = run_rate(mesh, rate, args.trials, rt, rng,
                                "similarity", args.n)
            sim_rows.append((rate, summarize(out)))
            reports[str(rate)] = rep
            out, _ = run_rate(mesh, rate, max(1, args.trials // 2),
                              min(rt, 3), rng, "rigid", args.n)
            rigid_rows.append((rate, summarize(out)))
            print(f"rate {rate}: ours {_cell(sim_rows[-1][1], 'ours')}",
                  flush=True)
    text = (f"{args.n} given pairs, {args.trials} trials per outlier rate "
            f"(RANSAC: {args.ransac_trials} from 90 % on); cells: successes"
            f" / trials, median time.\n\n"
            f"Similarity (random s in [0.5, 2])\n\n"
            + table(sim_rows, ["ours", "ML all", "Umeyama", "RANSAC+refit"])
            + "\n\nRigid (s = 1)\n\n"
            + table(rigid_rows, ["ours", "KISS-Matcher", "RANSAC+refit",
                                 "Umeyama"]))
    png = plot(args, sim_rows, rigid_rows)
    harness.report("bench_robust", args, {
        "sd": SD, "similarity": sim_rows, "rigid": rigid_rows,
        "ours_reports": reports, "figure": png}, text,
        heading="Outliers among given pairs", docs="accuracy.md")


if __name__ == "__main__":
    main()
