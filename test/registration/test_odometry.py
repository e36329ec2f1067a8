"""
lie_registration.Odometry on simulated drives (clouds/drive.py).

Ray-cast 16-beam sweeps of the simulated town with motion distortion,
moving cars and trees (clouds the odometry was not shaped on; their
covariances left to its model): accuracy against the truth, the instant
the poses refer to (the stamp, whichever end of the sweep the driver
stamps), deskewing, time that jumps back, the tunnel's degeneracy with
and without an external prior, the models, the mount, bad input.
"""

import numpy as np
import pytest

from lie_registration import Odometry, RegistrationConfig
from lie_registration.clouds import drive, lidar, streets
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import odometry
from lie_registration.registration.deskew import without_times

FRAMES = 24


@pytest.fixture(scope="module")
def town():
    return streets.street_world(seed=0)


def _drive(world, route="figure8", frames=FRAMES, reference="start", **kw):
    dr = drive.Drive(world, lidar.vlp16(900), route=route, frames=frames,
                     seed=1, reference=reference, **kw)
    return dr, [f.cloud.with_covariances(None) for f in dr]


@pytest.fixture(scope="module")
def street(town):
    return _drive(town)


def _run(clouds, cfg=None, **kw):
    odom = Odometry(cfg or RegistrationConfig(), **kw)
    return odom, [odom.register_frame(c) for c in clouds]


def _truth(dr, shift=0.0):
    t = dr.times() + shift
    m = dr.trajectory.matrix(t)
    return np.linalg.inv(m[0]) @ m


def _position_errors(steps, truth):
    return np.array([np.linalg.norm(s.pose.translation - t[:3, 3])
                     for s, t in zip(steps, truth)])


def test_a_distorted_drive_follows_the_truth_at_the_stamps(street):
    dr, clouds = street
    odom, steps = _run(clouds)
    assert [s.status for s in steps].count("failed") == 0
    truth = _truth(dr)
    err = _position_errors(steps, truth)
    path = np.sum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1))
    assert err[-1] < 0.005 * path       # 16 beams, 900 a turn: 0.33 %
    for k in range(1, len(steps)):
        true_step = np.linalg.inv(truth[k - 1]) @ truth[k]
        assert np.linalg.norm(steps[k].motion.translation
                              - true_step[:3, 3]) < 0.03
        assert so3.angle(steps[k].motion.rotation @ true_step[:3, :3].T) \
            < np.radians(0.3)
    assert all(s.deskewed for s in steps[1:]) and not steps[0].deskewed
    assert [s.stamp_ns for s in steps] == [c.stamp for c in clouds]
    # The pose's covariance accumulates; the step's stays a frame's.
    traces = [np.trace(s.covariance[3:, 3:]) for s in steps]
    assert traces[0] == 0.0 and traces[-1] > traces[2] > 0.0
    for s in steps[1:]:
        assert np.all(np.linalg.eigvalsh(s.motion.covariance[:6, :6])
                      > 0.0)
        assert s.pose.scale == 1.0 and s.pose.model == "rigid"


@pytest.mark.parametrize("reference", ["start", "end"])
def test_the_pose_refers_to_the_stamp_whichever_end_is_stamped(
        town, reference):
    """The stamp is the pose's instant (a sweep lasts 1 m here)."""
    dr, clouds = _drive(town, frames=10, reference=reference)
    _, steps = _run(clouds)
    at_stamp = _position_errors(steps, _truth(dr))
    # Against the truth half a sweep away from the stamp (0.5 m): far off.
    half = 0.5 * dr.sensor.period * (1 if reference == "start" else -1)
    origin = np.linalg.inv(dr.trajectory.matrix(dr.times()[:1])[0])
    elsewhere = _position_errors(
        steps, origin @ dr.trajectory.matrix(dr.times() + half))
    assert np.median(at_stamp[1:]) < 0.03
    assert np.median(elsewhere[1:]) > 0.3


def test_deskewing_halves_the_drift_of_a_distorted_drive(town):
    """Into a turn (5 deg a frame): the raw sweeps are bent by up to 2 m."""
    dr, clouds = _drive(town, start=30.0)
    truth = _truth(dr)
    errors = []
    for on in (True, False):
        _, steps = _run(clouds if on else [without_times(c) for c in clouds])
        errors.append(np.mean(_position_errors(steps, truth)[1:]))
    assert errors[0] < 0.5 * errors[1]


def test_deferred_frames_give_the_same_steps_and_wait_for_flush(
        street, monkeypatch):
    """defer: the map and a due stiffness wait for flush(); nothing else."""
    monkeypatch.setattr(odometry, "STIFFNESS_EVERY", 2)    # two due frames
    _, clouds = street
    _, inline = _run(clouds[:8])
    odom = Odometry(RegistrationConfig())
    deferred = []
    for i, c in enumerate(clouds[:8]):
        before = len(odom.map) if odom.map is not None else 0
        deferred.append(odom.register_frame(c, defer=True))
        if i >= 2:                      # the second sweep begins the map again
            assert len(odom.map) == before
        waited = odom.flush()
        assert odom.flush() == 0.0      # once
        if i >= 2:
            assert waited > 0.0 and len(odom.map) > before
    for a, b in zip(inline, deferred):
        assert a.status == b.status
        np.testing.assert_array_equal(a.pose.matrix(), b.pose.matrix())
    # A due frame's own covariance has the stiffness carried from before;
    # the frames after it, the one measured on it, as inline.
    np.testing.assert_array_equal(inline[-1].pose.covariance,
                                  deferred[-1].pose.covariance)


def test_time_that_jumps_back_resets_and_the_same_stamp_is_skipped(street):
    dr, clouds = street
    odom = Odometry(RegistrationConfig())
    for c in clouds[:5]:
        odom.register_frame(c)
    again = odom.register_frame(clouds[4])
    assert again.status == "failed" and "same stamp" in again.reasons[0]
    assert odom.skipped == 1 and odom.index == 5
    back = odom.register_frame(clouds[1])          # a bag replayed
    assert back.reset and back.status == "suspect" and odom.resets == 1
    assert "time jumped back by 0.300 s" in back.reasons[0]
    np.testing.assert_allclose(back.pose.matrix(), np.eye(4))
    steps = [odom.register_frame(c) for c in clouds[2:5]]
    truth = np.linalg.inv(_truth(dr)[1]) @ _truth(dr)[4]
    assert np.linalg.norm(steps[-1].pose.translation - truth[:3, 3]) < 0.05
    assert not any(s.reset for s in steps)


@pytest.fixture(scope="module")
def tunnel():
    world = streets.tunnel_world()
    return _drive(world, route="tunnel", frames=8, start=120.0)


def test_a_tunnel_is_suspect_along_its_axis_and_keeps_the_prediction(
        tunnel):
    dr, clouds = tunnel
    truth = _truth(dr)
    odom = Odometry(RegistrationConfig())
    steps = []
    for k, cloud in enumerate(clouds):
        # Enter with the motion known (from a prior), then on its own.
        prior = None if k == 0 or k > 2 else SimilarityEstimate(
            rotation=np.eye(3), translation=(np.linalg.inv(truth[k - 1])
                                             @ truth[k])[:3, 3])
        steps.append(odom.register_frame(cloud, prior=prior))
    for step in steps[1:]:
        assert step.status == "suspect"
        weak = [r for r in step.reasons if r.startswith("degenerate")]
        assert weak and "translation along (+1.00, " in weak[0]
    for k in range(3, len(steps)):       # the constant-velocity guess kept
        true_step = np.linalg.inv(truth[k - 1]) @ truth[k]
        assert abs(steps[k].motion.translation[0] - true_step[0, 3]) < 0.05
        assert "constant-velocity prediction is kept" in \
            steps[k].reasons[-1]


def test_a_prior_is_followed_along_the_weak_direction_only(tunnel):
    dr, clouds = tunnel
    truth = _truth(dr)
    odom = Odometry(RegistrationConfig())
    odom.register_frame(clouds[0])
    cov = np.zeros((7, 7))
    cov[:3, :3] = np.eye(3) * 1e-6
    cov[3:6, 3:6] = np.eye(3) * 0.02 ** 2
    for k in range(1, len(clouds)):
        true_step = np.linalg.inv(truth[k - 1]) @ truth[k]
        prior = SimilarityEstimate(rotation=true_step[:3, :3],
                                   translation=true_step[:3, 3]
                                   + [0.2, 0.2, 0.0], covariance=cov)
        step = odom.register_frame(clouds[k], prior=prior)
        err = step.motion.translation - true_step[:3, 3]
        assert abs(err[0] - 0.2) < 0.03          # along the axis: the prior
        assert abs(err[1]) < 0.01                # across: the walls
        assert "the prior is kept" in step.reasons[-1]


def test_similarity_model_accumulates_the_scale(town):
    """A sensor whose scale drifts 0.3 % a frame: the scale follows."""
    dr, clouds = _drive(town, frames=8)
    scaled = [c.transformed(SimilarityEstimate(scale=1.003 ** -k))
              for k, c in enumerate(clouds)]
    cfg = RegistrationConfig()
    cfg.odometry.model = "similarity"
    _, steps = _run([without_times(c) for c in scaled], cfg)
    assert steps[-1].pose.model == "similarity"
    assert steps[-1].covariance.shape == (7, 7)
    assert steps[-1].pose.scale == pytest.approx(1.003 ** 7, rel=3e-3)


def test_the_mount_moves_the_base(street):
    """With base <- sensor E, the poses are the base's: E X E^-1."""
    dr, clouds = street
    mount = SimilarityEstimate(rotation=so3.exp([0, 0, np.pi / 2]),
                               translation=np.array([0.3, -0.1, 1.2]))
    _, steps = _run(clouds[:6], sensor_to_base=mount.matrix())
    e = mount.matrix()
    base = e @ _truth(dr)[:6] @ np.linalg.inv(e)
    for step, true in zip(steps, base):
        assert np.linalg.norm(step.pose.translation - true[:3, 3]) < 0.03
        assert so3.angle(step.pose.rotation @ true[:3, :3].T) < 6e-3
    # The twist of the base: forward in the sensor's x is the base's y.
    assert steps[-1].motion.translation[1] == pytest.approx(1.0, abs=0.05)


def test_bad_input_is_a_failed_step_not_an_exception(street):
    _, clouds = street
    odom = Odometry(RegistrationConfig())
    step = odom.register_frame(clouds[0], timestamps=np.zeros(3))
    assert step.status == "failed" and "one value per point" in \
        step.reasons[0]
    tiny = clouds[0].select(np.arange(2))
    assert odom.register_frame(tiny).status == "failed"
    with pytest.raises(ValueError, match="sensor_to_base"):
        Odometry(RegistrationConfig(), sensor_to_base=np.zeros((4, 4)))
