#!/usr/bin/env python3
"""
Solver speed: ML similarity with full covariances beside the closed form.

For N = 100 ... 100,000 correspondences with random anisotropic,
inhomogeneous covariances, times in one run (medians of repeated solves,
interleaved so machine noise hits all methods alike):

* ``ml``: estimate_similarity (validation, closed-form start, LM, H^-1);
* ``closed_form``: closed_form_similarity (Method 1 with its statistics);
* ``svd``: the bare SVD solution (centroids, spread ratio, Eq. (48)).

Prints a table and writes benchmarks/results/bench_solver.json.
"""

import argparse
import json
import os
import platform
import time

import numpy as np

from lie_registration import estimation as sim
from lie_registration.estimation import so3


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


def _time(fn, repeats):
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    """Run the benchmark and write its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--sizes", type=int, nargs="+",
                        default=[100, 1000, 10000, 100000])
    parser.add_argument("--rounds", type=int, default=15,
                        help="timed solves per method and size")
    parser.add_argument("--out", default=os.path.join(
        os.path.dirname(__file__), "results", "bench_solver.json"))
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    for n in args.sizes:
        a, b, vs, vt = _problem(n, rng)
        est = sim.estimate_similarity(a, b, vs, vt)          # warm-up
        fns = {"ml": lambda: sim.estimate_similarity(a, b, vs, vt),
               "closed_form": lambda: sim.closed_form_similarity(a, b),
               "svd": lambda: _svd_only(a, b)}
        times = {k: [] for k in fns}
        rounds = max(3, args.rounds if n <= 10000 else args.rounds // 3)
        for _ in range(rounds):
            for k, fn in fns.items():
                times[k] += _time(fn, 1)
        med = {k: float(np.median(v)) for k, v in times.items()}
        rows.append({"n": n, "iterations": est.iterations,
                     "converged": est.converged,
                     "median_s": med, "rounds": rounds,
                     "ml_over_closed_form": med["ml"] / med["closed_form"],
                     "ml_over_svd": med["ml"] / med["svd"]})
    print(f"{'N':>8s} {'ML (ms)':>10s} {'iter':>5s} {'closed form':>12s} "
          f"{'SVD only':>10s} {'ML/CF':>7s} {'ML/SVD':>7s}")
    for r in rows:
        m = r["median_s"]
        print(f"{r['n']:8d} {m['ml'] * 1e3:10.2f} {r['iterations']:5d} "
              f"{m['closed_form'] * 1e3:12.2f} {m['svd'] * 1e3:10.2f} "
              f"{r['ml_over_closed_form']:7.1f} {r['ml_over_svd']:7.1f}")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"benchmark": "solver", "machine": platform.platform(),
                   "cpus": os.cpu_count(), "numpy": np.__version__,
                   "rows": rows}, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
