"""The verdict: ok, suspect or failed, with reasons; the CLI and node obey it."""

import json
import os

import numpy as np
import pytest

from lie_registration.apps.cli import main
from lie_registration.apps.options import EXIT_FAILED
from lie_registration.clouds import meshes
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.files import write_cloud
from lie_registration.estimation import so3
from lie_registration.registration.config import RegistrationConfig
from lie_registration.rosmsg.node_config import NodeConfig
from lie_registration.registration.pipeline import register
from lie_registration.rosmsg import messages
from lie_registration.rosmsg.bags import typestore
from lie_registration.rosmsg.pointcloud2_write import to_pointcloud2
from lie_registration.rosmsg.session import RegistrationSession


def _object(seed, angle_deg, n=8000, noise=0.002):
    rng = np.random.default_rng(seed)
    m = meshes.mesh("object")
    truth = meshes.similarity_at(rng, np.radians(angle_deg), 0.003, 1.0)
    src, tgt = meshes.mesh_pair("object", truth, rng, n_points=n,
                                noise=noise, mesh_=m)
    return Cloud(src.points), Cloud(tgt.points), truth


def _sphere(seed, n=4000):
    """Two independent samplings of one sphere: every rotation is free."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(2):
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out.append(Cloud(d * (1.0 + 0.002 * rng.normal(size=(n, 1)))))
    return out


def _mismatch(seed, n=3000):
    """Return a sphere and a plane: nothing to align, a "failed" verdict."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    plane = np.c_[rng.uniform(-0.15, 0.15, (n, 2)), np.full(n, 0.1)]
    return Cloud(0.1 * d), Cloud(plane)


@pytest.fixture(scope="module")
def right():
    """Register a small motion of the object: right, verdict ok."""
    src, tgt, truth = _object(1, 3.0)
    return register(src, tgt), truth


def test_a_right_result_is_ok_with_no_reasons(right):
    """Small motion, full overlap: ok, evidence recorded, JSON carries it."""
    res, truth = right
    assert so3.angle(res.estimate.rotation @ truth.rotation.T) < 0.01
    assert res.status == "ok" and res.reasons == [] and res.ok
    assert res.evidence["overlap_source"] > 0.95
    d = res.to_dict()
    assert d["status"] == "ok" and d["reasons"] == []
    assert set(d["evidence"]) >= {"overlap_source", "overlap_target",
                                  "rms_voxels", "sd_rotation_deg"}


def test_a_wrong_basin_is_not_ok():
    """120 deg from the identity start: a local minimum, never "ok"."""
    src, tgt, truth = _object(2, 120.0)
    cfg = RegistrationConfig()
    cfg.set("outer.fallback", "none")
    res = register(src, tgt, cfg)
    wrong = np.degrees(so3.angle(res.estimate.rotation
                                 @ truth.rotation.T)) > 2.0
    assert wrong
    assert res.status in ("suspect", "failed"), res.evidence
    assert res.reasons
    # by default a failed verdict falls back to a global start
    if res.status == "failed":
        again = register(src, tgt)
        assert "global start" in again.stop_reason
        assert np.degrees(so3.angle(again.estimate.rotation
                                    @ truth.rotation.T)) < 2.0
        assert again.status != "failed"


def test_a_free_rotation_is_not_ok_and_is_named():
    """Two samplings of a sphere: the rotation is free, and said so."""
    src, tgt = _sphere(3)
    res = register(src, tgt)
    assert res.status != "ok"
    assert any("rotation" in r for r in res.reasons)


def test_nothing_to_align_fails():
    """A sphere against a plane: failed, with reasons, nothing hidden."""
    res = register(*_mismatch(5))
    assert res.status == "failed"
    assert any("no usable" in r for r in res.reasons)


def test_absurd_covariances_are_suspect():
    """1e30 m^2 point covariances (round 1 said OK) are named, not trusted."""
    src, tgt, _ = _object(4, 3.0, n=4000)
    huge = np.broadcast_to(np.eye(3) * 1e30, (len(src), 3, 3))
    src = Cloud(src.points, huge.copy())
    tgt = Cloud(tgt.points, huge[:len(tgt)].copy())
    res = register(src, tgt)
    assert res.status != "ok"
    assert any("absurd point covariances" in r for r in res.reasons)


def test_known_pairs_verdict_from_residuals(rng):
    """Index mode: residuals beyond absolute covariances, collinear points."""
    src = rng.normal(size=(200, 3))
    tgt = src + rng.normal(size=(200, 3)) * 0.1       # 10 cm noise
    cfg = RegistrationConfig()
    cfg.correspondence.method = "index"
    cfg.covariance.model = "isotropic"
    cfg.covariance.sigma = 0.01                       # claims 1 cm
    res = register(Cloud(src), Cloud(tgt), cfg)
    assert res.status == "suspect"
    assert any("residuals exceed" in r for r in res.reasons)
    cfg.covariance.sigma = 0.1 / np.sqrt(2.0)          # as drawn
    assert register(Cloud(src), Cloud(tgt), cfg).status == "ok"
    line = np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 3.0])
    res = register(Cloud(line), Cloud(line + 0.5), cfg)
    assert res.status == "suspect"
    assert any("collinear" in r for r in res.reasons)


def test_cli_exits_3_on_failed_and_writes_status(tmp_path, capsys):
    """align: the verdict and reasons printed, JSON written, exit 3."""
    src, tgt = _mismatch(5)
    write_cloud(src, str(tmp_path / "a.ply"))
    write_cloud(tgt, str(tmp_path / "b.ply"))
    out = tmp_path / "r.json"
    rc = main(["align", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"),
               "--json", str(out), "--aligned", str(tmp_path / "c.ply")])
    assert rc == EXIT_FAILED == 3
    text = capsys.readouterr()
    assert "verdict      failed" in text.out
    assert "failed its verdict" in text.err
    doc = json.loads(out.read_text())
    assert doc["status"] == "failed" and doc["reasons"]
    assert not os.path.exists(tmp_path / "c.ply")


def test_cli_exits_0_when_ok(tmp_path, right, capsys):
    """A right result: exit 0 and "verdict ok"."""
    src, tgt, _ = _object(1, 3.0)
    write_cloud(src, str(tmp_path / "a.ply"))
    write_cloud(tgt, str(tmp_path / "b.ply"))
    assert main(["align", str(tmp_path / "a.ply"),
                 str(tmp_path / "b.ply")]) == 0
    assert "verdict      ok" in capsys.readouterr().out


def _messages(src: Cloud, tgt: Cloud, types):
    store = typestore()
    src = Cloud(src.points, src.covariances, frame_id="s", stamp=10 ** 9)
    tgt = Cloud(tgt.points, tgt.covariances, frame_id="t", stamp=10 ** 9)
    return (to_pointcloud2(src, types.PointCloud2, typestore=store),
            to_pointcloud2(tgt, types.PointCloud2, typestore=store))


def test_session_publishes_nothing_for_failed_and_warns_for_suspect():
    """The node's rules: failed -> ERROR only; suspect -> WARN + outputs."""
    types = messages.rosbags_types(typestore())
    session = RegistrationSession(NodeConfig(), types)
    out = session.process(_messages(*_mismatch(6), types))
    assert out.error and "failed the verdict" in out.error
    assert set(out.messages) == {"diagnostics"}
    assert messages.status_level(out.messages["diagnostics"]) == \
        messages.ERROR
    values = messages.status_values(out.messages["diagnostics"])
    assert values["status"] == "failed" and values["reasons"]
    src, tgt, _ = _object(7, 3.0, n=4000)
    huge = np.eye(3) * 1e6
    src = Cloud(src.points, np.broadcast_to(huge, (len(src), 3, 3)).copy())
    tgt = Cloud(tgt.points, np.broadcast_to(huge, (len(tgt), 3, 3)).copy())
    ok = session.process(_messages(src, tgt, types))
    assert ok.error is None
    assert {"transform", "pose", "scale", "diagnostics"} <= set(ok.messages)
    assert messages.status_level(ok.messages["diagnostics"]) == \
        messages.WARN
