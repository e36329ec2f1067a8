#!/usr/bin/env python3
"""
Stereo odometry on KITTI 00 features: closed form, ML, ML + windowed BA.

The gtsam wheel's VO_* files (135 frames, about 111 m): every frame's
rectified stereo tracks triangulated with their covariances, consecutive
frames registered on their common landmarks, the robust step's inliers
shared by all three methods (vision/odometry.py).  Against the
file's own poses, with evo: APE (translation RMSE), RPE per frame
(translation, rotation), drift (mean error of the 100 m segments and
end-point error per 100 m), time; and a top view of the trajectories.
"""

import numpy as np

import harness
from lie_registration.vision import read_kitti_vo
from lie_registration.vision.odometry import (
    METHODS, stereo_odometry, trajectory_errors)

QUICK_FRAMES = 30                       # --quick: the first frames only


def _cell(v) -> str:
    return f"{v:.4f}" if np.isfinite(v) else "-"


def _plot(results, reference, args):
    plt = harness.pyplot()
    if plt is None:
        return None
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
    return harness.save_figure(fig, "bench_stereo_odometry", args, dpi=120)


def main() -> None:
    """Run the three methods; print, publish and store the table."""
    parser = harness.arguments(__doc__.splitlines()[1])
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--sigma-px", type=float, default=0.5)
    args = parser.parse_args()
    tracks = read_kitti_vo("00")
    ids = tracks.frame_ids()
    if args.quick:
        ids = ids[:QUICK_FRAMES]
    reference = np.stack([tracks.pose(f) for f in ids])
    results, rows = {}, []
    for method in METHODS:
        res = stereo_odometry(tracks, method, window=args.window,
                              sigma_px=args.sigma_px, frames=ids)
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
    cells = [{"method": r["method"],
              **{k: _cell(r.get(k, float("nan"))) for k in (
                  "ape_translation_rmse_m", "rpe_translation_rmse_m",
                  "rpe_rotation_rmse_deg", "drift_m_per_100m",
                  "end_error_per_100m")},
              "seconds": f"{r['seconds']:.1f}"} for r in rows]
    ba = rows[-1]
    text = (f"KITTI 00 stereo tracks of the gtsam wheel, {len(ids)} frames, "
            f"window {args.window}, sigma {args.sigma_px:g} px.\n\n"
            + harness.markdown_table(
                cells, ["method", "ape_translation_rmse_m",
                        "rpe_translation_rmse_m", "rpe_rotation_rmse_deg",
                        "drift_m_per_100m", "end_error_per_100m",
                        "seconds"],
                ["method", "APE (m)", "RPE (m)", "RPE (deg)",
                 "drift (m / 100 m)", "end error (m / 100 m)", "time (s)"])
            + f"\n\nWindowed BA: median RMS reprojection error "
            f"{ba['median_ba_initial_rms']:.3f} px before, "
            f"{ba['median_ba_final_rms']:.3f} px after.")
    png = _plot(results, reference, args)
    harness.report("bench_stereo_odometry", args, {
        "window": args.window, "sigma_px": args.sigma_px, "rows": rows,
        "figure": png}, text, heading="Stereo odometry on KITTI 00",
        docs="bundle-adjustment.md")


if __name__ == "__main__":
    main()
