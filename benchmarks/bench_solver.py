#!/usr/bin/env python3
"""
Solver speed: ML similarity with full covariances beside the closed form.

For N = 100 ... 100,000 correspondences with random anisotropic,
inhomogeneous covariances, times in one run (medians of repeated solves,
interleaved so machine noise hits all methods alike):

* ``ml``: estimate_similarity (validation, closed-form start, LM, H^-1),
  with the compiled kernels (estimation/kernels.py);
* ``ml_numpy``: the same with the kernels' numpy twins
  (``kernels.ENABLED = False``);
* ``closed_form``: closed_form_similarity (Method 1 with its statistics);
* ``svd``: the bare SVD solution (centroids, spread ratio, Eq. (48)), the
  Umeyama-style baseline of the target ML <= 8x SVD at N = 10,000.

The first call of a process (kernels loaded from numba's disk cache) is
timed apart.  Timing by harness.compare (interleaved, medians); prints a
table, writes benchmarks/results/bench_solver.json and publishes it to
docs/accuracy.md and benchmarks/RESULTS.md (harness.report).
"""

import sys
import time

import numpy as np

import harness

from lie_registration import estimation as sim
from lie_registration.estimation import kernels, so3


def _problem(n, rng):
    src = rng.uniform(-20, 20, size=(n, 3))
    r = so3.exp(rng.normal(size=3))
    tgt = 1.2 * src @ r.T + [3.0, 1.0, -2.0]
    rot = so3.exp(rng.normal(size=(n, 3)))
    ev = np.exp(rng.uniform(0, np.log(30.0), size=(n, 3))) * 1e-4
    vs = np.einsum("nij,nj,nkj->nik", rot, ev, rot)
    vt = vs[::-1].copy()
    noise = np.einsum("nij,nj->ni", np.linalg.cholesky(vs),
                      rng.normal(size=(n, 3)))
    noise_t = np.einsum("nij,nj->ni", np.linalg.cholesky(vt),
                        rng.normal(size=(n, 3)))
    return src + noise, tgt + noise_t, vs, vt


def _svd_only(a, b):
    c, cp = a.mean(axis=0), b.mean(axis=0)
    x, y = a - c, b - cp
    s = np.sqrt(np.sum(y * y) / np.sum(x * x))
    r = sim.svd_rotation(x, y)
    return r, cp - s * r @ c, s


def main(argv=None) -> int:
    """Run the benchmark, print and publish its table, write its JSON."""
    parser = harness.arguments(__doc__.splitlines()[1], repeats=15)
    parser.add_argument("--sizes", type=int, nargs="+",
                        default=[100, 1000, 10000, 100000])
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    a, b, vs, vt = _problem(100, rng)
    t0 = time.perf_counter()
    sim.estimate_similarity(a, b, vs, vt)       # the process's first call
    first_call = time.perf_counter() - t0

    def numpy_twins(*args):
        kernels.ENABLED = False
        try:
            return sim.estimate_similarity(*args)
        finally:
            kernels.ENABLED = True

    repeats = 3 if args.quick else args.repeats
    for n in ([1000, 10000] if args.quick else args.sizes):
        a, b, vs, vt = _problem(n, rng)
        fns = {"ml": lambda: sim.estimate_similarity(a, b, vs, vt),
               "ml_numpy": lambda: numpy_twins(a, b, vs, vt),
               "closed_form": lambda: sim.closed_form_similarity(a, b),
               "svd": lambda: _svd_only(a, b)}
        load = harness.load_average()
        t = harness.compare(fns, max(3, repeats if n <= 10000
                                     else repeats // 3))
        est = t["ml"].result
        med = {k: v.median for k, v in t.items()}
        cpu = {k: v.median_cpu for k, v in t.items()}
        rows.append({"n": n, "iterations": est.iterations,
                     "converged": est.converged, "median_s": med,
                     "median_cpu_s": cpu,
                     "cpu_ml_over_svd": cpu["ml"] / cpu["svd"],
                     "ml_over_closed_form": med["ml"] / med["closed_form"],
                     "ml_over_svd": med["ml"] / med["svd"],
                     "numpy_over_kernels": med["ml_numpy"] / med["ml"],
                     "load_average": [load, harness.load_average()]})
    lines = [f"First call of the process (N = 100, kernels from the disk "
             f"cache): {first_call * 1e3:.0f} ms. Wall-clock medians (CPU "
             "time in parentheses).", "",
             "| N | ML (ms) | LM iterations | ML, numpy twins (ms) | closed "
             "form (ms) | SVD only (ms) | ML / SVD wall (CPU) | numpy / "
             "kernels | load |", "|---:|---:|---:|---:|---:|---:|---:|---:|"
             "---:|"]
    for r in rows:
        m, c = r["median_s"], r["median_cpu_s"]
        lines.append(
            f"| {r['n']:,} | {m['ml'] * 1e3:.2f} ({c['ml'] * 1e3:.2f}) | "
            f"{r['iterations']} | {m['ml_numpy'] * 1e3:.2f} | "
            f"{m['closed_form'] * 1e3:.2f} | {m['svd'] * 1e3:.2f} "
            f"({c['svd'] * 1e3:.2f}) | {r['ml_over_svd']:.1f} "
            f"({r['cpu_ml_over_svd']:.1f}) | "
            f"{r['numpy_over_kernels']:.1f} | "
            f"{r['load_average'][0]:.1f} |")
    harness.report("bench_solver", args, {"first_call_s": first_call,
                                          "rows": rows}, "\n".join(lines),
                   "The ML solver beside a bare SVD", "accuracy.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
