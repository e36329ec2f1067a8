#!/usr/bin/env python3
"""
disparity_node's conversion: DisparityImage -> PointCloud2 with covariances.

Offline (no DDS), one process, the conversion the node runs per image:
``disparity_to_cloud`` (reprojection, masks, the rectified-stereo
covariance of every point) and ``to_pointcloud2`` (x y z + six float32
cov_* fields), against OpenCV's ``cv2.reprojectImageTo3D`` (the
reprojection alone, no covariances: what stereo_image_proc's point cloud
does) on the same disparity.  VGA and 720p images of a tilted wall (every
pixel valid), medians of 7 runs, BLAS limited to one thread.  Prints a
table and writes benchmarks/results/bench_disparity.json.
"""

import json
import os
import sys
import time

import numpy as np
from threadpoolctl import threadpool_limits

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def _messages(w, h, f=500.0, b=0.12):
    from sensor_msgs.msg import CameraInfo
    from stereo_msgs.msg import DisparityImage
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = 2.0 + 4.0 * u / w + 0.3 * np.sin(v / 11.0)
    disp = (f * b / z).astype(np.float32)
    msg = DisparityImage()
    msg.header.frame_id = "left"
    msg.image.height, msg.image.width, msg.image.encoding = h, w, "32FC1"
    msg.image.step = 4 * w
    msg.image.data = disp.tobytes()
    msg.f, msg.t = f, b
    msg.min_disparity, msg.max_disparity = 0.5, 400.0
    info = CameraInfo()
    info.p = [f, 0.0, w / 2, 0.0, 0.0, f, h / 2, 0.0, 0.0, 0.0, 1.0, 0.0]
    q = np.float64([[1, 0, 0, -w / 2], [0, 1, 0, -h / 2], [0, 0, 0, f],
                    [0, 0, 1 / b, 0]])
    return msg, info, disp, q


def _median_ms(fn, runs=7):
    fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times))


def main() -> int:
    """Time both conversions; print and store the table."""
    import cv2
    from sensor_msgs.msg import PointCloud2

    from lie_registration.rosmsg.disparity import disparity_to_cloud
    from lie_registration.rosmsg.pointcloud2 import to_pointcloud2

    rows = []
    with threadpool_limits(1):
        for name, (w, h) in (("VGA 640x480", (640, 480)),
                             ("720p 1280x720", (1280, 720))):
            msg, info, disp, q = _messages(w, h)
            ours = _median_ms(lambda: to_pointcloud2(
                disparity_to_cloud(msg, info)[0], PointCloud2))
            core = _median_ms(lambda: disparity_to_cloud(msg, info))
            cv = _median_ms(lambda: cv2.reprojectImageTo3D(disp, q))
            rows.append({"image": name, "points": w * h,
                         "ours_ms": ours, "ours_core_ms": core,
                         "opencv_reproject_ms": cv, "ratio": ours / cv})
    print(f"{'image':<16}{'points':>9}{'ours (ms)':>11}{'of which core':>15}"
          f"{'OpenCV (ms)':>13}{'ours/OpenCV':>13}")
    for r in rows:
        print(f"{r['image']:<16}{r['points']:>9}{r['ours_ms']:>11.1f}"
              f"{r['ours_core_ms']:>15.1f}{r['opencv_reproject_ms']:>13.1f}"
              f"{r['ratio']:>13.1f}")
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "bench_disparity.json"), "w") as f:
        json.dump({"rows": rows, "load_average": os.getloadavg()}, f,
                  indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
