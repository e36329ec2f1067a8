"""
A small looped drive through the simulated town: closure, map, localization.

One lap of the "block" route of a 2 x 1 block town (164 m; HDL-64 at 512
azimuth steps, 2 m a frame) plus a few frames past the start; the truth is
the simulator's.
The map is built once (module fixture) with the odometry, its loop
closures and the graph, saved, read back, and a second drive of the same
streets (another seed, started elsewhere) is localized in it.
"""

import numpy as np
import pytest

from lie_registration.clouds import drive, lidar, streets
from lie_registration.estimation import so3
from lie_registration.mapping.localize import Localizer
from lie_registration.mapping.mapfile import read_map, write_map
from lie_registration.mapping.mapper import MapBuilder
from lie_registration.registration.config import RegistrationConfig

pytest.importorskip("gtsam")
SPEED = 20.0                  # m/s: 2 m a frame


@pytest.fixture(scope="module")
def town():
    return streets.street_world(seed=2, blocks=(2, 1), block_size=44.0,
                                moving_cars=0)


def _frames(town, frames, seed, start=0.0, time0=0.0):
    dr = drive.Drive(town, lidar.hdl64(azimuth_steps=512), route="block",
                     frames=frames, speed=SPEED, seed=seed,
                     distortion=False, start=start, time0=time0)
    return list(dr)


@pytest.fixture(scope="module")
def mapped(town):
    lap = town.routes["block"].length
    frames = _frames(town, int(lap / (SPEED / 10)) + 6, seed=0)
    cfg = RegistrationConfig()
    cfg.estimation.model = "rigid"
    builder = MapBuilder(cfg)
    builder.add_drive(f.cloud for f in frames)
    before = [p for p in builder.graph.nodes]
    builder.close_loops()
    truth = [np.linalg.inv(frames[0].pose) @ f.pose for f in frames]
    return builder, before, truth, frames


def _position_errors(poses, truth):
    return np.array([np.linalg.norm(p.translation - t[:3, 3])
                     for p, t in zip(poses, truth)])


def test_the_loop_closes(mapped):
    """Closures at the start are kept and pull the end back to it."""
    builder, before, truth, _ = mapped
    assert builder.stats.accepted >= 1
    assert builder.solution.inlier.all()
    loops = [e for e in builder.graph.edges if e.kind == "loop"]
    assert all(e.source - e.target > 50 for e in loops)
    e0 = _position_errors(before, truth)
    e1 = _position_errors(builder.poses, truth)
    assert e1[-1] < 0.5 * e0[-1] or e1[-1] < 0.02
    assert e1.max() < 0.05


def test_pose_covariances_after_optimization(mapped):
    """Marginals are PSD, zero at the anchor, and grow away from it."""
    builder = mapped[0]
    covs = [p.covariance[:6, :6] for p in builder.poses]
    assert np.all(np.abs(covs[0]) < 1e-10)
    for c in covs[1:]:
        assert np.linalg.eigvalsh(c).min() > 0
    sd = np.array([np.sqrt(np.trace(c[3:, 3:])) for c in covs])
    far = int(np.argmax([np.linalg.norm(p.translation)
                         for p in builder.poses]))
    assert sd[far] > sd[1]


def test_saved_map_and_localization(mapped, town, tmp_path):
    """The saved map reads back; a second drive localizes in it."""
    builder, _, truth, frames = mapped
    write_map(tmp_path, builder, voxel=0.3)
    saved = read_map(tmp_path)
    assert saved.cloud.covariances is not None
    assert len(saved.poses) == len(builder.nodes)
    np.testing.assert_allclose(saved.poses[5], builder.poses[5].matrix())
    second = _frames(town, 6, seed=1, start=60.0, time0=5.0)
    loc = Localizer(saved)
    world_from_map = frames[0].pose
    errors, fixed = [], False
    previous = None
    for f in second:
        motion = None
        if previous is not None:       # the odometry's step, from truth
            motion = _rigid(np.linalg.inv(previous.pose) @ f.pose)
        step = loc.localize(f.cloud, motion)
        previous = f
        fixed = fixed or step.fixed
        if step.pose is not None and fixed:
            est = world_from_map @ step.pose.matrix()
            errors.append(np.linalg.norm(est[:3, 3] - f.pose[:3, 3]))
    assert fixed and len(errors) == len(second)
    assert max(errors) < 0.2


def _rigid(m):
    from lie_registration.estimation.estimate import SimilarityEstimate
    return SimilarityEstimate(rotation=so3.project(m[:3, :3]),
                              translation=m[:3, 3], model="rigid")
