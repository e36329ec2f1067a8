"""
disparity_node through DDS: its clouds feed registration_node.

Disparity images of a room rendered from two poses (rosmsg/test_disparity.py
renders them) go to disparity_node; registration_node, in sequential mode,
registers the clouds it publishes and gives the motion between the poses.
"""

import threading
import time

import numpy as np
import pytest

from lie_registration.estimation import so3

from rosmsg.test_disparity import CX, CY, F, messages_for, render

stereo_msgs = pytest.importorskip("stereo_msgs.msg")
sensor_msgs = pytest.importorskip("sensor_msgs.msg")


@pytest.mark.ros
def test_node_feeds_the_registration_node_through_dds():
    """disparity_node -> points -> registration_node (sequential) -> motion."""
    import rclpy
    from geometry_msgs.msg import TransformStamped
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from lie_registration.ros.disparity_node import DisparityNode
    from lie_registration.ros.registration_node import RegistrationNode
    from lie_registration.rosmsg.pointcloud2 import from_pointcloud2

    # A box room seen from two camera positions 0.2 m apart (x).
    def room(u, v, pose):
        x = (u - CX) / F
        y = (v - CY) / F
        shift = pose[0, 3]
        # Walls: z = 5 (back), x = +-2 (sides, relative to the camera).
        t = np.full_like(x, 5.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            for wall_x in (-2.0 - shift, 2.0 - shift):
                tz = wall_x / x
                t = np.where((tz > 0) & (tz < t), tz, t)
            floor = 1.0 / y
            t = np.where((floor > 0) & (floor < t), floor, t)
            back = t == 5.0
            # Relief on the back wall, fixed in the world (x_world, y).
            bump = 0.3 * np.sin(3.0 * (5.0 * x + shift)) * np.cos(2.5 * y * 5)
        return np.where(back, t + bump, t)

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        remap = ["--ros-args", "-r", "points:=/stereo/points"]
        disp_node = DisparityNode(context=ctx, cli_args=remap)
        reg = RegistrationNode(context=ctx, parameter_overrides=[
            Parameter("node.mode", value="sequential"),
            Parameter("preprocess.voxel_size", value=0.1),
            Parameter("estimation.model", value="rigid")],
            cli_args=remap)
        helper = rclpy.create_node("helper", context=ctx)
        clouds, outs = [], []
        helper.create_subscription(PointCloud2, "/stereo/points",
                                   clouds.append, qos_profile_sensor_data)
        helper.create_subscription(TransformStamped,
                                   "/registration_node/transform",
                                   outs.append, 5)
        pub_d = helper.create_publisher(stereo_msgs.DisparityImage,
                                        "disparity", 5)
        pub_i = helper.create_publisher(sensor_msgs.CameraInfo,
                                        "camera_info", 5)
        ex = MultiThreadedExecutor(context=ctx)
        for n in (disp_node, reg, helper):
            ex.add_node(n)
        thread = threading.Thread(target=ex.spin, daemon=True)
        thread.start()
        end = time.monotonic() + 20
        while time.monotonic() < end and not (
                pub_d.get_subscription_count()
                and disp_node.pub.get_subscription_count() >= 2):
            time.sleep(0.05)
        assert reg.wait_ready(30)
        for k in range(2):
            pose = np.eye(4)
            pose[0, 3] = 0.2 * k
            msg, info = messages_for(render(room, pose),
                                     stamp_ns=(10 + k) * 10 ** 9)
            pub_i.publish(info)
            time.sleep(0.2)
            pub_d.publish(msg)
            end = time.monotonic() + 20
            while time.monotonic() < end and len(clouds) <= k:
                time.sleep(0.05)
        end = time.monotonic() + 30
        while time.monotonic() < end and not any(
                o.child_frame_id == "left_optical" and o.header.stamp.sec
                == 11 for o in outs):
            time.sleep(0.05)
        cloud = from_pointcloud2(clouds[0])
        assert cloud.covariances is not None and len(cloud) > 1000
        # The first cloud is the odometry's origin, the second its motion.
        mine = [o for o in outs if o.child_frame_id == "left_optical"
                and o.header.stamp.sec == 11]
        assert mine
        tr = mine[0].transform
        # The second camera is 0.2 m along +x of the first.
        assert tr.translation.x == pytest.approx(0.2, abs=0.03)
        q = [tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w]
        assert so3.angle(so3.from_quaternion(q)) < 0.01
    finally:
        ex.shutdown()
        for n in (disp_node, reg, helper):
            n.destroy_node()
        ctx.try_shutdown()
