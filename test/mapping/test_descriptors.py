"""
Scan contexts: yaw invariance of the key, the yaw they agree at, places.

Scans of a simulated street (clouds/simulate.py), the second taken by a
sensor yawed and moved a little, with its own noise and sampling.
"""

import numpy as np
import pytest

from lie_registration.clouds import simulate
from lie_registration.estimation import so3
from lie_registration.mapping import descriptors


@pytest.fixture(scope="module")
def scene():
    return simulate.urban_scene(3)


def _scan(scene, yaw, position, seed):
    rng = np.random.default_rng(seed)
    pose = simulate.pose(yaw, position)
    return simulate.lidar_scan(scene, pose, rng, beams=32,
                               azimuth_steps=720).points, pose


def test_context_shape_and_heights():
    """Cells hold the largest height above the low percentile, 0 if empty."""
    pts = np.array([[5.0, 0.0, -1.0], [5.0, 0.1, 2.0], [-30.0, 1.0, 0.5],
                    [200.0, 0.0, 9.0]])
    c = descriptors.scan_context(pts)
    assert c.shape == (descriptors.RINGS, descriptors.SECTORS)
    assert np.count_nonzero(c) == 2            # 200 m is out of range
    low = np.percentile(pts[:3, 2], descriptors.LOW_PERCENTILE)
    assert c.max() == pytest.approx(2.0 - low)
    assert np.all(descriptors.scan_context(np.zeros((0, 3))) == 0)


@pytest.mark.parametrize("yaw", [0.0, 0.5, -1.2, 3.0])
def test_yaw_between_two_scans_of_one_place(scene, yaw):
    """The best shift gives the yaw of S_a_b to a sector; the key is equal."""
    a, pa = _scan(scene, 0.2, (0.0, 0.0, 1.8), 1)
    b, pb = _scan(scene, 0.2 + yaw, (0.7, 0.3, 1.8), 2)
    ca, cb = descriptors.scan_context(a), descriptors.scan_context(b)
    d, est = descriptors.distance(ca, cb)
    truth = so3.log((np.linalg.inv(pa) @ pb)[:3, :3])[2]
    sector = 2 * np.pi / descriptors.SECTORS
    assert abs(np.angle(np.exp(1j * (est - truth)))) <= 1.5 * sector
    assert d < 0.3
    gap = descriptors.ring_key(ca) - descriptors.ring_key(cb)
    assert np.mean(np.abs(gap)) < 0.05


def test_distances_match_a_loop_over_shifts():
    """The FFT form equals the definition evaluated shift by shift."""
    rng = np.random.default_rng(0)
    a = rng.random((descriptors.RINGS, descriptors.SECTORS)) * \
        (rng.random((descriptors.RINGS, descriptors.SECTORS)) < 0.6)
    b = np.roll(a, 7, axis=1) + 0.05 * rng.random(a.shape) * (a > 0)
    fast = descriptors.distances(a, b)
    for k in range(descriptors.SECTORS):
        bk = np.roll(b, -k, axis=1)
        both = np.any(a > 0, 0) & np.any(bk > 0, 0)
        cos = [a[:, c] @ bk[:, c] / np.linalg.norm(a[:, c])
               / np.linalg.norm(bk[:, c]) for c in np.flatnonzero(both)]
        assert fast[k] == pytest.approx(1 - np.mean(cos), abs=1e-9)
    assert int(np.argmin(fast)) == 7


def test_candidates_find_the_place_not_a_stranger(scene):
    """Of three places, a rescan matches its own, under the distance."""
    scans = [_scan(scene, 0.0, (x, 0.0, 1.8), 10 + k)[0]
             for k, x in enumerate((-20.0, 0.0, 20.0))]
    query = _scan(scene, 0.4, (0.3, 0.2, 1.8), 99)[0]
    contexts = {k: descriptors.scan_context(p)
                for k, p in enumerate(scans + [query])}
    found = descriptors.candidates(contexts, [3], [0, 1, 2], 0.3)
    assert [(q, m) for q, m, _, _ in found] == [(3, 1)]
    assert descriptors.candidates(contexts, [3], [0, 2], 0.02) == []
