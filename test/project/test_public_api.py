"""
Every documented form of every public argument (DESIGN.md's public API).

register(source, target, config, initial), estimate_similarity(source,
target, source_cov, target_cov, model, initial) and robust_similarity(...,
model, noise_bound): each form gives the same right answer, and each
malformed one a ValueError naming the argument.
"""

import numpy as np
import pytest

from lie_registration import (Cloud, estimate_similarity, register,
                              RegistrationConfig, robust_similarity,
                              SimilarityEstimate)
from lie_registration.clouds import simulate
from lie_registration.estimation import so3
from lie_registration.estimation.checks import EstimationInputError
from lie_registration.registration.errors import RegistrationInputError

SMALL = {"beams": 16, "azimuth_steps": 450}


@pytest.fixture(scope="module")
def scans():
    """Return two independent scans of a street and their truth."""
    return simulate.lidar_pair(0, **SMALL)


def _close(est, truth, rot=0.01, trans=0.2, scale=0.01):
    angle = so3.angle(est.rotation.T @ truth.rotation)
    assert angle < rot, angle
    assert np.linalg.norm(est.translation - truth.translation) < trans
    assert abs(est.scale - truth.scale) < scale


def _as_forms(truth: SimilarityEstimate):
    m = truth.matrix()
    return {"ndarray": m, "list": m.tolist(), "estimate": truth}


def test_register_initial_every_documented_form(scans):
    """None, the keywords, a 4x4 array, nested lists, a SimilarityEstimate."""
    src, tgt, truth = scans
    results = {}
    for name, spec in [(None, None), ("identity", "identity"),
                       ("centroid", "centroid"), ("global", "global")] + \
            list(_as_forms(truth).items()):
        result = register(src, tgt, initial=spec)
        assert result.status != "failed", (name, result.reasons)
        _close(result.estimate, truth)
        results[name] = result.estimate
    # The three forms of one transform are one start: one answer.
    for name in ("list", "estimate"):
        np.testing.assert_allclose(results[name].matrix(),
                                   results["ndarray"].matrix(), atol=1e-9)


def test_register_config_and_clouds_forms(scans):
    """Accept config None or a RegistrationConfig, clouds without covs."""
    src, tgt, truth = scans
    cfg = RegistrationConfig()
    _close(register(src, tgt, cfg).estimate, truth)
    bare = register(Cloud(src.points), Cloud(tgt.points), None)
    _close(bare.estimate, truth)


@pytest.mark.parametrize("kwargs, message", [
    (dict(initial="bogus"), "initial must be identity, centroid, global"),
    (dict(initial=np.eye(3)), r"of shape \(3, 3\)"),
    (dict(initial=[[1, 0], [0, 1, 2]]), "initial must be"),
    (dict(initial=np.full((4, 4), np.nan)), "finite 4x4"),
    (dict(initial=np.diag([1.0, 2.0, 1.0, 1.0])), "not s R"),
    (dict(config={"outer": {}}), "config must be a RegistrationConfig"),
])
def test_register_refuses_malformed_arguments(scans, kwargs, message):
    """A ValueError (RegistrationInputError) naming the argument."""
    src, tgt, _ = scans
    with pytest.raises(RegistrationInputError, match=message):
        register(src, tgt, **kwargs)
    assert issubclass(RegistrationInputError, ValueError)
    with pytest.raises(RegistrationInputError, match="source must be a Cloud"):
        register(src.points, tgt)


def test_register_initial_as_ndarray_on_index_pairs(rng):
    """The index path reads the same forms (a 4x4 array included)."""
    pts = rng.normal(size=(50, 3))
    truth = SimilarityEstimate(rotation=so3.exp([0.1, -0.2, 0.3]),
                               translation=np.array([1.0, 2.0, 3.0]),
                               scale=1.5)
    cov = np.tile(np.eye(3) * 1e-6, (50, 1, 1))
    cfg = RegistrationConfig()
    cfg.set("correspondence.method", "index")
    src, tgt = Cloud(pts, cov), Cloud(truth.apply(pts), cov)
    for spec in [None, "identity", "centroid"] + list(
            _as_forms(truth).values()):
        _close(register(src, tgt, cfg, initial=spec).estimate, truth,
               rot=1e-9, trans=1e-8, scale=1e-9)


@pytest.fixture
def exact(rng):
    """Noise-free pairs of a known similarity, covariances of each form."""
    pts = rng.normal(size=(40, 3)) * 3
    truth = SimilarityEstimate(rotation=so3.exp([0.3, 0.1, -0.5]),
                               translation=np.array([4.0, -1.0, 2.0]),
                               scale=0.8)
    return pts, truth.apply(pts), truth


@pytest.mark.parametrize("cov", ["none", "shared", "per point"])
@pytest.mark.parametrize("model", ["similarity", "rigid", "rotation"])
@pytest.mark.parametrize("initial", ["none", "estimate", "matrix", "list",
                                     "tuple"])
def test_estimate_similarity_every_form(exact, rng, cov, model, initial):
    """Noise-free data: exact recovery from every form of every argument."""
    pts, _, truth = exact
    if model != "similarity":
        truth = SimilarityEstimate(rotation=truth.rotation,
                                   translation=(truth.translation if model ==
                                                "rigid" else np.zeros(3)))
    tgt = truth.apply(pts)
    covs = {"none": None, "shared": np.diag([1.0, 2.0, 3.0]),
            "per point": np.tile(np.diag([1.0, 2.0, 3.0]), (40, 1, 1))}[cov]
    start = SimilarityEstimate(rotation=so3.exp([0.2, 0.0, -0.4]),
                               translation=truth.translation * 0.9,
                               scale=truth.scale)
    spec = {"none": None, "estimate": start, "matrix": start.matrix(),
            "list": start.matrix().tolist(),
            "tuple": (start.rotation, start.translation, start.scale)
            }[initial]
    for source, target in ((pts, tgt), (pts.tolist(), tgt.tolist())):
        est = estimate_similarity(source, target, covs, covs, model=model,
                                  initial=spec)
        _close(est, truth, rot=1e-9, trans=1e-8, scale=1e-9)
        assert est.model == model


@pytest.mark.parametrize("kwargs, message", [
    (dict(model="affine"), "model"),
    (dict(initial="identity"), "transform|4x4"),
    (dict(initial=np.eye(3)), "4x4"),
    (dict(source_cov=np.eye(2)), "source_cov"),
])
def test_estimate_similarity_refuses_malformed_arguments(exact, kwargs,
                                                         message):
    """An EstimationInputError (a ValueError) naming what is wrong."""
    pts, tgt, _ = exact
    with pytest.raises(EstimationInputError, match=message):
        estimate_similarity(pts, tgt, **kwargs)


@pytest.mark.parametrize("cov", ["shared", "per point"])
@pytest.mark.parametrize("model", ["similarity", "rigid", "rotation"])
@pytest.mark.parametrize("bound", [None, 5.0])
def test_robust_similarity_every_form(rng, cov, model, bound):
    """Outliers found, inliers recovered, for each form of each argument."""
    n = 60
    pts = rng.normal(size=(n, 3)) * 3
    truth = SimilarityEstimate(
        rotation=so3.exp([0.2, 0.4, -0.1]),
        translation=np.zeros(3) if model == "rotation" else
        np.array([1.0, 0.5, -2.0]),
        scale=1.3 if model == "similarity" else 1.0)
    sigma = 0.01
    tgt = truth.apply(pts) + rng.normal(scale=sigma, size=(n, 3))
    bad = np.arange(0, n, 6)
    tgt[bad] += rng.normal(scale=5.0, size=(len(bad), 3))
    shared = np.eye(3) * sigma ** 2 / 2
    covs = shared if cov == "shared" else np.tile(shared, (n, 1, 1))
    est = robust_similarity(pts, tgt, covs, covs, model=model,
                            noise_bound=bound)
    expect = np.ones(n, bool)
    expect[bad] = False
    np.testing.assert_array_equal(est.inliers, expect)
    _close(est, truth, rot=2e-3, trans=0.02, scale=2e-3)
    with pytest.raises(EstimationInputError, match="noise_bound"):
        robust_similarity(pts, tgt, model=model)
