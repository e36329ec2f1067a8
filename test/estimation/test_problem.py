"""The exact gradient and the Gauss-Newton Hessian against central differences."""

import numpy as np
import pytest

from lie_registration import estimation as sim
from lie_registration.estimation.problem import Problem
from lie_registration.estimation import so3

from conftest import random_covariances, random_rotation


def _perturb(r, t, s, k, h):
    """Move component k of (w, t, s) by h (left perturbation for w)."""
    step = np.zeros(7)
    step[k] = h
    return so3.exp(step[:3]) @ r, t + step[3:6], s + step[6]


def _numeric_gradient(src, tgt, vs, vt, r, t, s, h=1e-6):
    out = np.empty(7)
    for k in range(7):
        hk = h * (s if k == 6 else 1.0)
        rp, tp, sp = _perturb(r, t, s, k, hk)
        rm, tm, sm = _perturb(r, t, s, k, -hk)
        jp, _ = sim.cost_and_gradient(src, tgt, vs, vt, rotation=rp,
                                      translation=tp, scale=sp)
        jm, _ = sim.cost_and_gradient(src, tgt, vs, vt, rotation=rm,
                                      translation=tm, scale=sm)
        out[k] = (jp - jm) / (2 * hk)
    return out


def _random_state(rng, n=25, scale=1.7):
    src = rng.normal(size=(n, 3)) * 2.0
    r = random_rotation(rng)
    t = rng.normal(size=3)
    # Far from the solution: residuals of order 1, so every term counts.
    tgt = scale * src @ r.T + t + rng.normal(size=(n, 3))
    vs = random_covariances(rng, n, ratio=20.0)
    vt = random_covariances(rng, n, ratio=20.0)
    r0 = so3.exp(rng.normal(size=3) * 0.3) @ r
    return src, tgt, vs, vt, r0, t + rng.normal(size=3), scale * 1.2


@pytest.mark.parametrize("seed", range(6))
def test_every_gradient_component_matches_central_differences(seed):
    """Eqs. (19), (20) and dJ/ds with dW/ds, at random points."""
    rng = np.random.default_rng(seed)
    src, tgt, vs, vt, r, t, s = _random_state(rng)
    _, g = sim.cost_and_gradient(src, tgt, vs, vt, rotation=r,
                                 translation=t, scale=s)
    num = _numeric_gradient(src, tgt, vs, vt, r, t, s)
    np.testing.assert_allclose(g, num, rtol=1e-6, atol=1e-7 * np.abs(
        num).max())


def test_scale_derivative_needs_the_dW_ds_term():
    """Eq. (21) as printed (no dW/ds) misses the central difference."""
    rng = np.random.default_rng(42)
    src, tgt, vs, vt, r, t, s = _random_state(rng)
    _, g = sim.cost_and_gradient(src, tgt, vs, vt, rotation=r,
                                 translation=t, scale=s)
    prob = Problem(src, tgt, vs, vt, centre=False)
    ev = prob.evaluate(r, prob.to_normalized(r, t, s), s)
    printed = -np.einsum("ij,ij->", ev.q, ev.u)          # Eq. (21) as printed
    num = _numeric_gradient(src, tgt, vs, vt, r, t, s)[6]
    assert abs(g[6] - num) < 1e-6 * abs(num)
    assert abs(printed - num) > 1e-2 * abs(num)


@pytest.mark.parametrize("model", ["similarity", "rigid", "rotation"])
def test_gauss_newton_hessian_is_exact_at_zero_residual(model, rng):
    """
    At noise-free data H (Eqs. (23)-(31), (30) corrected) is the Hessian.

    With every e_a = 0 the terms Gauss-Newton drops vanish, so H must equal
    the central-difference Jacobian of the exact gradient.
    """
    n = 15
    src = rng.normal(size=(n, 3)) * 3.0
    r = random_rotation(rng)
    s = 2.5 if model == "similarity" else 1.0
    t = np.zeros(3) if model == "rotation" else rng.normal(size=3) * 4
    tgt = s * src @ r.T + t
    vs = random_covariances(rng, n)
    vt = random_covariances(rng, n)
    est = sim.estimate_similarity(src, tgt, vs, vt, model=model)
    idx = list(sim.MODELS[model])
    num = np.zeros((7, 7))
    h = 1e-5
    for k in idx:
        rp, tp, sp = _perturb(est.rotation, est.translation, est.scale, k, h)
        rm, tm, sm = _perturb(est.rotation, est.translation, est.scale, k,
                              -h)
        gp = sim.cost_and_gradient(src, tgt, vs, vt, rotation=rp,
                                   translation=tp, scale=sp)[1]
        gm = sim.cost_and_gradient(src, tgt, vs, vt, rotation=rm,
                                   translation=tm, scale=sm)[1]
        num[:, k] = (gp - gm) / (2 * h)
    sub = np.ix_(idx, idx)
    np.testing.assert_allclose(est.hessian[sub], num[sub], rtol=1e-6,
                               atol=1e-6 * np.abs(num).max())
    assert np.all(np.linalg.eigvalsh(est.hessian[sub]) > 0)
    np.testing.assert_allclose(est.hessian, est.hessian.T, atol=1e-9 *
                               np.abs(est.hessian).max())
