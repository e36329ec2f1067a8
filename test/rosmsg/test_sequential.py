"""
Sequential mode of the session (rosmsg/session.py, sequential.py), no DDS.

Each defect sequential mode had, with the test that failed before it was
fixed: outputs in two conventions, the mount never looked up (silently
wrong, or a second parent for the sensor frame), per-point times ignored,
a replayed bag dropped forever, LiDAR odometry estimating a scale.
"""

import numpy as np
import pytest

from lie_registration.clouds import drive, lidar, streets
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.config import ConfigError
from lie_registration.rosmsg import messages
from lie_registration.rosmsg.bags import typestore
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg.session import RegistrationSession
from lie_registration.rosmsg.sync import stamp_to_ns

MOUNT = SimilarityEstimate(rotation=so3.exp([0.0, 0.0, np.pi / 2]),
                           translation=np.array([0.3, -0.1, 1.2]))


@pytest.fixture(scope="module")
def sweeps():
    """Eight distorted 16-beam sweeps of the town (frame velodyne)."""
    dr = drive.Drive(streets.street_world(seed=0), lidar.vlp16(900),
                     route="figure8", frames=8, seed=2)
    clouds = []
    for f in dr:
        c = f.cloud.with_covariances(None)
        c.frame_id = "velodyne"
        clouds.append(c)
    m = dr.poses()
    return clouds, np.linalg.inv(m[0]) @ m


def _session(**values):
    cfg = NodeConfig()
    cfg.node.mode = "sequential"
    for name, value in values.items():
        cfg.set(name, value)
    store = typestore()
    types = messages.rosbags_types(store)
    return RegistrationSession(cfg, types), types, store


def _run(session, types, store, clouds, **kw):
    """Process the clouds in turn, each frame finished as the node does."""
    outs = []
    for cloud in clouds:
        msg = to_pointcloud2(cloud, types.PointCloud2, typestore=store, **kw)
        outs.append(session.process(session.add(0, msg)))
        session.sequence.finish()
    return outs


def _tf_pose(tf):
    tr = tf.transform
    return so3.from_quaternion([tr.rotation.x, tr.rotation.y, tr.rotation.z,
                                tr.rotation.w]), np.array(
        [tr.translation.x, tr.translation.y, tr.translation.z])


def test_every_output_is_odom_from_base_with_a_mounted_sensor(sweeps):
    """~/transform, ~/pose, ~/odom and /tf: one pose, the base's (REP 105)."""
    clouds, truth = sweeps
    q = so3.to_quaternion(MOUNT.rotation)
    session, types, store = _session(**{
        "node.base_frame": "base_link",
        "node.sensor_to_base": list(MOUNT.translation) + list(q)})
    outs = _run(session, types, store, clouds[:5])
    e = MOUNT.matrix()
    for out, true in zip(outs, truth):
        m = out.messages
        for key in ("transform", "tf"):
            assert (m[key].header.frame_id, m[key].child_frame_id) == (
                "odom_lidar", "base_link")
        assert (m["odom"].header.frame_id, m["odom"].child_frame_id) == (
            "odom_lidar", "base_link")
        assert m["pose"].header.frame_id == "odom_lidar"
        rot, t = _tf_pose(m["transform"])
        p = m["odom"].pose.pose.position
        np.testing.assert_allclose(t, [p.x, p.y, p.z], atol=1e-12)
        pp = m["pose"].pose.pose.position
        np.testing.assert_allclose(t, [pp.x, pp.y, pp.z], atol=1e-12)
        base = e @ true @ np.linalg.inv(e)
        assert np.linalg.norm(t - base[:3, 3]) < 0.03
        assert stamp_to_ns(m["transform"].header.stamp) == out.stamp_ns


def test_a_base_frame_without_a_mount_is_an_error():
    with pytest.raises(ConfigError, match="sensor's mount is unknown"):
        _session(**{"node.base_frame": "base_link"})


def test_a_mount_from_tf_is_waited_for(sweeps):
    """The node's tf look-up (a fake one here) gives the mount when known."""
    clouds, _ = sweeps
    cfg = NodeConfig()
    cfg.node.mode = "sequential"
    cfg.node.base_frame = "base_link"
    store = typestore()
    types = messages.rosbags_types(store)
    known = []
    session = RegistrationSession(
        cfg, types, mount_lookup=lambda frame, stamp: (
            MOUNT if known else None))
    first = _run(session, types, store, clouds[:1])[0]
    assert not first.ok and "waiting for tf base_link <- velodyne" in \
        first.error
    known.append(True)
    outs = _run(session, types, store, clouds[1:3])
    assert all(o.ok for o in outs)
    assert outs[0].messages["tf"].child_frame_id == "base_link"


def test_no_second_parent_for_the_sensor_frame(sweeps):
    """robot_state_publisher already has base_link -> velodyne."""
    clouds, _ = sweeps
    session, types, store = _session()
    session.sequence.note_parent("base_link", "velodyne")
    outs = _run(session, types, store, clouds[:2])
    assert all("tf" not in o.messages for o in outs)
    assert all("transform" in o.messages for o in outs)
    notice = session.sequence.parent_notice
    assert "velodyne already has the parent base_link" in notice
    assert "node.base_frame:=base_link" in notice
    # Inverted, velodyne -> odom_lidar gives odom_lidar a parent instead.
    session, types, store = _session(**{"node.invert_odom_tf": True})
    session.sequence.note_parent("base_link", "velodyne")
    tf = _run(session, types, store, clouds[:2])[1].messages["tf"]
    assert (tf.header.frame_id, tf.child_frame_id) == ("velodyne",
                                                       "odom_lidar")


def test_per_point_times_deskew_and_their_absence_is_said(sweeps):
    clouds, _ = sweeps
    session, types, store = _session()
    outs = _run(session, types, store, clouds[:3])
    assert [o.result.deskewed for o in outs] == [False, True, True]
    assert session.sequence.no_times_notice is None
    session, types, store = _session()
    bare = [c.select(np.arange(len(c))) for c in clouds[:2]]
    for c in bare:
        c.attributes = {}
    outs = _run(session, types, store, bare)
    assert not outs[1].result.deskewed
    assert "no per-point time field" in session.sequence.no_times_notice


def test_time_that_jumps_back_resets_instead_of_dropping(sweeps):
    """A bag replayed: WARN, a counter, and the odometry goes on."""
    clouds, truth = sweeps
    session, types, store = _session()
    _run(session, types, store, clouds[:4])
    again = _run(session, types, store, clouds[:3])
    assert all(o.ok for o in again)
    assert again[0].level == messages.WARN
    assert "time jumped back" in again[0].reasons[0]
    assert session.counters()["odometry_resets"] == "1"
    values = messages.status_values(again[2].messages["diagnostics"])
    assert values["odometry_resets"] == "1"
    rot, t = _tf_pose(again[2].messages["transform"])
    assert np.linalg.norm(t - truth[2][:3, 3]) < 0.03
    session.reset()                                   # ~/reset
    assert session.counters()["odometry_resets"] == "2"
    out = _run(session, types, store, clouds[4:5])[0]
    np.testing.assert_allclose(_tf_pose(out.messages["transform"])[1], 0.0)


def test_lidar_odometry_is_rigid_by_default(sweeps):
    clouds, _ = sweeps
    session, types, store = _session()
    outs = _run(session, types, store, clouds[:3])
    assert all(o.messages["scale"].vector.x == 1.0 for o in outs)
    session, types, store = _session(**{"odometry.model": "similarity"})
    outs = _run(session, types, store, clouds[:3])
    assert outs[-1].messages["scale"].vector.x != 1.0
    assert outs[-1].messages["scale"].vector.x == pytest.approx(1.0,
                                                                abs=0.01)


def test_a_prior_from_tf_reaches_the_odometry(sweeps):
    clouds, truth = sweeps
    cfg = NodeConfig()
    cfg.node.mode = "sequential"
    store = typestore()
    types = messages.rosbags_types(store)
    asked = []

    def prior(previous, stamp):
        asked.append((previous, stamp))
        return None

    session = RegistrationSession(cfg, types, prior_lookup=prior)
    _run(session, types, store, clouds[:3])
    assert [a[1] - a[0] for a in asked] == [100_000_000] * 2


def test_each_frame_says_where_its_time_went(sweeps):
    """stages_ms: the session's stages and the odometry's, within latency."""
    clouds, _ = sweeps
    session, types, store = _session()
    session.publish_seconds = 0.002         # what the node measured last
    outs = _run(session, types, store, clouds[:3])
    for out in outs:
        values = messages.status_values(out.messages["diagnostics"])
        stages = {k: float(v) for k, v in (item.split("=") for item in
                                           values["stages_ms"].split())}
        assert {"queue", "decode", "register", "outputs", "publish_previous",
                "finish_previous", "preprocess"} <= set(stages)
        assert stages["publish_previous"] == pytest.approx(2.0)
        own = stages["queue"] + stages["decode"] + stages["register"] + \
            stages["outputs"]
        assert 0.0 < own <= float(values["latency_ms"]) + 0.2
        assert stages["preprocess"] <= stages["register"]
    # The map update waits for finish(): its time shows on the next frame.
    assert stages["finish_previous"] > 0.0
    assert "association" in values["stages_ms"]     # a registered frame
