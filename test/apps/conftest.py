"""Shared set-up of the apps tests: scan pairs written as files."""

import pytest

from lie_registration.clouds import simulate
from lie_registration.clouds.files import write_cloud

SMALL = {"beams": 16, "azimuth_steps": 300}


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """Three scan pairs as files (NPZ source, PCD target) and their truths."""
    d = tmp_path_factory.mktemp("scans")
    truths = []
    for seed in range(3):
        src, tgt, truth = simulate.lidar_pair(seed, scale=1 + 0.02 * seed,
                                              **SMALL)
        write_cloud(src, d / f"scan{seed}_a.npz")
        write_cloud(tgt, d / f"scan{seed}_b.pcd")
        truths.append(truth)
    return d, truths
