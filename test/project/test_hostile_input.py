"""
Hostile input to the command line and the estimator: no wrong answer, one line.

Index pairs with NaN rows, collinear points, non-UTF-8 files, YAML's
"1e8", a cloud a thousand times larger, a worker without memory, a
duplicate manifest row, a malformed matches row, a message whose counts
mean what they say.
"""

import json
import math

import numpy as np
import pytest

from lie_registration import (Cloud, register, RegistrationConfig,
                              RegistrationError)
from lie_registration.apps import batch, batch_tasks
from lie_registration.apps.align import summary
from lie_registration.apps.cli import main
from lie_registration.clouds import simulate
from lie_registration.clouds.files import write_cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration import defaults
from lie_registration.registration.config import ConfigError
from lie_registration.registration.errors import RegistrationInputError
from lie_registration.registration.initial import parse_initial
from lie_registration.vision import read_bal
from lie_registration.vision.formats import FormatError
from conftest import one_line_error

NOT_UTF8 = b"\xff\xfe\x80 x1,y1,x2,y2 \x81\n"
SMALL = {"beams": 16, "azimuth_steps": 450}


def test_index_pairs_with_nan_rows_drop_whole_pairs(tmp_path, capsys, rng):
    """Drop NaN rows as whole pairs: 21.44 deg, not a shifted 77 deg."""
    n = 200
    pts = rng.normal(size=(n, 3)) * 5
    truth = SimilarityEstimate(rotation=so3.exp(math.radians(21.44) * np.array(
        [0.0, 0.6, 0.8])), translation=np.array([1.0, -2.0, 0.5]))
    cov = np.tile(np.eye(3) * 1e-4, (n, 1, 1))
    src = pts + rng.normal(size=pts.shape) * 7e-3
    tgt = truth.apply(pts) + rng.normal(size=pts.shape) * 7e-3
    src[[3, 50, 120]] = np.nan
    tgt[[7, 51]] = np.nan
    for name, p in (("s.csv", src), ("t.csv", tgt)):
        finite = np.isfinite(p).all(axis=1)
        write_cloud(Cloud(np.where(finite[:, None], p, 0.0), cov),
                    tmp_path / name)
        text = (tmp_path / name).read_text().splitlines()
        for row in np.flatnonzero(~finite):
            text[row + 1] = "nan," + text[row + 1].split(",", 1)[1]
        (tmp_path / name).write_text("\n".join(text) + "\n")
    out = tmp_path / "r.json"
    assert main(["align", str(tmp_path / "s.csv"), str(tmp_path / "t.csv"),
                 "--correspondences", "index", "--json", str(out)]) == 0
    assert "dropped 5 pairs with a NaN/Inf value" in capsys.readouterr().err
    doc = json.loads(out.read_text())
    est = SimilarityEstimate.from_dict(doc)
    assert math.degrees(so3.angle(est.rotation)) == pytest.approx(21.44,
                                                                  abs=0.05)
    assert doc["status"] == "ok" and doc["num_inliers"] == n - 5


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_collinear_index_pairs_say_degenerate_and_unknown_rotation(
        rng, noise):
    """Exactly or within the noise on a line: 'suspect', sd ~ 104 deg."""
    n = 100
    line = np.outer(np.linspace(-5, 5, n), [1.0, 0.5, 0.0])
    rot = so3.exp([0.1, 0.2, 0.3])
    src = line + rng.normal(size=line.shape) * noise
    tgt = line @ rot.T + [1.0, 2.0, 3.0] + rng.normal(size=line.shape) * 0.01
    cov = np.tile(np.eye(3) * 1e-4, (n, 1, 1))
    cfg = RegistrationConfig()
    cfg.set("correspondence.method", "index")
    result = register(Cloud(src, cov), Cloud(tgt, cov), cfg)
    assert result.status == "suspect"
    assert any("collinear" in r and "unobservable" in r
               for r in result.reasons), result.reasons
    axis = rot @ np.array([1.0, 0.5, 0.0]) / np.linalg.norm([1.0, 0.5, 0.0])
    var = axis @ result.estimate.covariance[:3, :3] @ axis
    assert math.degrees(math.sqrt(var)) > 90.0
    # The rest stays determined: the line's direction and position.
    assert np.linalg.norm(result.estimate.apply(line) - tgt, axis=1).max() \
        < 0.1


def test_non_utf8_files_give_one_line(tmp_path, capsys):
    """Matches, intrinsics and parameter files that are not text."""
    bad = tmp_path / "bad.bin"
    bad.write_bytes(NOT_UTF8 * 20)
    good = tmp_path / "m.csv"
    good.write_text("x1,y1,x2,y2\n" + "1,2,3,4\n" * 10)
    out = str(tmp_path / "o.ply")
    assert main(["reconstruct", str(bad), "--intrinsics", "600", "320",
                 "240", "-o", out]) == 1
    one_line_error(capsys, "bad.bin: not a UTF-8 text file")
    assert main(["reconstruct", str(good), "--intrinsics", str(bad),
                 "-o", out]) == 1
    one_line_error(capsys, "bad.bin: not a UTF-8 text file")
    s, t = tmp_path / "s.npz", tmp_path / "t.npz"
    write_cloud(Cloud(np.eye(3)), s)
    write_cloud(Cloud(np.eye(3)), t)
    assert main(["align", str(s), str(t), "--params-file", str(bad)]) == 1
    one_line_error(capsys, "bad.bin: not a UTF-8 text file")
    (tmp_path / "pairs.csv").write_text("source,target\ns.npz,t.npz\n")
    assert main(["batch", str(tmp_path / "pairs.csv"), "-o",
                 str(tmp_path / "out"), "--params-file", str(bad)]) == 1
    one_line_error(capsys, "bad.bin: not a UTF-8 text file")


def test_read_bal_of_an_empty_problem_is_a_format_error(tmp_path):
    """'0 0 0' and '1 1 0': no IndexError, a FormatError naming the line."""
    for text in ("0 0 0\n", "1 1 0\n" + "0\n" * 12):
        path = tmp_path / "p.txt"
        path.write_text(text)
        with pytest.raises(FormatError, match="line 1: .*at least one"):
            read_bal(path)


def test_a_five_field_matches_row_is_refused(tmp_path, capsys):
    """Every row has the header's fields (or x1 y1 x2 y2 without one)."""
    for text, line in (("x1,y1,x2,y2\n" + "1,2,3,4\n" * 9 + "1,2,3,4,5\n",
                        11), ("1,2,3,4\n" * 5 + "1,2,3,4,5\n" + "1,2,3,4\n"
                              * 4, 6)):
        path = tmp_path / "m.csv"
        path.write_text(text)
        assert main(["reconstruct", str(path), "--intrinsics", "600", "320",
                     "240", "-o", str(tmp_path / "o.ply")]) == 1
        one_line_error(capsys, f"line {line}: 5 fields, expected 4")


@pytest.mark.parametrize("value", ["1e8", " 1e8", "100000000"])
def test_a_yaml_1_1_numeric_string_is_a_number(value, tmp_path):
    """--set / params files: YAML 1.1 reads 1e8 as a string."""
    cfg = RegistrationConfig()
    cfg.set("preprocess.max_range", value)
    assert cfg.preprocess.max_range == 1e8
    cfg.set("covariance.origin", ["1e3", 0, "2.5"])
    assert cfg.covariance.origin == [1e3, 0.0, 2.5]
    (tmp_path / "p.yaml").write_text(
        "/**:\n  ros__parameters:\n    preprocess:\n      max_range: 1e8\n")
    assert RegistrationConfig.from_yaml(
        tmp_path / "p.yaml").preprocess.max_range == 1e8
    with pytest.raises(ConfigError, match="must be a number, got 'abc'"):
        cfg.set("preprocess.max_range", "abc")


def test_set_max_range_1e8_on_the_command_line(tmp_path, capsys):
    """The value the too-small-range message suggests is accepted."""
    s = tmp_path / "s.npz"
    write_cloud(Cloud(np.eye(3)), s)
    main(["align", str(s), str(s), "--set", "preprocess.max_range=1e8"])
    assert "must be a number" not in capsys.readouterr().err


def test_a_cloud_a_thousand_times_larger_derives_its_own_settings():
    """Derived lengths beyond the defaults' ranges are not refused."""
    src, tgt, _ = simulate.lidar_pair(0, **SMALL)
    big = Cloud(tgt.points * 1000.0, tgt.covariances * 1e6)
    cfg = RegistrationConfig()
    cfg.set("preprocess.max_range", 1e8)
    derived, chosen = defaults.derive(cfg, big)
    derived.validate()
    assert chosen["kiss_voxel_size"] > 100.0
    try:
        register(src, big, cfg, initial="centroid")
    except Exception as err:          # may fail to register: not on a name
        assert "kiss_voxel_size" not in str(err) and "range" not in str(err)


def test_a_nan_translation_in_an_initial_cell_says_so():
    """Not "the quaternion [0, 0, 0, 1] has norm 1, not 1"."""
    with pytest.raises(RegistrationInputError,
                       match="'nan' is not a finite number"):
        parse_initial("nan 0 0 0 0 0 1")


def test_a_worker_without_memory_says_out_of_memory(tmp_path):
    """--worker-memory 50: 'out of memory', not Open3D's ImportError."""
    src, tgt, _ = simulate.lidar_pair(0, beams=8, azimuth_steps=180)
    write_cloud(src, tmp_path / "s.pcd")
    write_cloud(tgt, tmp_path / "t.pcd")
    (tmp_path / "m.csv").write_text("source,target\ns.pcd,t.pcd\n")
    s = batch.run_batch(tmp_path / "m.csv", tmp_path / "out", workers=1,
                        worker_memory=50, progress=False)
    assert s.counts == {"error": 1}
    doc = json.loads(next((tmp_path / "out" / "pairs").iterdir())
                     .read_text())
    assert doc["error"] == ("out of memory: the worker's limit is 50 MB "
                            "(--worker-memory)")
    assert batch_tasks.out_of_memory(ImportError(
        "x.so: failed to map segment from shared object"))
    assert not batch_tasks.out_of_memory(ImportError("No module named x"))


def _quick(item, settings):
    """Record an ok row at once (a task for manifest bookkeeping)."""
    row = batch_tasks.base_row(item, settings)
    row.update(status="ok")
    doc = {"status": "ok", "batch": batch_tasks._info(item, [row])}
    batch_tasks.write_json(batch_tasks.result_path(settings.output, item),
                           doc)
    return {"status": "ok", "rows": [row]}


def test_a_duplicate_row_keeps_its_own_id(tmp_path):
    """results.csv names the duplicate by its id, pointing at the first."""
    (tmp_path / "m.csv").write_text("source,target,id\na.npz,b.npz,first\n"
                                    "a.npz,b.npz,second\n")
    s = batch.run_batch(tmp_path / "m.csv", tmp_path / "out", workers=0,
                        progress=False, task=_quick)
    rows = (tmp_path / "out" / "results.csv").read_text().splitlines()
    assert s.counts == {"ok": 1, "duplicate": 1}
    assert rows[1].startswith("2,first,") and rows[2].startswith("3,second,")
    assert "pairs/first.json" in rows[2]


def test_the_summary_counts_mean_what_they_say():
    """Pairs (both directions) apart from the source points that paired."""
    src, tgt, _ = simulate.lidar_pair(0, **SMALL)
    result = register(src, tgt)
    line = next(x for x in summary(result).splitlines()
                if x.startswith("pairs"))
    paired = int(line.split(";")[1].split()[0])
    of = int(line.split(" of ")[1].split()[0])
    assert int(line.split()[1].rstrip(";")) == result.num_inliers
    assert paired <= of == result.num_source
    assert "inliers" not in summary(result)


def test_points_at_1e300_m_give_their_distance_not_inf():
    """The all-out-of-range message states the nearest distance (no overflow)."""
    far = Cloud(np.full((50, 3), 1e300))
    with pytest.raises(RegistrationError, match="nearest at 1.732e"):
        register(far, far)
