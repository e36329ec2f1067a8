"""What a sparse sampling adds to the covariance (registration/sampling_terms)."""

import numpy as np
from scipy.stats import chi2

from lie_registration import RegistrationConfig, register
from lie_registration.clouds import shape_kernels, simulate
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.covariance import \
    neighbourhood_covariances_numpy
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.sandwich import pair_gradients
from lie_registration.registration import sampling_terms, verdict
from lie_registration.registration.correspondence import (
    LINE_RATIO, PAIR_K, plane_tilts_numpy, PLANE_EPSILON)
from lie_registration.registration.uncertainty import grid_groups


def test_tilt_sd_is_the_fitted_planes_prediction_variance():
    """Monte Carlo of dn . u for a plane fitted to k noisy points."""
    rng = np.random.default_rng(3)
    k, sigma, trials = 10, 0.01, 4000
    base = rng.uniform(-1.0, 1.0, size=(k, 2)) * [0.5, 0.2]   # anisotropic
    u = np.array([0.3, 0.25, 0.0])          # reaches across the short axis
    got, want = [], []
    for _ in range(trials):
        pts = np.c_[base, rng.normal(size=k) * sigma]
        d = pts - pts.mean(axis=0)
        values, vectors = np.linalg.eigh(d.T @ d / k)
        n = vectors[:, 0] * np.sign(vectors[2, 0])
        got.append(n @ u)                  # the normal residual of u
        _, tilts = plane_tilts_numpy((d.T @ d / k)[None], k)
        want.append(sampling_terms.tilt_sd(tilts, u[None])[0])
    # The neighbourhood's normal spread l0 estimates sigma^2 (k - 3) / k.
    ratio = np.var(got) / (np.mean(np.square(want)) * k / (k - 3))
    assert abs(ratio - 1.0) < 0.1, ratio
    # A line has no normal in the pair model: no term.
    normal, tilts = plane_tilts_numpy(
        np.diag([1.0, 1e-6, 1e-8])[None], k)
    assert not normal.any()
    assert sampling_terms.tilt_sd(tilts, u[None])[0] == 0.0


def test_along_gradient_is_the_along_surface_residuals_share():
    """All of the gradient for offsets along a plane, none across it."""
    rng = np.random.default_rng(5)
    xy = rng.uniform(-1.0, 1.0, size=(400, 2))
    tilt = so3.exp([0.3, -0.2, 0.1])
    source = np.c_[xy, np.zeros(400)] @ tilt.T      # an exact plane
    normal = tilt[:, 2]
    cov = np.tile(np.diag([0.01, 0.01, 1e-5]), (400, 1, 1))
    cov = tilt @ cov @ tilt.T
    pairs = (np.arange(400), np.arange(400))
    est = SimilarityEstimate()
    planes = sampling_terms.array_planes((np.tile(normal, (400, 1)),
                                          np.zeros((400, 3, 3))))
    for shift, share in ((tilt @ [0.03, -0.02, 0.0], 1.0),
                         (0.01 * normal, 0.0)):
        target = source + shift
        terms = sampling_terms.SamplingTerms(source, target, cov, cov, est,
                                             pairs, (None, planes))
        full = pair_gradients(source, target, cov, cov, est, pairs,
                              np.zeros(400, dtype=np.int64), 1)[:, 0]
        np.testing.assert_allclose(terms.along_gradient(est), share * full,
                                   atol=0.02 * np.abs(full).max())


def test_held_displacement_solves_the_held_stiffness():
    """The displacement b = (A - H_in)^-1 F, the held part floored."""
    a = np.diag([4.0, 3.0])
    force = np.array([3.0, 4.0])
    np.testing.assert_allclose(sampling_terms.held_displacement(
        a, np.diag([1.0, 1.0]), force), [1.0, 2.0])
    floor = sampling_terms.HELD_FLOOR
    np.testing.assert_allclose(sampling_terms.held_displacement(
        a, np.diag([3.9, 0.0]), force), [3.0 / (4.0 * floor), 4.0 / 3.0])


def _street(i, rng):
    yaw = rng.uniform(-0.1, 0.1)
    target = simulate.pose(yaw, (rng.uniform(1.0, 2.0),
                                 rng.uniform(-0.4, 0.4), 1.8))
    source = simulate.pose(rng.uniform(-0.05, 0.05),
                           (rng.uniform(-0.3, 0.3), 0.0, 1.8))
    src, tgt, truth = simulate.lidar_pair(
        100 + i, source_pose=source, target_pose=target,
        outlier_fraction=0.05)
    return Cloud(src.points), Cloud(tgt.points), truth


def test_16_beam_street_covariance_is_calibrated():
    """Median d^2 within [0.5, 2] x chi-square's on 16-beam street scans."""
    rng = np.random.default_rng(7)
    d2, pitch = [], []
    for i in range(6):
        src, tgt, truth = _street(i, rng)
        est = register(src, tgt, RegistrationConfig()).estimate
        err = np.r_[so3.log(truth.rotation @ est.rotation.T),
                    truth.translation - est.translation,
                    truth.scale - est.scale]
        d2.append(err @ np.linalg.solve(est.covariance, err))
        pitch.append(err[1] / np.sqrt(est.covariance[1, 1]))
    ratio = np.median(d2) / chi2.median(7)
    assert 0.5 <= ratio <= 2.0, (ratio, d2)
    # No standardized pitch error beyond what 6 draws of N(0, 1) reach.
    assert np.max(np.abs(pitch)) < 3.5, pitch


def test_tilt_meat_of_a_subsample_is_all_pairs_meat_on_average():
    """Cells scaled by 1/f, less the part the subsampling adds."""
    rng = np.random.default_rng(11)
    n = 3000
    source = np.c_[rng.uniform(-5.0, 5.0, size=(n, 2)), np.zeros(n)]
    target = source + np.c_[rng.normal(size=(n, 2)) * 0.05,
                            rng.normal(size=n) * 0.01]
    cov = np.tile(np.diag([0.01, 0.01, 1e-4]), (n, 1, 1))
    tilts = np.zeros((n, 3, 3))
    tilts[:, :2, :2] = np.diag([0.02, 0.05])
    planes = sampling_terms.array_planes((np.tile([0.0, 0.0, 1.0], (n, 1)),
                                          tilts))
    terms = sampling_terms.SamplingTerms(
        source, target, cov, cov, SimilarityEstimate(),
        (np.arange(n), np.arange(n)), (planes, planes))
    labels = grid_groups(target, 2.0)
    count = int(labels.max()) + 1
    full = terms.tilt_meat(labels, count)
    draws = []
    for _ in range(40):
        rows = rng.permutation(n)[:n // 4]
        draws.append(terms.subset(rows).tilt_meat(labels[rows], count, 0.25))
    mean = np.mean(draws, axis=0)
    # The tilt of a z-plane's normals moves w1, w2, t3 (and s).
    seen = np.diag(full) > 1e-3 * np.diag(full).max()
    assert seen[[0, 1, 5]].all() and not seen[[2, 3, 4]].any()
    ratio = np.diag(mean)[seen] / np.diag(full)[seen]
    assert np.all(np.abs(ratio - 1.0) < 0.1), ratio


def test_the_verdict_judges_the_spread_without_the_pull():
    """A b of 3 deg in rotation: "failed" with it, "ok" on the spread."""
    spread = np.diag([1e-6] * 6 + [1e-8])
    bias = np.r_[np.radians(3.0), np.zeros(6)]
    est = SimilarityEstimate(covariance=spread + np.outer(bias, bias))
    for given, failed in ((None, 1), (spread, 0)):
        ev, bad, doubtful = {}, [], []
        verdict.precision_evidence(est, 10.0, ev, bad, doubtful, given)
        assert len(bad) == failed and not doubtful, (bad, doubtful)


def test_the_pair_model_kernel_gives_the_planes_of_the_numpy_twin():
    """Normals and tilts from the pair-shape pass: planes, lines, blobs."""
    rng = np.random.default_rng(13)
    for pts in (rng.normal(size=(400, 3)) * [1.0, 1.0, 0.01],
                np.c_[np.linspace(0, 10, 200), np.zeros((200, 2))]
                + rng.normal(size=(200, 3)) * 1e-4,
                rng.normal(size=(300, 3))):
        nbr, _ = NeighbourIndex(pts).knn(pts, PAIR_K)
        _, (normal, tilt) = shape_kernels.pair_shapes(
            pts, nbr, 0.01, LINE_RATIO, PLANE_EPSILON, True)
        twin_n, twin_t = plane_tilts_numpy(
            neighbourhood_covariances_numpy(pts, nbr), PAIR_K)
        np.testing.assert_array_equal(normal.any(axis=1),
                                      twin_n.any(axis=1))
        np.testing.assert_allclose(normal, twin_n, atol=1e-8)
        np.testing.assert_allclose(tilt, twin_t,
                                   atol=1e-8 * np.abs(twin_t).max())
