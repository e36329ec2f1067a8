"""Two slabs of a room, 80 % each, cut across: no creep along the cut."""

import numpy as np
import pytest

from lie_registration import Cloud, register, RegistrationConfig
from lie_registration.clouds import meshes
from lie_registration.registration import loop


@pytest.fixture(scope="module")
def slabs():
    """bench_global's indoor fragments: 40k samples each, then cut."""
    rng = np.random.default_rng(11)
    mesh = meshes.indoor_mesh(5.0)
    a, b = meshes.sample(mesh, 40000, rng), meshes.sample(mesh, 40000, rng)
    lo, hi = a[:, 1].min(), a[:, 1].max()
    a, b = a[a[:, 1] <= lo + 0.8 * (hi - lo)], b[b[:, 1] >= hi - 0.8 * (hi - lo)]
    out = []
    for p in (a, b):
        covs = meshes.anisotropic_covariances(len(p), rng, 0.002, 0.008)
        out.append(Cloud(meshes.noisy(p, covs, rng), covs))
    return out


def _config(fallback):
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", 0.05)
    cfg.set("preprocess.max_range", 1e5)
    cfg.set("outer.fallback", fallback)
    return cfg


def test_a_creep_from_the_truth_is_not_a_fixed_point(slabs, monkeypatch):
    """Small steps adding up to 0.5 m: not converged, not "ok"."""
    res = register(*slabs, _config("none"), initial=np.eye(4))
    assert not res.converged and res.status != "ok", res.stop_reason
    assert "iteration limit" in res.stop_reason
    # the rule before: each step within a standard deviation, "ok" 0.5 m off
    # (every point from the first round on: the path it was measured on)
    monkeypatch.setattr(loop, "COARSE_POINTS", 10 ** 9)
    run = loop.associate_and_estimate
    monkeypatch.setattr(loop, "associate_and_estimate",
                        lambda *a, **k: run(*a, **{"drift": False, **k}))
    old = register(*slabs, _config("none"), initial=np.eye(4))
    assert old.converged and old.status == "ok"
    assert np.linalg.norm(old.estimate.translation) > 0.4


def test_the_global_fallback_recovers_the_truth(slabs):
    """The default fallback restarts the creep from a global start."""
    res = register(*slabs, _config("global"), initial=np.eye(4))
    assert "global start" in res.stop_reason
    assert np.linalg.norm(res.estimate.translation) < 0.02, res.stop_reason
    assert res.status == "ok"
