#!/usr/bin/env python3
"""
Stereo odometry on real KITTI 00 features (the gtsam wheel's VO_* files).

Triangulates every frame's rectified stereo tracks with their covariances,
registers consecutive frames on their common landmarks (closed form, ML,
or ML + sliding-window bundle adjustment; lie_registration/vision/
odometry.py) and prints evo's APE / RPE against the file's poses.
Needs gtsam (data) and evo (metrics), both in the test extra.

    python examples/stereo_odometry.py [--method ml_ba] [--frames 40]
"""

import argparse

import numpy as np

from lie_registration.vision import read_kitti_vo
from lie_registration.vision.odometry import (
    METHODS, stereo_odometry, trajectory_errors)


def main() -> None:
    """Run the chosen methods and print their trajectory errors."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--method", choices=METHODS + ("all",),
                        default="all")
    parser.add_argument("--frames", type=int, default=None,
                        help="use the first N frames (default: all 135)")
    parser.add_argument("--window", type=int, default=5,
                        help="frames per bundle adjustment (ml_ba)")
    parser.add_argument("--sigma-px", type=float, default=0.5,
                        help="pixel noise of the stereo measurements")
    args = parser.parse_args()
    tracks = read_kitti_vo("00")
    ids = tracks.frame_ids()[:args.frames]
    reference = np.stack([tracks.pose(f) for f in ids])
    methods = METHODS if args.method == "all" else (args.method,)
    print(f"KITTI 00, {len(ids)} frames, "
          f"{np.isin(tracks.frame, ids).sum()} stereo measurements")
    print(f"{'method':12s} {'APE m':>8s} {'RPE m':>8s} {'RPE deg':>8s} "
          f"{'end m/100m':>10s} {'time s':>7s}")
    for method in methods:
        result = stereo_odometry(tracks, method, frames=ids,
                                 window=args.window, sigma_px=args.sigma_px)
        err = trajectory_errors(result, reference)
        print(f"{method:12s} {err['ape_translation_rmse_m']:8.4f} "
              f"{err['rpe_translation_rmse_m']:8.4f} "
              f"{err['rpe_rotation_rmse_deg']:8.4f} "
              f"{err['end_error_per_100m']:10.4f} "
              f"{result.timing['total']:7.2f}")
    print(f"path length {err['length_m']:.1f} m; the reference is the "
          f"file's own poses (gtsam's example starts from them; how they "
          f"were made is not documented)")


if __name__ == "__main__":
    main()
