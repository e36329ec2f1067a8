#!/usr/bin/env python3
"""
Stereo odometry on KITTI 00 features: closed form, ML, ML + windowed BA.

The gtsam wheel's VO_* files (135 frames, about 111 m): every frame's
rectified stereo tracks triangulated with their covariances, consecutive
frames registered on their common landmarks, the robust step's inliers
shared by all three methods (vision/odometry.py).  Against the
file's own poses, with evo: APE (translation RMSE), RPE per frame
(translation, rotation), drift (mean error of the 100 m segments and
end-point error per 100 m), time.  Prints a table, writes
benchmarks/results/bench_stereo_odometry.json and a top-view plot.
"""

import argparse
import json
import os
import platform

import numpy as np

from lie_registration.vision import read_kitti_vo
from lie_registration.vision.odometry import (
    METHODS, stereo_odometry, trajectory_errors)

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def _plot(results, reference, path):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(5, 6))
    ax.plot(reference[:, 0, 3], reference[:, 2, 3], "k-", lw=3, alpha=0.3,
            label="file's poses")
    for name, res in results.items():
        ax.plot(res.poses[:, 0, 3], res.poses[:, 2, 3], label=name)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.axis("equal")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    """Run the three methods and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--sigma-px", type=float, default=0.5)
    parser.add_argument("--out", default=os.path.join(
        RESULTS, "bench_stereo_odometry.json"))
    args = parser.parse_args()
    tracks = read_kitti_vo("00")
    ids = tracks.frame_ids()
    reference = np.stack([tracks.pose(f) for f in ids])
    results, rows = {}, []
    for method in METHODS:
        res = stereo_odometry(tracks, method, window=args.window,
                              sigma_px=args.sigma_px)
        results[method] = res
        err = trajectory_errors(res, reference)
        err.update(method=method, seconds=res.timing["total"],
                   ba_seconds=res.timing["bundle_adjustment"],
                   frames=len(ids),
                   median_inlier_fraction=float(np.median(
                       [s["inliers"] / s["pairs"] for s in res.steps])),
                   median_sigma_hat=float(np.median(
                       [s["sigma_hat"] for s in res.steps])))
        if method == "ml_ba":
            err.update(median_ba_initial_rms=float(np.median(
                [s["ba_initial"] for s in res.steps])),
                median_ba_final_rms=float(np.median(
                    [s["ba_rms"] for s in res.steps])))
        rows.append(err)
    print(f"{'method':12s} {'APE m':>8s} {'RPE m':>8s} {'RPE deg':>8s} "
          f"{'drift m/100m':>12s} {'end m/100m':>10s} {'s':>6s}")
    for r in rows:
        print(f"{r['method']:12s} {r['ape_translation_rmse_m']:8.4f} "
              f"{r['rpe_translation_rmse_m']:8.4f} "
              f"{r['rpe_rotation_rmse_deg']:8.4f} "
              f"{r.get('drift_m_per_100m', float('nan')):12.4f} "
              f"{r['end_error_per_100m']:10.4f} {r['seconds']:6.1f}")
    ba = rows[-1]
    print(f"windowed BA: median RMS reprojection error "
          f"{ba['median_ba_initial_rms']:.3f} px before, "
          f"{ba['median_ba_final_rms']:.3f} px after")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(dict(machine=platform.platform(), window=args.window,
                       sigma_px=args.sigma_px, rows=rows), fh, indent=2)
    _plot(results, reference, args.out.replace(".json", ".png"))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
