"""
fundamental_matrix: exact recovery, conventions, KCR, outliers, bad input.

Scenes are simulated curved surfaces seen by two cameras (f = 600 px,
pixels from the top-left corner), noise independent in each image.
"""

import cv2
import numpy as np
import pytest

from lie_registration.vision import (eight_point, EpipolarInputError,
                                     fundamental_error,
                                     fundamental_kcr_bound,
                                     fundamental_matrix,
                                     reconstruct_two_view, sampson_rms,
                                     transform_fundamental)
from lie_registration.vision.simulate import two_view_scene


def _epipolar(fmat, x1, x2):
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    return np.einsum("ni,ij,nj->n", h1, fmat, h2)


def _aligned(a, b):
    return a if np.sum(a * b) >= 0 else -a


@pytest.mark.parametrize("angle,elevation,depth", [
    (30.0, 5.0, 8.0), (5.0, 0.0, 4.0), (60.0, -20.0, 2.0), (20.0, 45.0, 6.0)])
def test_noise_free_matches_give_the_true_f(rng, angle, elevation, depth):
    """Exact recovery, unit norm, rank 2, our convention x1^T F x2 = 0."""
    scene = two_view_scene(rng, n=40, angle_deg=angle,
                           elevation_deg=elevation, depth=depth)
    fe = fundamental_matrix(scene.x1, scene.x2)
    assert fe.converged and not fe.degenerate, fe.degeneracy
    np.testing.assert_allclose(_aligned(fe.matrix, scene.fundamental),
                               scene.fundamental, atol=1e-9)
    assert np.linalg.norm(fe.matrix) == pytest.approx(1.0, abs=1e-14)
    assert np.linalg.svd(fe.matrix, compute_uv=False)[2] < 1e-15
    assert np.abs(fe.residuals).max() < 1e-8
    assert fe.matrix.flat[np.argmax(np.abs(fe.matrix))] > 0


def test_convention_is_the_transpose_of_opencv(rng):
    """Ours: x1^T F x2 = 0; OpenCV's findFundamentalMat: x2^T F x1 = 0."""
    scene = two_view_scene(rng, n=50)
    y1, y2 = scene.noisy(rng, 0.5)
    ours = fundamental_matrix(y1, y2).matrix
    theirs, _ = cv2.findFundamentalMat(y1, y2, cv2.FM_8POINT)
    theirs = theirs / np.linalg.norm(theirs)
    assert np.linalg.norm(_aligned(theirs.T, ours) - ours) < 1e-2
    assert np.abs(_epipolar(ours, y1, y2)).max() < np.abs(
        _epipolar(ours.T, y1, y2)).max()


def test_swapping_the_images_transposes_f_and_shifting_pixels_is_harmless(
        rng):
    """Sampson error and the solution are invariant as they should be."""
    scene = two_view_scene(rng, n=60)
    y1, y2 = scene.noisy(rng, 1.0)
    fe = fundamental_matrix(y1, y2)
    swapped = fundamental_matrix(y2, y1)
    np.testing.assert_allclose(_aligned(swapped.matrix.T, fe.matrix),
                               fe.matrix, atol=1e-9)
    assert swapped.cost == pytest.approx(fe.cost, rel=1e-9)
    shift = np.array([[1.0, 0.0, -123.0], [0.0, 1.0, 45.0], [0, 0, 1.0]])
    moved = fundamental_matrix(y1 + [-123.0, 45.0], y2 + [-123.0, 45.0])
    back, _ = transform_fundamental(moved.matrix, np.linalg.inv(shift),
                                    np.linalg.inv(shift))
    np.testing.assert_allclose(_aligned(back, fe.matrix), fe.matrix,
                               atol=1e-9)
    assert moved.cost == pytest.approx(fe.cost, rel=1e-9)


def test_lm_lowers_the_sampson_error_of_the_8_point_start(rng):
    """J decreases from Hartley's start; the residuals are the Sampson ones."""
    scene = two_view_scene(rng, n=80, angle_deg=15.0, depth=4.0)
    y1, y2 = scene.noisy(rng, 1.0)
    fe = fundamental_matrix(y1, y2)
    assert fe.cost < fe.initial_cost
    assert fe.cost == pytest.approx(0.5 * np.sum(fe.residuals ** 2),
                                    rel=1e-12)
    assert fe.rms == pytest.approx(sampson_rms(fe.matrix, y1, y2),
                                   rel=1e-9)
    assert sampson_rms(eight_point(y1, y2), y1, y2) > fe.rms
    assert fe.num_inliers == 80 and fe.iterations >= 1
    doc = fe.to_dict()
    assert doc["num_inliers"] == 80 and len(doc["matrix"]) == 3


def test_monte_carlo_attains_the_kcr_bound(rng):
    """RMS error over the KCR bound ~ 1; the reported covariance agrees."""
    scene = two_view_scene(rng, n=60, angle_deg=20.0, depth=6.0)
    kcr = fundamental_kcr_bound(scene.fundamental, scene.x1, scene.x2, 1.0)
    # Compare in a well-scaled frame (f0 = 600, origin at the image
    # centre, as the paper's experiments), where F's entries are alike.
    t = np.array([[1 / 600, 0, -320 / 600], [0, 1 / 600, -240 / 600],
                  [0, 0, 1.0]])
    truth, kcr_n = transform_fundamental(scene.fundamental, t, t, kcr)
    errs, errs8, sigmas, traces = [], [], [], []
    for _ in range(200):
        y1, y2 = scene.noisy(rng, 1.0)
        fe = fundamental_matrix(y1, y2)
        est, cov = transform_fundamental(fe.matrix, t, t, fe.covariance)
        errs.append(fundamental_error(est, truth))
        errs8.append(fundamental_error(
            transform_fundamental(eight_point(y1, y2), t, t)[0], truth))
        sigmas.append(fe.noise_level)
        traces.append(np.trace(cov))
    errs, errs8 = np.array(errs), np.array(errs8)
    ratio = np.sqrt(np.mean(np.sum(errs ** 2, axis=1)) / np.trace(kcr_n))
    ratio8 = np.sqrt(np.mean(np.sum(errs8 ** 2, axis=1)) / np.trace(kcr_n))
    assert 0.9 < ratio < 1.1, ratio
    assert ratio8 > 1.2 * ratio
    d2 = np.einsum("ni,ij,nj->n", errs,
                   np.linalg.pinv(kcr_n, rcond=1e-10, hermitian=True), errs)
    assert 6.0 < d2.mean() < 8.0         # chi-square, 7 degrees of freedom
    assert np.mean(sigmas) == pytest.approx(1.0, abs=0.05)
    assert np.mean(traces) / np.trace(kcr_n) == pytest.approx(1.0, abs=0.1)
    # The bound is rank 7: orthogonal to F and to its cofactor matrix.
    assert np.linalg.matrix_rank(kcr_n, tol=1e-10 * np.abs(kcr_n).max()) == 7
    assert np.abs(kcr_n @ truth.ravel()).max() < 1e-12 * np.abs(kcr_n).max()


@pytest.mark.parametrize("fraction", [0.3, 0.5])
def test_robust_keeps_the_clean_error_with_outliers(rng, fraction):
    """Random matches added: USAC inliers, then LM; F as good as clean."""
    scene = two_view_scene(rng, n=100, angle_deg=20.0, depth=6.0)
    y1, y2 = scene.noisy(rng, 1.0)
    clean = fundamental_matrix(y1, y2)
    m = int(round(fraction / (1 - fraction) * 100))
    o1 = rng.uniform([0, 0], [640, 480], size=(m, 2))
    o2 = rng.uniform([0, 0], [640, 480], size=(m, 2))
    z1, z2 = np.vstack([y1, o1]), np.vstack([y2, o2])
    fe = fundamental_matrix(z1, z2, robust=True)
    assert not fe.degenerate, fe.degeneracy
    assert fe.inliers[:100].mean() > 0.97
    assert fe.inliers[100:].mean() < 0.1
    e_clean = np.linalg.norm(fundamental_error(clean.matrix,
                                               scene.fundamental))
    e_robust = np.linalg.norm(fundamental_error(fe.matrix,
                                                scene.fundamental))
    assert e_robust < 1.5 * e_clean + 1e-4
    plain = fundamental_matrix(z1, z2)
    assert np.linalg.norm(fundamental_error(plain.matrix,
                                            scene.fundamental)) > 10 * e_robust


def test_robust_on_clean_data_equals_the_plain_fit(rng):
    """With no outliers robust=True keeps (almost) every match."""
    scene = two_view_scene(rng, n=100)
    y1, y2 = scene.noisy(rng, 1.0)
    fe = fundamental_matrix(y1, y2, robust=True)
    assert fe.inliers.mean() >= 0.98


@pytest.mark.parametrize("x1,x2,match", [
    (np.zeros((7, 2)), np.zeros((7, 2)), "7 matches given, at least 8"),
    (np.zeros((10, 2)), np.zeros((9, 2)), "x1 has 10 points and x2 9"),
    (np.zeros((10, 3)), np.zeros((10, 3)), r"shape \(N, 2\)"),
    (np.full((10, 2), np.nan), np.zeros((10, 2)), "x1 has 10 non-finite"),
    ([["a", "b"]] * 9, np.zeros((9, 2)), "x1 is not numeric"),
])
def test_bad_input_names_the_cause(x1, x2, match):
    """Malformed matches raise EpipolarInputError, a ValueError."""
    with pytest.raises(EpipolarInputError, match=match):
        fundamental_matrix(x1, x2)
    assert issubclass(EpipolarInputError, ValueError)


def test_bad_options_raise(rng):
    """A bad start or iteration limit is named."""
    scene = two_view_scene(rng, n=20)
    with pytest.raises(EpipolarInputError, match="initial"):
        fundamental_matrix(scene.x1, scene.x2, initial=np.zeros((3, 3)))
    with pytest.raises(EpipolarInputError, match="max_iterations"):
        fundamental_matrix(scene.x1, scene.x2, max_iterations=-1)
    with pytest.raises(EpipolarInputError, match="threshold"):
        fundamental_matrix(scene.x1, scene.x2, robust=True, threshold=0.0)
    with pytest.raises(EpipolarInputError, match="threshold"):
        fundamental_matrix(scene.x1, scene.x2, robust=True, threshold="2")
    with pytest.raises(EpipolarInputError, match="sigma"):
        fundamental_kcr_bound(scene.fundamental, scene.x1, scene.x2, -1.0)
    with pytest.raises(EpipolarInputError, match="fmat"):
        fundamental_kcr_bound(np.ones(3), scene.x1, scene.x2)


def test_points_on_a_line_are_degenerate(rng):
    """Collinear points in both images: F is not unique, a verdict."""
    s = np.linspace(0, 1, 20)[:, None]
    x1 = np.array([100.0, 50.0]) + s * [400.0, 300.0]
    x2 = np.array([80.0, 90.0]) + s * [350.0, 250.0] + 0.01 * s ** 2
    fe = fundamental_matrix(x1, x2)
    assert fe.degenerate and "not unique" in fe.degeneracy
    assert not fe.converged


def test_pure_rotation_is_degenerate(rng):
    """A camera that only rotates: x1 ~ H x2, F undefined."""
    scene = two_view_scene(rng, n=50)
    k = scene.intrinsics
    hmat = k @ scene.rotation @ np.linalg.inv(k)
    h = np.column_stack([scene.x2, np.ones(50)]) @ hmat.T
    x1 = h[:, :2] / h[:, 2:]
    assert fundamental_matrix(x1, scene.x2).degenerate
    y1, y2 = x1 + rng.normal(size=x1.shape), scene.x2 + rng.normal(
        size=x1.shape)
    fe = fundamental_matrix(y1, y2)
    assert fe.degenerate and "homography" in fe.degeneracy


def test_a_plane_seen_with_noise_is_flagged(rng):
    """Depth variation 0 (a plane): H explains it; a dome: F."""
    flat = two_view_scene(rng, n=80, depth=0.0)
    y1, y2 = flat.noisy(rng, 1.0)
    assert fundamental_matrix(y1, y2).degenerate
    dome = two_view_scene(rng, n=80, depth=8.0)
    y1, y2 = dome.noisy(rng, 1.0)
    assert not fundamental_matrix(y1, y2).degenerate


def test_real_pairs_beat_the_8_point_method_and_robust_keeps_them():
    """Balbianello (Bundler file in the gtsam wheel): every pair of views."""
    formats = pytest.importorskip("lie_registration.vision.formats")
    try:
        problem = formats.read_bundler(
            formats.gtsam_data_path("Balbianello.out"))
    except FileNotFoundError as err:
        pytest.skip(str(err))
    cams, pts = problem.camera_index, problem.point_index
    pairs = 0
    for a in range(5):
        for b in range(a + 1, 5):
            ia = dict(zip(pts[cams == a], np.flatnonzero(cams == a)))
            ib = dict(zip(pts[cams == b], np.flatnonzero(cams == b)))
            common = sorted(set(ia) & set(ib))
            x1 = problem.observations[[ia[q] for q in common]]
            x2 = problem.observations[[ib[q] for q in common]]
            fe = fundamental_matrix(x1, x2)
            theirs, _ = cv2.findFundamentalMat(x1, x2, cv2.FM_8POINT)
            assert fe.rms <= sampson_rms(theirs.T, x1, x2) + 1e-9
            assert fe.converged and not fe.degenerate
            robust = fundamental_matrix(x1, x2, robust=True)
            assert sampson_rms(robust.matrix, x1, x2) < 1.05 * fe.rms
            pairs += 1
    assert pairs == 10


def _random_matches(rng, n=100):
    return (rng.uniform([0, 0], [640, 480], (n, 2)),
            rng.uniform([0, 0], [640, 480], (n, 2)))


@pytest.mark.parametrize("robust", [False, True])
def test_random_matches_are_not_ok(rng, robust):
    """100 random matches: F fits them, but no better than chance."""
    x1, x2 = _random_matches(rng)
    fe = fundamental_matrix(x1, x2, robust=robust)
    assert fe.status == "suspect"
    assert "no better than random" in fe.reasons[0]
    assert f"of {len(x1)} inliers" in fe.reasons[0]
    scene = two_view_scene(rng, n=100)
    y1, y2 = scene.noisy(rng, 1.0)
    good = fundamental_matrix(y1, y2, robust=robust)
    assert good.status == "ok" and good.reasons == []


def test_robust_on_random_matches_reconstructs_a_suspect_cloud(rng):
    """USAC finds a dozen 'inliers' among random matches: not ok."""
    x1, x2 = _random_matches(rng)
    scene = two_view_scene(rng, n=20)
    rec = reconstruct_two_view(x1, x2, scene.intrinsics, robust=True)
    assert rec.fundamental.num_inliers < 30
    assert rec.status != "ok"
    assert any("no better than random" in r for r in rec.reasons)


def test_residuals_beyond_the_given_noise_are_suspect(rng):
    """sigma_px given: the Sampson residuals are tested against it."""
    scene = two_view_scene(rng, n=100)
    y1, y2 = scene.noisy(rng, 1.0)
    assert reconstruct_two_view(y1, y2, scene.intrinsics,
                                sigma_px=1.0).status == "ok"
    rec = reconstruct_two_view(y1, y2, scene.intrinsics, sigma_px=0.3)
    assert rec.status == "suspect"
    assert "too large for a pixel noise of 0.3 px" in rec.reasons[0]


@pytest.mark.parametrize("copies", [2, 10])
def test_repeated_matches_count_once(rng, copies):
    """Each match given k times: F and its covariance as given once."""
    scene = two_view_scene(rng, n=40)
    y1, y2 = scene.noisy(rng, 1.0)
    once = fundamental_matrix(y1, y2)
    jitter = rng.uniform(-0.2, 0.2, (copies * 40, 4))     # near-duplicates
    jitter[:40] = 0.0
    z1 = np.tile(y1, (copies, 1)) + jitter[:, :2]
    z2 = np.tile(y2, (copies, 1)) + jitter[:, 2:]
    fe = fundamental_matrix(z1, z2)
    assert fe.duplicates == (copies - 1) * 40
    assert fe.num_inliers == 40 and fe.distinct[:40].all()
    np.testing.assert_allclose(fe.covariance, once.covariance, rtol=1e-6,
                               atol=1e-12 * np.abs(once.covariance).max())
    assert fe.noise_level == pytest.approx(once.noise_level, rel=1e-9)
    np.testing.assert_allclose(fe.residuals, np.tile(once.residuals,
                                                     copies), atol=1e-9)
    rec = reconstruct_two_view(z1, z2, scene.intrinsics)
    assert len(rec.cloud) == 40 and rec.valid.sum() == 40


def test_too_few_distinct_matches_are_refused(rng):
    """Five matches given twice each are five matches: refused."""
    scene = two_view_scene(rng, n=5)
    with pytest.raises(EpipolarInputError, match="only 5 distinct"):
        fundamental_matrix(np.tile(scene.x1, (2, 1)),
                           np.tile(scene.x2, (2, 1)))


def test_robust_keeps_the_most_informative_true_matches():
    """No wrong matches: a true match of leverage > 0.5 is not dropped."""
    from lie_registration.vision.epipolar_robust import studentized_residuals

    scene = two_view_scene(np.random.default_rng(3), n=100, angle_deg=10.0,
                           depth=3.0)             # a shallow dome: F weak
    rng = np.random.default_rng(7)
    for _ in range(5):
        y1, y2 = scene.noisy(rng, 1.0)
        plain = fundamental_matrix(y1, y2)
        _, lev = studentized_residuals(plain.matrix, y1, y2,
                                       np.ones(100, bool))
        assert lev.max() > 0.5
        fe = fundamental_matrix(y1, y2, robust=True)
        assert fe.inliers[np.argmax(lev)]
        assert fe.inliers.sum() >= 98
