"""The sandwich covariance and the per-pair gradients it is built from."""

import numpy as np
import pytest
from conftest import random_covariances, random_rotation, sample_noise

from lie_registration.estimation.checks import EstimationInputError
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.problem import Problem
from lie_registration.estimation.sandwich import (pair_gradients,
                                                  point_gradients,
                                                  sandwich_covariance)
from lie_registration.estimation.similarity import (cost_and_gradient,
                                                    estimate_similarity)


def _data(rng, n=400, sigma=0.01):
    src = rng.normal(size=(n, 3))
    truth = SimilarityEstimate(rotation=random_rotation(rng),
                               translation=rng.normal(size=3), scale=1.7)
    vs = random_covariances(rng, n, ratio=20.0) * sigma ** 2
    vt = random_covariances(rng, n, ratio=20.0) * sigma ** 2
    tgt = truth.apply(src + sample_noise(rng, vs)) + sample_noise(rng, vt)
    return src, tgt, vs, vt, truth


def test_point_gradients_sum_to_the_gradient(rng):
    """Summed over points, the per-point terms are Problem.gradient."""
    src, tgt, vs, vt, truth = _data(rng, n=50)
    prob = Problem(src, tgt, vs, vt, centre=True)
    tn = prob.to_normalized(truth.rotation, truth.translation, truth.scale)
    ev = prob.evaluate(truth.rotation, tn, truth.scale)
    np.testing.assert_allclose(point_gradients(ev, truth.scale).sum(axis=1),
                               prob.gradient(ev, truth.scale), rtol=1e-10,
                               atol=1e-12)


def test_pair_gradients_are_cost_and_gradient_in_original_coordinates(rng):
    """pair_gradients summed equals cost_and_gradient at any estimate."""
    src, tgt, vs, vt, truth = _data(rng, n=60)
    off = SimilarityEstimate(rotation=random_rotation(rng, 0.05)
                             @ truth.rotation,
                             translation=truth.translation + 0.01,
                             scale=truth.scale * 1.01)
    _, g = cost_and_gradient(src, tgt, vs, vt, rotation=off.rotation,
                             translation=off.translation, scale=off.scale)
    np.testing.assert_allclose(
        pair_gradients(src, tgt, vs, vt, off).sum(axis=1), g, rtol=1e-9,
        atol=1e-9 * np.abs(g).max())


def test_independent_residuals_give_the_ml_covariance(rng):
    """With one group per pair the sandwich is sigma^2 H^-1 (to ~10 %)."""
    src, tgt, vs, vt, _ = _data(rng, n=3000)
    est = estimate_similarity(src, tgt, vs, vt)
    sw = sandwich_covariance(src, tgt, vs, vt, est, np.arange(len(src)))
    ratio = np.sqrt(np.diag(sw) / np.diag(est.covariance))
    assert np.all(np.abs(ratio - 1.0) < 0.1), ratio


def test_correlated_residuals_are_seen_by_groups(rng):
    """Errors shared within groups widen the sandwich, not sigma^2 H^-1."""
    n, size = 2000, 50
    src = rng.normal(size=(n, 3))
    groups = np.arange(n) // size
    shared = rng.normal(size=(n // size, 3))[groups] * 0.02
    tgt = src + shared + rng.normal(size=(n, 3)) * 0.002
    est = estimate_similarity(src, tgt)
    sw = sandwich_covariance(src, tgt, None, None, est, groups)
    # Translation: the mean of 40 shared offsets of 0.02 / sqrt(3)-ish.
    ml_sd = np.sqrt(np.diag(est.covariance)[3:6])
    sw_sd = np.sqrt(np.diag(sw)[3:6])
    assert np.all(sw_sd > 3.0 * ml_sd), (sw_sd, ml_sd)
    np.testing.assert_allclose(sw_sd, 0.02 / np.sqrt(n // size), rtol=0.5)


def test_too_few_groups_are_refused(rng):
    """Fewer than 4p groups cannot estimate a p x p covariance."""
    src, tgt, vs, vt, _ = _data(rng, n=100)
    est = estimate_similarity(src, tgt, vs, vt)
    with pytest.raises(EstimationInputError, match="too few"):
        sandwich_covariance(src, tgt, vs, vt, est, np.arange(100) % 20)
    with pytest.raises(EstimationInputError, match="groups must be"):
        sandwich_covariance(src, tgt, vs, vt, est, np.zeros(5, dtype=int))
