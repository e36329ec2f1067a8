"""Equivariance: transforming the inputs transforms the estimate accordingly."""

import numpy as np
import pytest

from lie_registration import estimate_similarity, SimilarityEstimate
from lie_registration.estimation import so3

from conftest import random_covariances, random_rotation, sample_noise


def _noisy_problem(rng, n=30, noise=1e-3):
    src = rng.normal(size=(n, 3)) * [5.0, 3.0, 2.0]
    r = random_rotation(rng)
    tgt = 1.3 * src @ r.T + [1.0, 2.0, 3.0]
    vs = random_covariances(rng, n, ratio=20.0) * noise
    vt = random_covariances(rng, n, ratio=20.0) * noise
    return src + sample_noise(rng, vs), tgt + sample_noise(rng, vt), vs, vt


def _random_transform(rng, model):
    return SimilarityEstimate(
        rotation=random_rotation(rng),
        translation=(np.zeros(3) if model == "rotation"
                     else rng.normal(size=3) * 100),
        scale=float(rng.uniform(0.2, 5.0)) if model == "similarity" else 1.0)


@pytest.mark.parametrize("model", ["similarity", "rigid", "rotation"])
def test_estimate_is_equivariant(model, rng):
    """est(S2 target, S1 source) == S2 o est o S1^-1, with the same J."""
    src, tgt, vs, vt = _noisy_problem(rng)
    base = estimate_similarity(src, tgt, vs, vt, model=model)
    for _ in range(5):
        s1 = _random_transform(rng, model)
        s2 = _random_transform(rng, model)
        if model != "similarity":
            # J is invariant only when both sides scale alike.
            s2.scale = s1.scale
        moved = estimate_similarity(
            s1.apply(src), s2.apply(tgt), s1.apply_covariances(vs),
            s2.apply_covariances(vt), model=model)
        expect = s2 @ base @ s1.inverse()
        assert so3.angle(moved.rotation @ expect.rotation.T) < 1e-9
        np.testing.assert_allclose(moved.translation, expect.translation,
                                   atol=1e-8 * max(1.0, np.abs(
                                       expect.translation).max()))
        assert moved.scale == pytest.approx(expect.scale, rel=1e-10)
        assert moved.cost == pytest.approx(base.cost, rel=1e-8)
        assert moved.noise_level == pytest.approx(base.noise_level, rel=1e-8)


def test_swapping_source_and_target_gives_the_inverse(rng):
    """
    J is symmetric under the swap, so est(b, a) == est(a, b)^-1 exactly.

    The covariances agree to first order only: Gauss-Newton drops terms
    proportional to the residuals, and which terms those are depends on the
    parameterization.  At a noise of 1e-4 they agree to 0.1 %.
    """
    src, tgt, vs, vt = _noisy_problem(rng, noise=1e-8)
    fwd = estimate_similarity(src, tgt, vs, vt)
    rev = estimate_similarity(tgt, src, vt, vs)
    inv = fwd.inverse()
    np.testing.assert_allclose(rev.matrix(), inv.matrix(), atol=1e-9)
    assert rev.cost == pytest.approx(fwd.cost, rel=1e-9)
    np.testing.assert_allclose(rev.covariance, inv.covariance,
                               rtol=1e-3, atol=1e-3 * np.abs(
                                   inv.covariance).max())
