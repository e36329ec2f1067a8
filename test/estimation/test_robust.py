"""robust_similarity: outliers among given pairs, bounds, bad input."""

import numpy as np
import pytest

from lie_registration import robust_similarity, SimilarityEstimate
from lie_registration.clouds import meshes
from lie_registration.estimation import so3
from lie_registration.estimation.checks import EstimationInputError
from lie_registration.estimation.robust import (robust_estimate,
                                                TooFewInliersError)
from lie_registration.estimation.similarity import estimate_similarity


@pytest.fixture(scope="module")
def mesh():
    """Return the five-primitive object (0.2 m)."""
    return meshes.object_mesh()


_errors = meshes.pose_errors


def _success(est, truth, extent):
    rot, tra, sc = _errors(est, truth, extent)
    return rot < 2.0 and tra < 0.02 and sc < 0.01


@pytest.mark.parametrize("model", ["similarity", "rigid", "rotation"])
def test_noise_free_exact_recovery_with_half_outliers(model):
    """Exact pairs plus 50 % random ones: the truth, the inliers exactly."""
    rng = np.random.default_rng(1)
    n = 200
    src = rng.normal(size=(n, 3))
    s = {"similarity": 1.7, "rigid": 1.0, "rotation": 1.0}[model]
    t = np.zeros(3) if model == "rotation" else np.array([0.5, -2.0, 3.0])
    r = so3.exp([2.5, -0.4, 0.9])                      # 2.7 rad
    tgt = s * src @ r.T + t
    wrong = rng.choice(n, n // 2, replace=False)
    tgt[wrong] = rng.normal(size=(len(wrong), 3)) * 2 * s + t
    est = robust_similarity(src, tgt, model=model, noise_bound=1e-6)
    truth = np.ones(n, bool)
    truth[wrong] = False
    assert np.array_equal(est.inliers, truth)
    assert np.allclose(est.rotation, r, atol=1e-9)
    assert np.allclose(est.translation, t, atol=1e-8)
    assert est.scale == pytest.approx(s, rel=1e-10)
    assert est.num_points == n // 2


def test_outlier_rates_up_to_95_percent(mesh):
    """Anisotropic noise, random s in [0.5, 2]: correct, error as ML's."""
    rng = np.random.default_rng(7)
    for rate in (0.0, 0.5, 0.9, 0.95):
        for _ in range(2):
            c = meshes.correspondences(mesh, 600, rng, outlier_rate=rate)
            est = robust_similarity(c.source, c.target, c.source_cov,
                                    c.target_cov)
            assert _success(est, c.truth, c.extent), rate
            assert not est.degenerate, est.degeneracy
            found = est.inliers
            # every true inlier found (but the 0.1 % beyond the bound)
            assert (found & c.inliers).sum() >= 0.99 * c.inliers.sum() - 1
            oracle = estimate_similarity(
                c.source[c.inliers], c.target[c.inliers],
                c.source_cov[c.inliers], c.target_cov[c.inliers])
            ours = _errors(est, c.truth, c.extent)
            best = _errors(oracle, c.truth, c.extent)
            # the few wrong matches that land within the bound move
            # the estimate by a fraction of its own uncertainty
            assert ours[0] <= 1.5 * best[0] + 0.02, rate


def test_anisotropic_covariances_decide_what_an_outlier_is():
    """An offset along a long covariance axis is kept, across it not."""
    rng = np.random.default_rng(3)
    n = 60
    src = rng.uniform(-1, 1, size=(n, 3))
    tgt = src.copy()
    # every point noise-free but elongated along z (sd 0.1 along, 1e-3
    # across); two pairs are displaced by 0.2 (2 sd along z, 200 sd in x)
    vt = np.broadcast_to(np.diag([1e-6, 1e-6, 1e-2]), (n, 3, 3))
    tgt[0, 2] += 0.2
    tgt[1, 0] += 0.2
    est = robust_similarity(src, tgt, None, vt)
    assert est.inliers[0] and not est.inliers[1]
    assert est.inliers.sum() == n - 1
    # with isotropic covariances of the same volume both go the same way
    iso = robust_similarity(src, tgt, None, np.eye(3) * 1e-4 ** (2 / 3)
                            * 1e-2 ** (1 / 3))
    assert iso.inliers[0] == iso.inliers[1]


def test_default_bound_keeps_999_permille_of_inliers(mesh):
    """No outliers: about 0.1 % of true pairs fall beyond chi2(3) 99.9 %."""
    rng = np.random.default_rng(11)
    c = meshes.correspondences(mesh, 2000, rng)
    est, rep = robust_estimate(c.source, c.target, c.source_cov,
                               c.target_cov)
    assert rep.noise_bound == pytest.approx(4.0331, abs=1e-3)
    assert 2000 - est.inliers.sum() <= 10
    assert rep.graph_size == 2000


def test_larger_problems_sample_the_graph(mesh):
    """N above max_graph: the graph is a sample, every pair is classified."""
    rng = np.random.default_rng(12)
    c = meshes.correspondences(mesh, 1500, rng, outlier_rate=0.6)
    est, rep = robust_estimate(c.source, c.target, c.source_cov,
                               c.target_cov, max_graph=500)
    assert rep.graph_size == 500
    assert _success(est, c.truth, c.extent)
    assert (est.inliers & c.inliers).sum() >= 0.99 * c.inliers.sum()
    assert (est.inliers & ~c.inliers).sum() <= 0.02 * (~c.inliers).sum()


def test_pure_outliers_are_flagged_not_answered():
    """Random pairs: an error or a degenerate flag, never a silent answer."""
    rng = np.random.default_rng(5)
    src = rng.normal(size=(300, 3))
    tgt = rng.normal(size=(300, 3))
    try:
        est = robust_similarity(src, tgt, noise_bound=0.01)
    except TooFewInliersError as err:
        assert "consistent" in str(err)
    else:
        assert est.degenerate
        assert "chance" in est.degeneracy


def test_inliers_survive_dict_round_trip_and_inverse():
    """to_dict writes inlier indices; from_dict and inverse keep the mask."""
    rng = np.random.default_rng(2)
    src = rng.normal(size=(40, 3))
    tgt = src @ so3.exp([0.1, 0.2, 0.3]).T
    tgt[:5] += 10.0
    est = robust_similarity(src, tgt, noise_bound=1e-6)
    d = est.to_dict()
    assert d["inliers"] == list(range(5, 40))
    assert d["num_correspondences"] == 40
    back = SimilarityEstimate.from_dict(d)
    assert np.array_equal(back.inliers, est.inliers)
    assert np.array_equal(est.inverse().inliers, est.inliers)


@pytest.mark.parametrize("kwargs,match", [
    ({}, "noise_bound is needed"),
    ({"noise_bound": -1.0}, "noise_bound must be a positive number"),
    ({"noise_bound": float("nan")}, "noise_bound must be a positive"),
    ({"noise_bound": 0.1, "model": "affine"}, "model must be one of"),
])
def test_bad_arguments(kwargs, match):
    """Missing or invalid noise_bound and model name the argument."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(10, 3))
    with pytest.raises(EstimationInputError, match=match):
        robust_similarity(x, x, **kwargs)


def test_bad_points():
    """Shapes, NaN, N < 3 and coincident points raise with the reason."""
    x = np.random.default_rng(0).normal(size=(10, 3))
    with pytest.raises(EstimationInputError, match=r"shape \(N, 3\)"):
        robust_similarity(x[:, :2], x, noise_bound=1.0)
    bad = x.copy()
    bad[3, 1] = np.nan
    with pytest.raises(EstimationInputError, match="non-finite"):
        robust_similarity(bad, x, noise_bound=1.0)
    with pytest.raises(EstimationInputError, match="at least 3"):
        robust_similarity(x[:2], x[:2], noise_bound=1.0)
    same = np.ones((10, 3))
    with pytest.raises(EstimationInputError, match="coincide"):
        robust_similarity(same, x, noise_bound=1.0)
    with pytest.raises(EstimationInputError, match="source_cov"):
        robust_similarity(x, x, -np.eye(3), noise_bound=1.0)


def test_too_few_consistent_pairs_raise():
    """Three pairs, one of them wrong: fewer than a model needs."""
    src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    tgt = np.array([[0.0, 0, 0], [1, 0, 0], [0, 5, 0]])
    with pytest.raises(TooFewInliersError, match="needs 3|fit one"):
        robust_similarity(src, tgt, model="rigid", noise_bound=1e-3)


def test_absolute_covariance_follows_the_default_bound(mesh):
    """Covariances and the default bound: covariance_absolute is reported."""
    rng = np.random.default_rng(8)
    c = meshes.correspondences(mesh, 100, rng, outlier_rate=0.3)
    est = robust_similarity(c.source, c.target, c.source_cov, c.target_cov)
    assert est.covariance_absolute is not None
    own = robust_similarity(c.source, c.target, c.source_cov, c.target_cov,
                            noise_bound=5.0)
    assert own.covariance_absolute is None
    assert own.inliers.sum() >= est.inliers.sum()
