"""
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
from lie_registration.clouds.files import write_cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import (register,
                                                    RegistrationError)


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
    near = register(src, tgt, cfg).estimate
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
    assert err_far < max(1.5 * err_near, 0.1)
    assert abs(far.estimate.scale - truth.scale) < 1e-3
