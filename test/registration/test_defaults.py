"""Settings derived from the cloud: an object and a street both work."""

import numpy as np
import pytest

from lie_registration.clouds import meshes, simulate
from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.registration import defaults
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import (register,
                                                    RegistrationError)


@pytest.fixture(scope="module")
def object_pair():
    """Two independent noisy samplings of a 0.35 m object, 3 deg apart."""
    rng = np.random.default_rng(7)
    m = meshes.mesh("object")
    truth = meshes.similarity_at(rng, np.radians(3.0), 0.005, 1.0)
    src, tgt = meshes.mesh_pair("object", truth, rng, n_points=12000,
                                noise=0.002, mesh_=m)
    return Cloud(src.points), Cloud(tgt.points), truth, meshes.extent(m)


def test_spacing_and_extent_of_a_sampled_plane():
    """A plane of 10 x 10 m with 40,000 random points: step 5 cm."""
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(0, 10, (40000, 2)), np.zeros(40000)]
    assert defaults.spacing(pts) == pytest.approx(0.05, rel=0.1)
    assert defaults.extent(pts) == pytest.approx(0.98 * np.sqrt(200),
                                                 rel=0.02)


def test_object_and_street_get_voxels_that_fit_them(object_pair):
    """A few mm for the 0.35 m object, decimetres for a 100 m street."""
    _, tgt, _, _ = object_pair
    small = defaults.voxel_for(tgt)
    assert 0.002 < small < 0.015
    _, street, _ = simulate.lidar_pair(0)
    large = defaults.voxel_for(street)
    assert 0.2 < large < 1.0
    assert large / small > 30


def test_derive_fills_auto_and_an_explicit_voxel_wins(object_pair):
    """The voxel left at auto is derived, a given one stays, input intact."""
    _, tgt, _, _ = object_pair
    cfg = RegistrationConfig()
    out, chosen = defaults.derive(cfg, tgt)
    assert cfg.preprocess.voxel_size is None          # not modified
    voxel = out.preprocess.voxel_size
    assert chosen["preprocess.voxel_size"] == voxel > 0
    span = defaults.extent(tgt.points)
    assert defaults.length(out, "kiss_voxel_size") == chosen[
        "kiss_voxel_size"] == max(2 * voxel, span / 40)
    assert defaults.length(out, "initial_threshold") == max(4 * voxel,
                                                            span / 20)
    assert defaults.length(out, "min_motion_threshold") == 0.2 * voxel
    assert defaults.derive(out, tgt) == (out, {})     # derived once
    cfg.preprocess.voxel_size = 0.01
    given, chosen = defaults.derive(cfg, tgt)
    assert given.preprocess.voxel_size == 0.01
    assert "preprocess.voxel_size" not in chosen
    assert defaults.length(given, "kiss_voxel_size") == max(0.02, span / 40)
    with pytest.raises(RegistrationError, match="defaults.derive first"):
        defaults.length(cfg, "kiss_voxel_size")


def test_small_object_registers_with_defaults(object_pair):
    """The 0.5 m default of round 1 failed here; the derived voxel works."""
    src, tgt, truth, ext = object_pair
    res = register(src, tgt)
    err_r = so3.angle(res.estimate.rotation @ truth.rotation.T)
    err_t = np.linalg.norm(res.estimate.translation - truth.translation)
    assert np.degrees(err_r) < 0.5 and err_t < 0.002 * ext
    assert abs(res.estimate.scale - 1.0) < 0.003
    assert res.derived["preprocess.voxel_size"] < 0.015
    assert res.config.preprocess.voxel_size == res.derived[
        "preprocess.voxel_size"]
    assert res.to_dict()["derived"] == pytest.approx(res.derived)


def test_street_registers_with_defaults():
    """A 100 m street scan pair with the same defaults."""
    src, tgt, truth = simulate.lidar_pair(3)
    res = register(src, tgt)
    err_r = so3.angle(res.estimate.rotation @ truth.rotation.T)
    err_t = np.linalg.norm(res.estimate.translation - truth.translation)
    assert err_r < 0.01 and err_t < 0.1
    assert 0.2 < res.config.preprocess.voxel_size < 1.0
