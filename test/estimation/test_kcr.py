"""Monte Carlo: the ML estimate attains the KCR bound; the closed form does not."""

import numpy as np
import pytest

from lie_registration import estimation as sim
from lie_registration.estimation import so3

from conftest import random_covariances, random_rotation, sample_noise

TRIALS = 1000
SIGMA = 0.01


def _monte_carlo(model, seed=7):
    rng = np.random.default_rng(seed)
    n = 40
    src = rng.uniform(-1, 1, size=(n, 3)) * [10.0, 6.0, 3.0] + [30, -5, 2]
    r = random_rotation(rng, 0.8)
    s = 1.4 if model == "similarity" else 1.0
    t = np.array([2.0, -1.0, 0.5]) if model != "rotation" else np.zeros(3)
    tgt = s * src @ r.T + t
    # Strongly anisotropic (1:100) and inhomogeneous normalized covariances.
    vs = random_covariances(rng, n, ratio=100.0)
    vt = random_covariances(rng, n, ratio=100.0)
    kcr = sim.kcr_bound(src, r, s, vs, vt, model=model, noise_level=SIGMA)
    err_ml, err_cf, cov_ml, sig = [], [], [], []
    for _ in range(TRIALS):
        a = src + SIGMA * sample_noise(rng, vs)
        b = tgt + SIGMA * sample_noise(rng, vt)
        ml = sim.estimate_similarity(a, b, vs, vt, model=model)
        if model == "rotation":
            cf = sim.SimilarityEstimate(rotation=sim.svd_rotation(a, b))
        else:
            cf = sim.closed_form_similarity(
                a, b, with_scale=(model == "similarity"))
        for est, out in ((ml, err_ml), (cf, err_cf)):
            out.append(np.concatenate([so3.log(est.rotation @ r.T),
                                       est.translation - t,
                                       [est.scale - s]]))
        cov_ml.append(ml.covariance)
        sig.append(ml.noise_level)
    return (kcr, np.array(err_ml), np.array(err_cf), np.mean(cov_ml, axis=0),
            np.mean(sig))


def _rms(err, sl):
    return np.sqrt(np.mean(np.sum(err[:, sl] ** 2, axis=1)))


BLOCKS = {"rotation": slice(0, 3), "translation": slice(3, 6),
          "scale": slice(6, 7)}


@pytest.mark.parametrize("model", ["similarity", "rigid", "rotation"])
def test_ml_attains_the_kcr_bound(model):
    """RMS error of w, t, s within sampling error (~3 %) of the bound."""
    kcr, err_ml, err_cf, cov_mean, sigma_hat = _monte_carlo(model)
    free = sim.MODELS[model]
    for name, sl in BLOCKS.items():
        if sl.start not in free:
            continue
        bound = np.sqrt(np.trace(kcr[sl, sl]))
        ratio = _rms(err_ml, sl) / bound
        # 1000 trials: the RMS has a relative standard error of about
        # 1/sqrt(2 * 1000 * dof) <= 2.2 %; 0.93-1.07 is three of those.
        assert 0.93 < ratio < 1.07, (name, ratio)
        # The reported covariance agrees with the bound on average.
        assert 0.9 < np.sqrt(np.trace(cov_mean[sl, sl])) / bound < 1.1
    # sigma_hat = sqrt(2J / (3N - p)) estimates the noise level.
    assert abs(sigma_hat / SIGMA - 1) < 0.02


def test_isotropic_closed_form_is_clearly_worse():
    """Under anisotropic noise Method 1 misses the bound by a wide margin."""
    kcr, err_ml, err_cf, _, _ = _monte_carlo("similarity")
    for name, sl in BLOCKS.items():
        bound = np.sqrt(np.trace(kcr[sl, sl]))
        assert _rms(err_cf, sl) > 1.4 * bound, name
        assert _rms(err_cf, sl) > 1.4 * _rms(err_ml, sl), name
