"""
Sequential registration prepares each cloud once (registration/prepared.py).

The KissFrontEnd of a stream keeps the last source prepared (preprocessed,
its tree and pair model); the next registration, whose target is that
cloud, takes it instead of preparing the cloud again, and the result is the
one a fresh preparation gives, bit for bit.
"""

import numpy as np

from lie_registration.clouds import simulate
from lie_registration.registration import defaults, pipeline, prepared
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import KissFrontEnd


def _frames():
    scene = simulate.urban_scene(2)
    rng = np.random.default_rng(2)
    return [simulate.lidar_scan(scene, simulate.pose(0.01 * k,
                                                     (-4.0 + k, 0.0, 1.8)),
                                rng, beams=16, azimuth_steps=400)
            for k in range(3)]


def _config(frames):
    # Derived once for the stream, as the session does: the front end's
    # KISS-ICP threshold comes from it.
    cfg = RegistrationConfig()
    cfg.preprocess.voxel_size = 0.5
    return defaults.derive(cfg, frames[0])[0]


def test_the_last_source_is_the_next_target(monkeypatch):
    """One cloud prepared a step; the same estimates as without the stream."""
    frames = _frames()
    cfg = _config(frames)
    fresh = [pipeline.register(frames[k], frames[k - 1], cfg).estimate
             for k in (1, 2)]
    calls = []
    real = prepared.prepare
    monkeypatch.setattr(pipeline, "prepare", lambda *a, **k: calls.append(
        1) or real(*a, **k))
    front = KissFrontEnd(cfg)
    kept = []
    for k in (1, 2):
        calls.clear()
        est = pipeline.register(frames[k], frames[k - 1], cfg,
                                front_end=front).estimate
        kept.append(len(calls))
        np.testing.assert_array_equal(est.matrix(), fresh[k - 1].matrix())
    assert kept == [2, 1]
    assert front.kept[0] is frames[2]


def test_changed_settings_prepare_again():
    """A kept cloud serves only the settings it was prepared under."""
    frames = _frames()
    cfg = _config(frames)
    front = KissFrontEnd(cfg)
    pipeline.register(frames[1], frames[0], cfg, front_end=front)
    key = prepared.settings_key(cfg, 0.5)
    assert prepared.kept_target(front, frames[1], key) is front.kept[1]
    assert prepared.kept_target(front, frames[0], key) is None
    other = RegistrationConfig.from_dict(cfg.to_dict())
    other.covariance.sigma = 0.03
    assert prepared.kept_target(
        front, frames[1], prepared.settings_key(other, 0.5)) is None
    assert prepared.kept_target(None, frames[1], key) is None
