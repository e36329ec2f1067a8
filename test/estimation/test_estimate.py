"""SimilarityEstimate: matrix, apply, inverse, compose, JSON round trip."""

import json

import numpy as np
import pytest

from lie_registration import estimate_similarity, SimilarityEstimate
from lie_registration import estimation as sim

from conftest import random_covariances, random_rotation, sample_noise


def _estimate(rng):
    src = rng.normal(size=(25, 3)) * 4
    r = random_rotation(rng)
    vs = random_covariances(rng, 25) * 1e-4
    vt = random_covariances(rng, 25) * 1e-4
    tgt = 0.7 * src @ r.T + [3.0, -2.0, 1.0]
    return estimate_similarity(src + sample_noise(rng, vs),
                               tgt + sample_noise(rng, vt), vs, vt)


def test_matrix_and_apply_agree(rng):
    """apply(x) == (matrix() @ [x, 1])[:3]."""
    est = _estimate(rng)
    x = rng.normal(size=(7, 3))
    homog = np.hstack([x, np.ones((7, 1))]) @ est.matrix().T
    np.testing.assert_allclose(est.apply(x), homog[:, :3], atol=1e-12)


def test_inverse_and_compose(rng):
    """S^-1 S == identity; (a @ b).apply == a.apply(b.apply)."""
    a, b = _estimate(rng), _estimate(rng)
    x = rng.normal(size=(5, 3))
    np.testing.assert_allclose((a.inverse() @ a).matrix(), np.eye(4),
                               atol=1e-12)
    np.testing.assert_allclose((a @ b).apply(x), a.apply(b.apply(x)),
                               atol=1e-12)
    back = a.inverse().inverse()
    np.testing.assert_allclose(back.covariance, a.covariance, atol=1e-18)


def test_inverse_covariance_matches_finite_differences(rng):
    """The Jacobian used to propagate the inverse's covariance is right."""
    est = _estimate(rng)
    g = np.zeros((7, 7))
    h = 1e-7
    from lie_registration.estimation import so3

    def params_of_inverse(delta):
        pert = SimilarityEstimate(
            rotation=so3.exp(delta[:3]) @ est.rotation,
            translation=est.translation + delta[3:6],
            scale=est.scale + delta[6]).inverse()
        base = est.inverse()
        return np.concatenate([so3.log(pert.rotation @ base.rotation.T),
                               pert.translation - base.translation,
                               [pert.scale - base.scale]])

    for k in range(7):
        d = np.zeros(7)
        d[k] = h
        g[:, k] = (params_of_inverse(d) - params_of_inverse(-d)) / (2 * h)
    np.testing.assert_allclose(est.inverse().covariance,
                               g @ est.covariance @ g.T, rtol=1e-5,
                               atol=1e-12)


def test_from_matrix_and_json_round_trip(rng):
    """to_dict is JSON-ready and from_dict / from_matrix read it back."""
    est = _estimate(rng)
    d = json.loads(json.dumps(est.to_dict()))
    for key in ("rotation", "translation", "scale", "cost", "covariance",
                "noise_level", "iterations", "converged", "matrix"):
        assert key in d
    back = SimilarityEstimate.from_dict(d)
    np.testing.assert_allclose(back.matrix(), est.matrix(), atol=1e-15)
    np.testing.assert_allclose(back.covariance, est.covariance)
    m = SimilarityEstimate.from_matrix(est.matrix())
    assert m.scale == pytest.approx(est.scale, rel=1e-14)
    np.testing.assert_allclose(m.rotation, est.rotation, atol=1e-14)
    only_matrix = SimilarityEstimate.from_dict({"matrix": d["matrix"]})
    np.testing.assert_allclose(only_matrix.matrix(), est.matrix(),
                               atol=1e-14)
    with pytest.raises(sim.EstimationInputError, match="missing"):
        SimilarityEstimate.from_dict({"rotation": d["rotation"]})


def test_absolute_covariances_report_h_inverse(rng):
    """With absolute covariances, covariance_absolute = H^-1 ~ sigma^2 H^-1."""
    src = rng.normal(size=(200, 3)) * 4
    vs = random_covariances(rng, 200) * 1e-4
    tgt = src + 1.0 + sample_noise(rng, vs)
    est = estimate_similarity(src, tgt, np.zeros((200, 3, 3)) + 1e-12 *
                              np.eye(3), vs, absolute_covariance=True)
    assert est.noise_level == pytest.approx(1.0, rel=0.1)
    np.testing.assert_allclose(est.covariance_absolute * est.noise_level ** 2,
                               est.covariance, rtol=1e-12)
    assert "covariance_absolute" in est.to_dict()
