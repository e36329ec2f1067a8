"""
register(): synthetic scenes, the real KITTI pair, scale, robustness.

Coordinates far from the origin: ECEF (6e6 m) and UTM-like offsets.
The GPS stations of N&K Table 1 go through ``lie-registration align
--correspondences index`` as CSV files with their covariances and give
Method 3 of Table 2 (our ML column, see test/apps/test_datasets.py).  Scans moved
to 4e6 m register as well as at the origin once ``preprocess.max_range``
allows them (the estimator works in centred coordinates).
"""

import json

import numpy as np
import pytest

from lie_registration import estimation as sim
from lie_registration.apps.cli import main
from lie_registration.apps.datasets import GPS_TABLE2, gps_istanbul
from lie_registration.clouds import simulate
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.files import read_cloud, write_cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.similarity import estimate_similarity
from lie_registration.registration import prepared
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import register, RegistrationError

SIGMA_RANGE = 0.02          # simulate.lidar_scan's default


def _config(**sections):
    cfg = RegistrationConfig()
    cfg.preprocess.voxel_size = 0.5
    for name, value in sections.items():
        cfg.set(name.replace("__", "."), value)
    return cfg


def _errors(est, truth):
    return (float(so3.angle(est.rotation @ truth.rotation.T)),
            float(np.linalg.norm(est.translation - truth.translation)),
            abs(est.scale - truth.scale) / truth.scale)


def _sector(cloud, lo, hi):
    az = np.degrees(np.arctan2(cloud.points[:, 1], cloud.points[:, 0])) % 360
    return cloud.select((az >= lo) & (az <= hi))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lidar_scene_partial_overlap_and_outliers(seed):
    """
    Planes and objects, range-bearing noise, 10 % outliers, 180 deg overlap.

    Recovered within a few noise sigmas: translation within 3 sigma_range,
    rotation within 5 sigma_range at the scene's median range, scale 1e-3.
    """
    src, tgt, truth = simulate.lidar_pair(seed, outlier_fraction=0.1)
    src, tgt = _sector(src, 0, 270), _sector(tgt, 90, 360)
    res = register(src, tgt, _config())
    rot, trans, scale = _errors(res.estimate, truth)
    median_range = np.median(np.linalg.norm(src.points, axis=1))
    assert trans < 3 * SIGMA_RANGE
    assert rot * median_range < 5 * SIGMA_RANGE
    assert scale < 1e-3
    assert res.converged, res.stop_reason
    # Outliers are gated out: far fewer inliers than points.
    assert 0.5 < res.inlier_ratio < 0.97
    assert res.pairs.shape == (res.num_inliers, 2)
    np.testing.assert_array_less(res.pairs[:, 0], len(src))
    np.testing.assert_array_less(res.pairs[:, 1], len(tgt))


@pytest.mark.parametrize("scale", [0.8, 0.9, 1.1, 1.2])
def test_scale_change_recovered_from_identity(scale):
    """|s - 1| up to 0.2 from the identity start, ordinary overlap."""
    src, tgt, truth = simulate.lidar_pair(0, scale=scale)
    res = register(src, tgt, _config())
    rot, trans, rel_scale = _errors(res.estimate, truth)
    assert rel_scale < 1e-3
    assert rot < 3e-3 and trans < 3 * SIGMA_RANGE * scale


@pytest.mark.parametrize("scale", [0.4, 2.5, 5.0])
def test_large_scale_change_with_centroid_start(scale):
    """Two scans of one whole object: the centroid start handles any scale."""
    src, tgt, truth = simulate.object_pair(1, scale=scale)
    cfg = _config(preprocess__voxel_size=0.05, outer__initial="centroid")
    res = register(src, tgt, cfg)
    rot, trans, rel_scale = _errors(res.estimate, truth)
    assert rel_scale < 2e-3 and rot < 5e-3 and trans < 0.01 * scale
    # From identity the same pair is out of reach, or nearly: what comes
    # back is right or its verdict says not to use it.
    cfg.outer.initial = "identity"
    try:
        far = register(src, tgt, cfg)
        assert _errors(far.estimate, truth)[2] < 2e-3 or far.status != "ok"
    except RegistrationError:
        pass


@pytest.mark.parametrize("model", ["rigid", "similarity"])
def test_real_kitti_pair_within_the_peer_tolerance(model):
    """../shared/data/kitti_pair within 0.05 m and 0.05 rad of the reference."""
    from conftest import shared_data

    kitti = shared_data("kitti_pair")      # skips without ../shared
    src = read_cloud(f"{kitti}/source.ply")
    tgt = read_cloud(f"{kitti}/target.ply")
    ref = SimilarityEstimate.from_matrix(
        np.loadtxt(f"{kitti}/T_target_source.txt"))
    res = register(src, tgt, _config(estimation__model=model))
    rot, trans, scale = _errors(res.estimate, ref)
    assert rot < 0.05 and trans < 0.05
    assert scale < 0.01
    assert res.estimate.model == model


def test_forward_and_inverse_registration_agree():
    """register(b, a) is register(a, b)^-1 to the accuracy of either."""
    src, tgt, truth = simulate.lidar_pair(3, scale=1.05)
    fwd = register(src, tgt, _config()).estimate
    rev = register(tgt, src, _config()).estimate.inverse()
    for est in (fwd, rev):
        rot, trans, scale = _errors(est, truth)
        assert rot < 3e-3 and trans < 3 * SIGMA_RANGE and scale < 1e-3
    rot, trans, scale = _errors(rev, fwd)
    assert rot < 4e-3 and trans < 0.05 and scale < 1e-3


def test_perturbed_initial_guesses_converge_to_one_answer():
    """Starts 0.05 rad and 0.5 m off in several directions agree."""
    src, tgt, truth = simulate.lidar_pair(4)
    rng = np.random.default_rng(5)
    ends = []
    for _ in range(4):
        start = SimilarityEstimate(
            rotation=so3.exp(rng.normal(size=3) * 0.05 / np.sqrt(3))
            @ truth.rotation,
            translation=truth.translation + rng.normal(size=3) * 0.3,
            scale=1.0)
        ends.append(register(src, tgt, _config(), initial=start).estimate)
    for est in ends:
        rot, trans, scale = _errors(est, truth)
        assert rot < 4e-3 and trans < 3 * SIGMA_RANGE
        rot, trans, scale = _errors(est, ends[0])
        assert rot < 1e-3 and trans < 0.01


def test_pair_model_against_measurement_covariance_alone(monkeypatch):
    """
    Nearest-neighbour pairs need their along-surface error modelled.

    With measurement covariances alone the residuals are several times
    what the covariances predict (sigma_hat >> 1 on absolute covariances),
    the gate throws away good pairs and the estimate is worse; with the
    surface pair model sigma_hat is of order 1 and the errors smaller.
    """
    stats = {}
    for model in ("surface", "none"):
        rows = []
        for seed in range(3):
            src, tgt, truth = simulate.lidar_pair(seed)
            monkeypatch.setattr(prepared, "PAIR_MODEL", model)
            res = register(src, tgt, _config())
            rows.append(_errors(res.estimate, truth)[:2]
                        + (res.estimate.noise_level, res.num_inliers))
        stats[model] = np.mean(rows, axis=0)
    rot_s, trans_s, sigma_s, inl_s = stats["surface"]
    rot_n, trans_n, sigma_n, inl_n = stats["none"]
    assert sigma_s < 1.5 < 2.0 < sigma_n
    assert rot_s < 0.7 * rot_n and trans_s < 0.7 * trans_n
    assert inl_s > inl_n


def test_index_correspondences_are_one_ml_estimate(rng):
    """method=index pairs point i with i and equals estimate_similarity."""
    src = Cloud(rng.uniform(-10, 10, size=(200, 3)),
                np.tile(np.diag([1e-4, 4e-4, 9e-4]), (200, 1, 1)))
    truth = SimilarityEstimate(rotation=so3.exp([0.1, -0.2, 0.3]),
                               translation=np.array([1.0, 2.0, 3.0]),
                               scale=1.3)
    tgt = src.transformed(truth)
    tgt = Cloud(tgt.points + rng.normal(size=tgt.points.shape) * 0.01,
                tgt.covariances)
    res = register(src, tgt, _config(correspondence__method="index"))
    direct = estimate_similarity(src.points, tgt.points, src.covariances,
                                 tgt.covariances, absolute_covariance=True)
    np.testing.assert_allclose(res.estimate.matrix(), direct.matrix(),
                               atol=1e-10)
    np.testing.assert_array_equal(res.pairs, np.stack([np.arange(200)] * 2,
                                                      axis=1))
    with pytest.raises(RegistrationError, match="equal size"):
        register(src, tgt.select(np.arange(100)),
                 _config(correspondence__method="index"))


def test_failures_are_clear_registration_errors():
    """Clouds that do not overlap, or have too few points, raise clearly."""
    src, tgt, _ = simulate.lidar_pair(0)
    far = Cloud(tgt.points + [500.0, 0.0, 0.0], tgt.covariances)
    cfg = _config(preprocess__max_range=1000.0, outer__fallback="none")
    with pytest.raises(RegistrationError, match="do not overlap"):
        register(src, far, cfg)
    with pytest.raises(RegistrationError, match="at least 3 are needed"):
        register(src.select(np.arange(2)), tgt, cfg)


def test_result_is_json_ready_with_the_configuration_used():
    """to_dict has the estimate fields, pipeline fields and the config."""
    src, tgt, _ = simulate.lidar_pair(0)
    res = register(src, tgt, _config())
    d = json.loads(json.dumps(res.to_dict()))
    for key in ("rotation", "translation", "scale", "covariance",
                "noise_level", "matrix", "num_inliers", "timing", "config"):
        assert key in d
    assert d["config"]["preprocess"]["voxel_size"] == 0.5
    assert set(d["timing"]) >= {"preprocess", "kiss_icp", "association",
                                "estimation", "total"}
    assert RegistrationConfig.from_dict(d["config"]) == res.config


def test_same_input_same_result_whatever_the_threads():
    """
    One input gives one result, bit for bit, with any thread count.

    An unrelated pair (two streets) is where the outer loop is chaotic:
    KISS-ICP's parallel sums, whose order follows thread timing, once made
    the same pair "suspect" in one run and "failed" in the next.
    """
    src, _, _ = simulate.lidar_pair(1, azimuth_steps=600)
    _, tgt, _ = simulate.lidar_pair(9, azimuth_steps=600)
    seen = set()
    for threads in (None, 1, None, 1):
        cfg = RegistrationConfig()
        cfg.outer.threads = threads
        res = register(src, tgt, cfg)
        seen.add((res.status, res.estimate.matrix().tobytes(),
                  tuple(res.reasons)))
    assert len(seen) == 1


@pytest.fixture
def gps_csv(tmp_path):
    """Write Table 1 (1997 and 1998 stations) as CSV with covariances."""
    a, b, va, vb = gps_istanbul()
    write_cloud(Cloud(a, va, covariance_kind="normalized"),
                tmp_path / "oct1997.csv")
    write_cloud(Cloud(b, vb, covariance_kind="normalized"),
                tmp_path / "mar1998.csv")
    return tmp_path


def test_gps_table1_csv_through_align_gives_method_3(gps_csv, capsys):
    """ECEF stations through the CLI: J, s, R, t of our Method 3 column."""
    out = gps_csv / "m3.json"
    rc = main(["align", str(gps_csv / "oct1997.csv"),
               str(gps_csv / "mar1998.csv"), "--correspondences", "index",
               "--covariance-kind", "normalized", "--json", str(out)])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads(out.read_text())
    got = SimilarityEstimate.from_dict(doc)
    a, b, va, vb = gps_istanbul()
    ref = sim.estimate_similarity(a, b, va, vb)
    assert doc["cost"] == pytest.approx(6.40922e-6, rel=1e-5)
    assert doc["cost"] <= GPS_TABLE2["Method 3"]["J"]
    assert got.scale == pytest.approx(ref.scale, abs=1e-12)
    assert so3.angle(got.rotation @ ref.rotation.T) < 1e-12
    np.testing.assert_allclose(got.translation, ref.translation, atol=1e-5)
    # Within 0.03 standard deviations of the printed column.
    row = GPS_TABLE2["Method 3"]
    r = so3.exp(np.radians(row["angle"]) * np.array(row["l"]))
    sd = np.sqrt(np.diag(ref.covariance))
    assert abs(row["s"] - got.scale) < 0.03 * sd[6]
    assert np.all(np.abs(so3.log(r @ got.rotation.T)) < 0.03 * sd[:3])
    assert "5 of 5" in capsys.readouterr().out


def test_far_clouds_with_kiss_icp_register_as_well_as_near():
    """A street scan moved to ECEF-like coordinates: same accuracy."""
    src, tgt, truth = simulate.lidar_pair(1, scale=1.05)
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", 0.5)
    near_result = register(src, tgt, cfg)
    near = near_result.estimate
    far_cfg = RegistrationConfig.from_dict(cfg.to_dict())
    off = np.array([4.2e6, 2.3e6, 4.16e6])
    # The default range filter refuses them with a reason, not "0 points".
    with pytest.raises(RegistrationError, match="preprocess.max_range"):
        register(Cloud(src.points + off, src.covariances),
                 Cloud(tgt.points + off, tgt.covariances), far_cfg)
    far_cfg.set("preprocess.max_range", 1e8)
    far = register(Cloud(src.points + off, src.covariances),
                   Cloud(tgt.points + off, tgt.covariances), far_cfg)
    p = src.points
    err_near = np.abs(near.apply(p) - truth.apply(p)).max()
    err_far = np.abs(far.estimate.apply(p + off)
                     - (truth.apply(p) + off)).max()
    # The far clouds are registered about their centroids (frames.py), so
    # the loop takes another path and stops at another fixed point of
    # association, about a standard deviation away: the far error may
    # exceed the near one by the reported spread of a point's position
    # (0.06 m at the scan's edge here), not by kilometres per microradian.
    ev = near_result.evidence
    reach = np.linalg.norm(p, axis=1).max()
    spread = (np.radians(ev["sd_rotation_deg"]) * reach * near.scale
              + ev["sd_translation"] + ev["sd_scale"] * reach)
    assert err_far < err_near + 3.0 * spread
    assert abs(far.estimate.scale - truth.scale) < 1e-3
