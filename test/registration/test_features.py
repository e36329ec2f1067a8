"""Global start: FPFH matches, robust with scale, then the local stage."""

import numpy as np
import pytest

from lie_registration import Cloud, register, RegistrationConfig
from lie_registration.clouds import meshes
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import defaults, descriptors, features
from lie_registration.registration.pipeline import RegistrationError
from lie_registration.registration.preprocess import preprocess as _prep


def preprocess(cloud, cfg):
    """Preprocess at the configured voxel."""
    return _prep(cloud, cfg, cfg.preprocess.voxel_size)


EXTENT = 0.2


@pytest.fixture(scope="module")
def clouds():
    """Two independent noisy samplings of the primitives object (0.2 m)."""
    rng = np.random.default_rng(21)
    mesh = meshes.object_mesh(EXTENT)
    out = []
    for _ in range(2):
        p = meshes.sample(mesh, 8000, rng)
        covs = meshes.anisotropic_covariances(len(p), rng, 2e-4, 1e-3)
        out.append(Cloud(meshes.noisy(p, covs, rng), covs))
    return out


def _config(model="similarity"):
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", 0.006)
    cfg.set("preprocess.max_range", 1e3)
    cfg.set("estimation.model", model)
    return cfg


@pytest.mark.parametrize("angle,scale", [(3.0, 1.7), (1.2, 0.6),
                                         (2.0, 1.0)])
def test_register_from_no_guess_with_scale(clouds, angle, scale):
    """Rotations up to 172 deg, scales 0.6-1.7: rotation < 1 deg, s 1 %."""
    rng = np.random.default_rng(int(10 * angle))
    axis = rng.normal(size=3)
    truth = SimilarityEstimate(
        rotation=so3.exp(angle * axis / np.linalg.norm(axis)),
        translation=rng.uniform(-1, 1, 3) * EXTENT, scale=scale)
    source, target = clouds[0], clouds[1].transformed(truth)
    res = register(source, target, _config(), initial="global")
    rot, tra, sc = meshes.pose_errors(res.estimate, truth, EXTENT)
    assert rot < 1.0 and tra < 0.01 and sc < 0.01, (rot, tra, sc)
    assert res.timing["initial"] > 0


def test_rigid_model_tries_scale_one_only(clouds):
    """Rigid model: one hypothesis, s = 1; outer.initial = global works."""
    truth = SimilarityEstimate(rotation=so3.exp([0.0, 2.5, 0.5]),
                               translation=np.array([0.3, -0.1, 0.05]))
    src, _ = preprocess(clouds[0], _config("rigid"))
    tgt, _ = preprocess(clouds[1].transformed(truth), _config("rigid"))
    g = features.global_start(src, tgt, _config("rigid"))
    assert [s for s, _ in g.hypotheses] == [1.0]
    assert g.estimate.scale == 1.0
    assert meshes.pose_errors(g.estimate, truth, EXTENT)[0] < 10.0
    assert len(g.matches) == len(g.inliers) and g.inliers.sum() >= 6
    cfg = _config("rigid")
    cfg.set("outer.initial", "global")
    res = register(clouds[0], clouds[1].transformed(truth), cfg)
    assert meshes.pose_errors(res.estimate, truth, EXTENT)[0] < 1.0


def test_feature_voxel_is_a_50th_of_the_extent(clouds):
    """The feature voxel: extent / 50, never below the voxel."""
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", 0.001)
    extent = features.defaults.extent(clouds[1].points)
    assert features.feature_voxel(cfg, clouds[1]) == pytest.approx(
        extent / features.FEATURE_ACROSS)
    cfg.set("preprocess.voxel_size", 0.01)
    assert features.feature_voxel(cfg, clouds[1]) == 0.01


def test_scale_hypotheses_and_spread():
    """Hypotheses prior * factor^k, nearest first, or the half steps."""
    assert features.scale_hypotheses(2.0, 2, 2.0) == [2.0, 4.0, 1.0, 8.0,
                                                      0.5]
    np.testing.assert_allclose(features.scale_hypotheses(
        2.0, 2, 4.0, half=True), [4.0, 1.0, 16.0, 0.25])
    pts = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    assert features.spread(pts) == pytest.approx(1.0)


def test_nearest_descriptors_match_a_brute_force_loop():
    """Blocked nearest neighbours both ways, and the ratio of distances."""
    rng = np.random.default_rng(0)
    a = rng.random((300, 33))
    b = rng.random((250, 33))
    near, score, back = descriptors.nearest_descriptors(a, b, block=64)
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    assert np.array_equal(near, d.argmin(axis=1))
    assert np.array_equal(back, d.argmin(axis=0))
    two = np.sort(d, axis=1)[:, :2]
    assert np.allclose(score, two[:, 0] / two[:, 1], rtol=1e-4)


def test_match_mutual_and_ratio():
    """Mutual matches only; the ratio test drops ambiguous ones."""
    rng = np.random.default_rng(1)
    desc = rng.random((50, 33))
    src = descriptors.Features(np.arange(50), rng.random((50, 3)), None, desc,
                               1.0)
    noisy = desc + rng.normal(scale=1e-3, size=desc.shape)
    tgt = descriptors.Features(np.arange(50), rng.random((50, 3)), None, noisy,
                               1.0)
    pairs = descriptors.match(src, tgt)
    assert np.array_equal(pairs[:, 0], pairs[:, 1])
    assert len(pairs) == 50
    # each descriptor twice, the copies as near as the noise: ambiguous
    twins = np.vstack([noisy, desc + rng.normal(scale=1e-3,
                                                size=desc.shape)])
    tgt2 = descriptors.Features(np.arange(100), rng.random((100, 3)), None,
                                twins, 1.0)
    assert len(descriptors.match(src, tgt2, mutual=False)) == 50
    assert len(descriptors.match(src, tgt2, mutual=False, ratio=0.5)) <= 5


def test_too_few_features_is_a_clear_error():
    """A sparse cloud has too few points with neighbours for FPFH."""
    rng = np.random.default_rng(3)
    sparse = Cloud(rng.uniform(-10, 10, size=(9, 3)))
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", 0.01)
    cfg.set("covariance.model", "isotropic")
    with pytest.raises(RegistrationError, match="FPFH features"):
        register(sparse, sparse, cfg, initial="global")


def test_a_weak_set_stands_only_when_its_fit_confirms_it(clouds,
                                                         monkeypatch):
    """No set clearly above chance: the fittest weak one, if CONFIRMED."""
    truth = SimilarityEstimate(rotation=so3.exp([0.0, 2.5, 0.5]),
                               translation=np.array([0.3, -0.1, 0.05]))
    src, _ = preprocess(clouds[0], _config("rigid"))
    tgt, _ = preprocess(clouds[1].transformed(truth), _config("rigid"))
    strong = features.global_start(src, tgt, _config("rigid"))
    # the same consistent set, now below the bar but above FOLLOW's
    monkeypatch.setattr(features, "ABOVE_CHANCE", 1e9)
    weak = features.global_start(src, tgt, _config("rigid"))
    assert weak.hypotheses == strong.hypotheses
    assert meshes.pose_errors(weak.estimate, truth, EXTENT)[0] < 1.0
    np.testing.assert_allclose(weak.estimate.matrix(),
                               strong.estimate.matrix(), atol=1e-9)
    monkeypatch.setattr(features, "CONFIRMED", 1.01)    # no fit can
    with pytest.raises(features.GlobalStartError, match="above chance"):
        features.global_start(src, tgt, _config("rigid"))


def _between_hypotheses(clouds, monkeypatch):
    """
    Return (truth, source, target) at s = 1.4, the prior a half step off.

    The target's spread is read SCALE_FACTOR^0.5 too large, so the grid of
    hypotheses misses 1.4 and its half steps hold it.
    """
    truth = SimilarityEstimate(rotation=so3.exp([0.0, 2.5, 0.5]),
                               translation=np.array([0.3, -0.1, 0.05]),
                               scale=1.4)
    src, _ = preprocess(clouds[0], _config())
    tgt, _ = preprocess(clouds[1].transformed(truth), _config())
    spread = features.spread
    monkeypatch.setattr(features, "spread", lambda p: spread(p) * (
        np.sqrt(features.SCALE_FACTOR) if p is tgt.points else 1.0))
    return truth, src, tgt


def test_half_steps_follow_when_the_grid_gives_no_start(clouds,
                                                        monkeypatch):
    """Prior 1.25^0.5 off, only s within 2 % matches: the grid fails."""
    truth, src, tgt = _between_hypotheses(clouds, monkeypatch)
    hypothesis = features._hypothesis

    def near_truth_only(source, target, tgt_f, s, *rest):
        if abs(np.log(s / 1.4)) > 0.02:
            return None, f"scale {s:.3g}: made to fail"
        return hypothesis(source, target, tgt_f, s, *rest)

    monkeypatch.setattr(features, "_hypothesis", near_truth_only)
    g = features.global_start(src, tgt, _config())
    tried = [s for s, _ in g.hypotheses]     # of the search that found it
    np.testing.assert_allclose(tried, [1.4 * features.SCALE_FACTOR, 1.4],
                               rtol=0.01)
    assert meshes.pose_errors(g.estimate, truth, EXTENT)[0] < 1.0


@pytest.mark.parametrize("times_chance", [2.7, 3.5])
def test_a_start_not_clear_and_partly_off_the_target_gives_way(
        clouds, monkeypatch, times_chance):
    """
    A grid start not clear, part of the source off: the half steps' wins.

    The grid (1.4 off by a half step) gives a strong set ``times_chance``
    times the chance clique whose pose is turned; the half steps the true
    one near 1.4.  A clear set (3.5 times chance) stands as it is.
    """
    truth, src, tgt = _between_hypotheses(clouds, monkeypatch)
    hypothesis = features._hypothesis
    turn = so3.exp([0.0, 0.0, 2.1])

    def grid_turned(source, target, tgt_f, s, *rest):
        h, why = hypothesis(source, target, tgt_f, 1.4, *rest)
        near = abs(np.log(s / 1.4)) < 0.02
        if h is None or (not near and s not in grid):
            return None, f"scale {s:.3g}: made to fail"
        if not near:
            h.estimate.rotation = h.estimate.rotation @ turn
            h.estimate.scale = s
            h.chance = h.inliers / times_chance
        return h, why

    grid = features.scale_hypotheses(    # what global_start will try
        features.spread(tgt.points) / features.spread(src.points),
        features.SCALE_HYPOTHESES, features.SCALE_FACTOR)
    monkeypatch.setattr(features, "_hypothesis", grid_turned)
    fit = features.Fitness(src, tgt, 2.0 * _config().preprocess.voxel_size)
    g = features.global_start(src, tgt, _config())
    turned = meshes.pose_errors(g.estimate, truth, EXTENT)[0] > 20.0
    if times_chance >= features.CLEARLY:
        assert turned and g.clear and fit(g.estimate) < features.WHOLLY
        assert g.hypotheses[0][0] == pytest.approx(grid[0], rel=1e-9)
        return
    assert not turned and fit(g.estimate) >= features.WHOLLY
    assert g.hypotheses[-1][0] == pytest.approx(1.4, rel=0.01)
    # No start can be wholly on the target: the grid's, the first, stands.
    monkeypatch.setattr(features, "WHOLLY", 1.01)
    first = features.global_start(src, tgt, _config())
    assert meshes.pose_errors(first.estimate, truth, EXTENT)[0] > 20.0
    assert not first.clear and fit(first.estimate) < fit(g.estimate)
    assert first.hypotheses[0][0] == pytest.approx(grid[0], rel=1e-9)


def test_unrelated_clouds_fail_with_the_reason(clouds):
    """Matches that agree on nothing: no start, and the error says why."""
    rng = np.random.default_rng(4)
    noise = Cloud(rng.uniform(-0.1, 0.1, size=(6000, 3)),
                  np.broadcast_to(np.eye(3) * 1e-8, (6000, 3, 3)))
    src, _ = preprocess(clouds[0], _config())
    tgt, _ = preprocess(noise, _config())
    with pytest.raises(features.GlobalStartError, match="above chance"):
        features.global_start(src, tgt, _config())


def test_after_global_start_tightens_the_kiss_threshold(clouds):
    """The local stage's KISS-ICP threshold is at most one voxel."""
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", 0.5)
    cfg = defaults.with_length(defaults.derive(cfg, clouds[0])[0],
                               "initial_threshold", 2.0)
    out = defaults.after_global_start(cfg)
    assert defaults.length(out, "initial_threshold") == 0.5
    assert defaults.length(cfg, "initial_threshold") == 2.0  # not modified
    cfg = defaults.with_length(cfg, "initial_threshold", 0.1)
    assert defaults.after_global_start(cfg) is cfg


def test_index_correspondences_take_the_robust_path():
    """Index pairs with estimation.robust: the inliers become the pairs."""
    rng = np.random.default_rng(5)
    mesh = meshes.object_mesh(EXTENT)
    c = meshes.correspondences(mesh, 400, rng, outlier_rate=0.7)
    cfg = RegistrationConfig()
    cfg.set("correspondence.method", "index")
    cfg.set("estimation.robust", True)
    cfg.set("preprocess.max_range", 1e3)
    src, tgt = Cloud(c.source, c.source_cov), Cloud(c.target, c.target_cov)
    res = register(src, tgt, cfg)
    assert res.num_inliers == len(res.pairs) == res.estimate.inliers.sum()
    assert set(res.pairs[:, 0]) <= set(np.flatnonzero(c.inliers)) | set(
        np.flatnonzero(res.estimate.inliers))
    assert (res.estimate.inliers & c.inliers).sum() >= 0.99 * c.inliers.sum()
    assert meshes.pose_errors(res.estimate, c.truth, EXTENT)[0] < 1.0
    plain = RegistrationConfig.from_dict({"correspondence.method": "index",
                                          "preprocess.max_range": 1e3})
    ml = register(src, tgt, plain).estimate
    # outliers ruin plain ML
    assert meshes.pose_errors(ml, c.truth, EXTENT)[0] > 5.0
    cfg.set("covariance.kind", "normalized")
    with pytest.raises(RegistrationError, match="absolute covariances"):
        register(Cloud(c.source, c.source_cov, covariance_kind="normalized"),
                 Cloud(c.target, c.target_cov, covariance_kind="normalized"),
                 cfg)


def test_cli_global_start_and_robust_index(tmp_path, clouds, capsys):
    """lie-registration align --initial global; --correspondences index."""
    import json

    from lie_registration.apps.cli import main
    from lie_registration.clouds.files import write_cloud

    truth = SimilarityEstimate(rotation=so3.exp([2.0, 0.3, -0.4]),
                               translation=np.array([0.1, 0.2, -0.3]),
                               scale=1.3)
    write_cloud(clouds[0], tmp_path / "a.ply")
    write_cloud(clouds[1].transformed(truth), tmp_path / "b.ply")
    args = ["align", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"),
            "--initial", "global", "--voxel-size", "0.006", "--max-range",
            "1000", "--json", str(tmp_path / "out.json")]
    assert main(args) == 0
    est = SimilarityEstimate.from_dict(json.loads(
        (tmp_path / "out.json").read_text()))
    assert meshes.pose_errors(est, truth, EXTENT)[0] < 1.0
    rng = np.random.default_rng(6)
    c = meshes.correspondences(meshes.object_mesh(EXTENT), 300, rng,
                               outlier_rate=0.8)
    write_cloud(Cloud(c.source, c.source_cov), tmp_path / "s.ply")
    write_cloud(Cloud(c.target, c.target_cov), tmp_path / "t.ply")
    capsys.readouterr()
    assert main(["align", str(tmp_path / "s.ply"), str(tmp_path / "t.ply"),
                 "--correspondences", "index", "--robust", "--max-range",
                 "1000", "--json", str(tmp_path / "r.json")]) == 0
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["num_inliers"] == len(doc["inliers"])
    assert abs(doc["num_inliers"] - c.inliers.sum()) <= 3
    assert "robust" in doc["stop_reason"]


def test_failed_verdict_falls_back_to_a_global_start(clouds):
    """outer.fallback = global (the default): a hopeless start is redone."""
    truth = SimilarityEstimate(rotation=so3.exp([0.0, 0.0, 2.8]),
                               translation=np.array([0.5, 0.2, 0.0]),
                               scale=1.4)
    target = clouds[1].transformed(truth)
    cfg = _config()
    assert cfg.outer.fallback == "global"
    cfg.set("outer.fallback", "none")
    first = None
    try:
        first = register(clouds[0], target, cfg, initial="identity")
    except RegistrationError:
        pass
    assert first is None or first.status == "failed" or meshes.pose_errors(
        first.estimate, truth, EXTENT)[0] > 10.0
    cfg.set("outer.fallback", "global")
    res = register(clouds[0], target, cfg, initial="identity")
    if first is None or first.status == "failed":
        assert "global start" in res.stop_reason
        assert meshes.pose_errors(res.estimate, truth, EXTENT)[0] < 1.0
        assert res.status != "failed"
