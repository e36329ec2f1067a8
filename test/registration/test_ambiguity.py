"""A symmetric scene: a second pose that fits nearly as well is named."""

import numpy as np
import pytest

from lie_registration.clouds import meshes
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import ambiguity
from lie_registration.registration.pipeline import register


def _room_pair(seed, turn, n=15000, noise=0.003):
    """Two samplings of the furnished room, the target turned by ``turn``."""
    rng = np.random.default_rng(seed)
    yaw = turn + np.radians(rng.uniform(-4.0, 4.0))
    truth = SimilarityEstimate(
        rotation=so3.exp([0.0, 0.0, yaw]) @ so3.exp(0.02 * rng.normal(size=3)),
        translation=0.1 * rng.normal(size=3))
    src, tgt = meshes.mesh_pair("indoor", truth, rng, n_points=n,
                                noise=noise)
    return Cloud(src.points), Cloud(tgt.points), truth


def _angle_deg(a, b):
    return float(np.degrees(so3.angle(a.rotation @ b.rotation.T)))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_room_turned_180_deg_is_suspect_and_names_the_truth(seed):
    """The identity start ends in the turned pose; the truth is named."""
    src, tgt, truth = _room_pair(seed, np.pi)
    res = register(src, tgt)
    assert _angle_deg(res.estimate, truth) > 170.0    # the symmetric pose
    assert res.status == "suspect"
    found = [r for r in res.reasons if r.startswith("ambiguous:")]
    assert len(found) == 1 and "turned 180 deg" in found[0]
    assert res.evidence["ambiguity"] >= 1.0       # it fits better, even
    alt = res.alternative
    assert alt is not None and _angle_deg(alt, truth) < 1.0
    assert np.linalg.norm(alt.translation - truth.translation) < 0.05


def test_the_right_pose_in_the_room_is_not_ambiguous():
    """The furniture decides: the turned pose fits clearly fewer points."""
    src, tgt, truth = _room_pair(2, 0.0)
    res = register(src, tgt)
    assert _angle_deg(res.estimate, truth) < 0.5
    assert not any(r.startswith("ambiguous") for r in res.reasons)
    assert 0.5 < res.evidence["ambiguity"] < ambiguity.AMBIGUOUS
    assert res.alternative is None


def test_an_asymmetric_object_has_no_alternative():
    """No turn of the object fits: every one stops at the screen."""
    rng = np.random.default_rng(3)
    truth = meshes.similarity_at(rng, np.radians(3.0), 0.003)
    src, tgt = meshes.mesh_pair("object", truth, rng, n_points=8000,
                                noise=0.002)
    res = register(Cloud(src.points), Cloud(tgt.points))
    assert res.evidence["ambiguity"] < 0.8
    assert res.alternative is None


def test_turns_of_a_box_are_its_symmetries():
    """180 deg about each principal axis maps a box's surface onto itself."""
    rng = np.random.default_rng(4)
    box = meshes.sample_surface(
        meshes._o3d().geometry.TriangleMesh.create_box(3.0, 2.0, 1.0),
        6000, rng) + [5.0, -1.0, 2.0]
    found = list(ambiguity.turns(box))
    assert len(found) == 3                    # no two spreads alike
    index = NeighbourIndex(box)
    for angle, axis, centre in found:
        assert angle == pytest.approx(np.pi)
        np.testing.assert_allclose(centre, [6.5, 0.0, 2.5], atol=0.05)
        moved = (box - centre) @ so3.exp(angle * axis).T + centre
        _, d2 = index.nearest(moved)
        assert np.sqrt(np.median(d2)) < 0.05
    cube = meshes.sample_surface(
        meshes._o3d().geometry.TriangleMesh.create_box(2.0, 2.0, 1.0),
        6000, rng)
    angles = sorted(abs(a) for a, _, _ in ambiguity.turns(cube))
    assert angles == pytest.approx([np.pi / 2] * 2 + [np.pi] * 3)


def test_icp_recovers_a_small_rigid_offset():
    """The trimmed ICP undoes a 3-degree, 5 cm offset of a box."""
    rng = np.random.default_rng(5)
    box = meshes.sample_surface(
        meshes._o3d().geometry.TriangleMesh.create_box(3.0, 2.0, 1.0),
        4000, rng)
    index = NeighbourIndex(box)
    r0 = so3.exp(np.radians(3.0) * np.array([0.3, 0.5, 0.8]) / 1.0)
    moved = box[::4] @ r0.T + [0.05, -0.03, 0.02]
    r, t = ambiguity._icp(moved, index, 0.3, 0.05)
    back = moved @ r.T + t
    assert np.max(np.linalg.norm(back - box[::4], axis=1)) < 0.01
