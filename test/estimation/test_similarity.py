"""
estimate_similarity: exact recovery and equivariance.

Noise-free data: the estimator recovers the similarity exactly.  Noisy
data: transforming the inputs transforms the estimate accordingly.
"""

import numpy as np
import pytest

from lie_registration import estimate_similarity, SimilarityEstimate
from lie_registration.estimation import so3

from conftest import random_covariances, random_rotation, sample_noise

ANGLES = [None, 1e-9, 0.3, 2.0, np.pi - 1e-6, np.pi - 1e-10]
SCALES = [0.1, 0.37, 1.0, 3.3, 10.0]


def _scene(rng, model, angle, scale, n=30):
    src = rng.normal(size=(n, 3)) * [4.0, 2.0, 1.0] + rng.normal(size=3) * 50
    r = random_rotation(rng, angle)
    s = scale if model == "similarity" else 1.0
    t = np.zeros(3) if model == "rotation" else rng.normal(size=3) * 1e3
    return src, s * src @ r.T + t, r, t, s


def _assert_exact(est, r, t, s):
    assert est.converged, est.stop_reason
    assert so3.angle(est.rotation @ r.T) < 1e-10
    np.testing.assert_allclose(est.translation, t, rtol=0,
                               atol=1e-9 * max(1.0, np.abs(t).max()))
    assert abs(est.scale - s) < 1e-11 * s


@pytest.mark.parametrize("model", ["similarity", "rigid", "rotation"])
@pytest.mark.parametrize("angle", ANGLES)
@pytest.mark.parametrize("scale", SCALES)
def test_exact_recovery_from_the_closed_form_start(model, angle, scale):
    """Any R (angles near pi too), s in [0.1, 10], any t; all models."""
    rng = np.random.default_rng(hash((model, angle, scale)) % 2**32)
    src, tgt, r, t, s = _scene(rng, model, angle, scale)
    vs = random_covariances(rng, len(src), ratio=30.0)
    vt = random_covariances(rng, len(src), ratio=30.0)
    est = estimate_similarity(src, tgt, vs, vt, model=model)
    _assert_exact(est, r, t, s)
    assert est.model == model
    assert est.cost < 1e-18


@pytest.mark.parametrize("model", ["similarity", "rigid", "rotation"])
def test_exact_recovery_from_a_distant_start(model, rng):
    """LM itself converges: start 0.5 rad, 20 % scale and far in t away."""
    for angle in [0.5, 2.5, np.pi - 1e-3]:
        src, tgt, r, t, s = _scene(rng, model, angle, 2.0)
        vs = random_covariances(rng, len(src), ratio=10.0)
        vt = random_covariances(rng, len(src), ratio=10.0)
        start = SimilarityEstimate(
            rotation=so3.exp(rng.normal(size=3) * 0.3) @ r,
            translation=t + (0 if model == "rotation" else 5.0),
            scale=s * (1.2 if model == "similarity" else 1.0))
        est = estimate_similarity(src, tgt, vs, vt, model=model,
                                  initial=start)
        _assert_exact(est, r, t, s)
        assert est.iterations > 1


def test_rigid_and_rotation_models_hold_their_parameters_fixed(rng):
    """model="rigid" keeps s = 1; "rotation" keeps t = 0 and s = 1."""
    src, tgt, r, t, s = _scene(rng, "similarity", 0.4, 1.5)
    rigid = estimate_similarity(src, tgt, model="rigid")
    assert rigid.scale == 1.0
    assert np.all(rigid.covariance[6] == 0) and rigid.covariance[6, 6] == 0
    rot = estimate_similarity(src, tgt, model="rotation")
    assert rot.scale == 1.0 and np.all(rot.translation == 0)
    assert np.all(rot.covariance[3:] == 0)


def test_missing_covariances_mean_identity(rng):
    """source_cov=None and target_cov=None equal explicit identities."""
    src, tgt, r, t, s = _scene(rng, "similarity", 1.0, 2.0)
    tgt = tgt + rng.normal(size=tgt.shape) * 0.01
    eye = np.broadcast_to(np.eye(3), (len(src), 3, 3))
    a = estimate_similarity(src, tgt)
    b = estimate_similarity(src, tgt, eye, eye)
    c = estimate_similarity(src, tgt, None, np.eye(3))
    for other in (b, c):
        np.testing.assert_allclose(a.matrix(), other.matrix(), atol=1e-9)
        assert abs(a.cost - other.cost) < 1e-9 * a.cost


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
