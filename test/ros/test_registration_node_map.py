"""
The node's map side: closures (node.mapping) and a saved map (map_file).

ROS-free through the session with rosbags messages, and once through the
in-process node over DDS.  A saved map of ten frames of a simulated drive;
a second drive of the same street (another seed, 3 m further on) is
localized in it.
"""

import threading
import time

import numpy as np
import pytest

from lie_registration.clouds import drive, lidar, streets
from lie_registration.estimation import so3
from lie_registration.mapping.mapfile import write_map
from lie_registration.mapping.mapper import MapBuilder
from lie_registration.registration.config import RegistrationConfig
from lie_registration.rosmsg import bags, messages
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg.session import RegistrationSession

pytest.importorskip("gtsam")


@pytest.fixture(scope="module")
def street():
    """Return the town, the first drive's frames and a saved map of them."""
    town = streets.street_world(seed=3, blocks=(2, 1), block_size=44.0,
                                moving_cars=0)
    frames = list(drive.Drive(town, lidar.hdl64(azimuth_steps=360),
                              route="block", frames=10, seed=0,
                              distortion=False))
    return town, frames


@pytest.fixture(scope="module")
def saved(street, tmp_path_factory):
    _, frames = street
    cfg = RegistrationConfig()
    cfg.estimation.model = "rigid"
    b = MapBuilder(cfg)
    b.add_drive(f.cloud for f in frames)
    b.close_loops()
    out = tmp_path_factory.mktemp("map")
    write_map(out, b, 0.3)
    return out


def _second(street, n=4):
    town, _ = street
    return list(drive.Drive(town, lidar.hdl64(azimuth_steps=360),
                            route="block", frames=n, seed=1, start=3.0,
                            distortion=False))


def _config(**node):
    cfg = NodeConfig()
    cfg.estimation.model = "rigid"
    cfg.set("node.mode", "sequential")
    for k, v in node.items():
        cfg.set(f"node.{k}", v)
    return cfg


def _feed(session, types, frames):
    outs = []
    for f in frames:
        msg = to_pointcloud2(f.cloud, types.PointCloud2,
                             typestore=types.typestore)
        outs.append(session.process(session.add(0, msg)))
    return outs


def test_localization_in_a_saved_map(street, saved):
    """The base in the map on ~/map_pose, and map <- odom on /tf, as truth."""
    types = messages.rosbags_types(bags.typestore())
    session = RegistrationSession(_config(map_file=str(saved)), types)
    assert session.map_session.mode == "localization"
    frames = _second(street)
    outs = _feed(session, types, frames)
    assert session.map_session.fixes == 1
    world_from_map = street[1][0].pose
    odom_frame = session.config.node.odom_frame
    for f, out in zip(frames, outs):
        pose = out.messages["map_pose"]
        assert pose.header.frame_id == "map"
        p = pose.pose.pose.position
        truth = np.linalg.inv(world_from_map) @ f.pose
        assert np.linalg.norm([p.x - truth[0, 3], p.y - truth[1, 3],
                               p.z - truth[2, 3]]) < 0.1
        cov = np.asarray(pose.pose.covariance).reshape(6, 6)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
        tf = out.messages["map_tf"]
        assert (tf.header.frame_id, tf.child_frame_id) == ("map", odom_frame)
        # map <- odom composed with odom <- base is the base in the map.
        m = messages.estimate_from_messages(tf)
        odom = messages.estimate_from_messages(out.messages["transform"])
        np.testing.assert_allclose((m @ odom).translation,
                                   [p.x, p.y, p.z], atol=1e-6)


def test_mapping_mode_publishes_the_correction_and_the_path(street):
    """Without a loop the correction is the identity; the path grows."""
    types = messages.rosbags_types(bags.typestore())
    session = RegistrationSession(_config(mapping=True), types)
    assert session.map_session.mode == "mapping"
    outs = _feed(session, types, street[1])
    paths = [o.messages["path"] for o in outs[1:] if "path" in o.messages]
    assert paths and len(paths[-1].poses) > len(paths[0].poses)
    assert paths[-1].header.frame_id == "map"
    for o in outs[1:]:
        m = messages.estimate_from_messages(o.messages["map_tf"])
        assert so3.angle(m.rotation) < 1e-9
        assert np.linalg.norm(m.translation) < 1e-9


def test_without_the_parameters_no_map_side():
    """Off by default: no MapSession, no map messages."""
    types = messages.rosbags_types(bags.typestore())
    assert RegistrationSession(_config(), types).map_session is None


@pytest.mark.ros
def test_the_node_publishes_map_pose_and_map_tf(street, saved):
    """Through DDS: ~/map_pose arrives and /tf gets map -> odom."""
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import PointCloud2
    from lie_registration.ros.registration_node import RegistrationNode

    class Recorder:
        def __init__(self, node):
            self.sent = []

        def sendTransform(self, t):          # noqa: N802 (tf2_ros's name)
            self.sent.extend(t if isinstance(t, list) else [t])

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    params = [("node.mode", "sequential"), ("node.map_file", str(saved)),
              ("estimation.model", "rigid")]
    node = RegistrationNode(context=ctx, tf_broadcaster_factory=Recorder,
                            parameter_overrides=[Parameter(n, value=v)
                                                 for n, v in params])
    helper = rclpy.create_node("map_test_helper", context=ctx)
    got = []
    helper.create_subscription(PoseWithCovarianceStamped,
                               "/registration_node/map_pose", got.append, 10)
    pub = helper.create_publisher(PointCloud2, "points", 10)
    executor = MultiThreadedExecutor(context=ctx)
    executor.add_node(node)
    executor.add_node(helper)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        assert node.wait_ready(120)
        end = time.monotonic() + 10
        while not pub.get_subscription_count() and time.monotonic() < end:
            time.sleep(0.02)
        for k, f in enumerate(_second(street, 3)):
            pub.publish(to_pointcloud2(f.cloud, PointCloud2))
            end = time.monotonic() + 120
            while len(got) < k + 1 and time.monotonic() < end:
                time.sleep(0.05)
        # Every cloud gives a pose (the first too); a best-effort first
        # message can be lost while discovery completes.
        assert len(got) >= 2
        assert got[-1].header.frame_id == "map"
        pairs = {(t.header.frame_id, t.child_frame_id) for t in node._tf.sent}
        assert ("map", NodeConfig().node.odom_frame) in pairs
    finally:
        executor.shutdown()
        node.destroy_node()
        helper.destroy_node()
        ctx.try_shutdown()
        thread.join(timeout=5)
