#!/usr/bin/env python3
"""
disparity_node's conversion: DisparityImage -> PointCloud2 with covariances.

Offline (no DDS), one process, the conversion the node runs per image:
``disparity_to_cloud`` (reprojection, masks, the rectified-stereo
covariance of every point) and ``to_pointcloud2`` (x y z + six float32
cov_* fields), against OpenCV's ``cv2.reprojectImageTo3D`` (the
reprojection alone, no covariances: what stereo_image_proc's point cloud
does) on the same disparity.  VGA and 720p images of a tilted wall (every
pixel valid), the three conversions interleaved, BLAS limited to one
thread.  Run through tools/ros_env.sh (it imports rclpy's message
classes).
"""

import numpy as np
from threadpoolctl import threadpool_limits

import harness

IMAGES = {"VGA 640x480": (640, 480), "720p 1280x720": (1280, 720)}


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


def main() -> None:
    """Time the conversions; print, publish and store the table."""
    import cv2
    from sensor_msgs.msg import PointCloud2

    from lie_registration.rosmsg.disparity import disparity_to_cloud
    from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2

    parser = harness.arguments(__doc__.splitlines()[1], repeats=7)
    args = parser.parse_args()
    images = dict(IMAGES)
    if args.quick:
        args.repeats = 2
        images.pop("720p 1280x720")
    rows = []
    with threadpool_limits(1):
        for name, (w, h) in images.items():
            msg, info, disp, q = _messages(w, h)
            t = harness.compare({
                "ours": lambda: to_pointcloud2(
                    disparity_to_cloud(msg, info)[0], PointCloud2),
                "core": lambda: disparity_to_cloud(msg, info),
                "opencv": lambda: cv2.reprojectImageTo3D(disp, q)},
                args.repeats)
            rows.append({"image": name, "points": w * h,
                         "ours_ms": 1e3 * t["ours"].median,
                         "ours_core_ms": 1e3 * t["core"].median,
                         "opencv_reproject_ms": 1e3 * t["opencv"].median,
                         "ratio": harness.ratio(t, "ours", "opencv"),
                         "timings": t})
    cells = [{"image": r["image"], "points": r["points"],
              **{k: f"{r[k]:.1f}" for k in ("ours_ms", "ours_core_ms",
                                            "opencv_reproject_ms", "ratio")}}
             for r in rows]
    text = (f"DisparityImage -> PointCloud2 with covariances against "
            f"cv2.reprojectImageTo3D (points only), medians of "
            f"{args.repeats} interleaved runs, one thread.\n\n"
            + harness.markdown_table(
                cells, ["image", "points", "ours_ms", "ours_core_ms",
                        "opencv_reproject_ms", "ratio"],
                ["image", "points", "ours (ms)", "of which disparity_to_cloud"
                 " (ms)", "OpenCV reprojection (ms)", "ours / OpenCV"]))
    harness.report("bench_disparity", args, {"rows": rows}, text,
                   heading="disparity_node's conversion", docs="node.md")


if __name__ == "__main__":
    main()
