"""The covariance of a fixed point of association (registration/uncertainty)."""

import numpy as np
import pytest

from lie_registration import RegistrationConfig, register
from lie_registration.clouds import simulate
from lie_registration.registration import uncertainty


def _bench_batch_pair(k):
    """Return pair k of benchmarks/bench_batch.py (20k-point street scans)."""
    rng = np.random.default_rng(16)
    for _ in range(k + 1):
        yaw, dx, dy = rng.uniform(-0.1, 0.1), *rng.uniform(-2.0, 2.0, 2)
        scale = float(rng.uniform(0.95, 1.05))
    return simulate.lidar_pair(k, scale=scale, beams=24, azimuth_steps=900,
                               target_pose=simulate.pose(yaw, (dx, dy, 1.8)))


@pytest.mark.parametrize("k", [4, 70])
def test_a_noisy_stiffness_is_measured_again(k, monkeypatch):
    """Right results the 1,500-query stiffness called "failed" are not."""
    queries = []
    measure = uncertainty._stiffness

    def spy(*args):
        queries.append(args[-2])
        return measure(*args)

    monkeypatch.setattr(uncertainty, "_stiffness", spy)
    src, tgt, truth = _bench_batch_pair(k)
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", 0.5)
    result = register(src, tgt, cfg)
    assert queries[:2] == [1500, 1500 * uncertainty.RETRY_FACTOR]
    # Measured again, pair 70's stiffness leaves a rotation deviation at
    # the verdict's bound of 0.67 deg (0.65 to 0.99 deg, as the loop's
    # path to the same fixed point varies): "ok" or "suspect" by a
    # margin, never "failed".
    assert result.status != "failed", result.reasons
    assert result.evidence["stiffness_ratio"] > 0
    err = result.estimate.rotation @ truth.rotation.T
    angle = np.degrees(np.arccos(np.clip((np.trace(err) - 1) / 2, -1, 1)))
    assert angle < 0.2
    # The reported deviation covers the error without being absurd.
    assert angle < 3 * result.evidence["sd_rotation_deg"] < 3.0


def test_grid_groups_number_cells_as_unique_does():
    """Cells numbered by rank of their packed key, dense or sparse grids."""
    rng = np.random.default_rng(4)
    for n, cell in ((5000, 10.0), (300, 0.01), (1, 1.0)):
        pts = rng.normal(size=(n, 3)) * 20.0
        keys = np.floor(pts / cell).astype(np.int64)
        keys -= keys.min(axis=0)
        span = keys.max(axis=0) + 1
        packed = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        want = np.unique(packed, return_inverse=True)[1].ravel()
        np.testing.assert_array_equal(uncertainty.grid_groups(pts, cell), want)
