"""``lie-registration reconstruct``: matches CSV + intrinsics -> PLY."""

import json

import numpy as np
import pytest

from lie_registration.apps.cli import main
from lie_registration.clouds.files import read_cloud
from lie_registration.vision.simulate import two_view_scene


@pytest.fixture(scope="module")
def matches(tmp_path_factory):
    """Write noisy matches with and without a header, and the truth."""
    d = tmp_path_factory.mktemp("matches")
    scene = two_view_scene(np.random.default_rng(3), n=60)
    y1, y2 = scene.noisy(np.random.default_rng(4), 0.5)
    rows = np.column_stack([y1, y2])
    np.savetxt(d / "m.csv", rows, delimiter=",", header="x1,y1,x2,y2",
               comments="")
    np.savetxt(d / "bare.csv", rows, delimiter=",")
    (d / "camera.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n"
        "  cols: 3\n  data: [600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, "
        "0.0, 1.0]\n")
    return d, scene


def test_reconstruct_writes_a_cloud_with_covariances(matches, capsys):
    """PLY with cov_* properties in the |t| = 1 gauge, JSON beside it."""
    d, scene = matches
    rc = main(["reconstruct", str(d / "m.csv"), "--intrinsics", "600",
               "320", "240", "-o", str(d / "out.ply"), "--json",
               str(d / "out.json")])
    assert rc == 0
    out = capsys.readouterr().out
    for word in ("Sampson RMS", "rotation", "baseline", "points", "wrote"):
        assert word in out
    cloud = read_cloud(d / "out.ply")
    assert len(cloud) == 60 and cloud.covariances is not None
    base = np.linalg.norm(scene.translation)
    err = np.linalg.norm(cloud.points - scene.points / base, axis=1)
    assert np.median(err) < 0.05
    doc = json.loads((d / "out.json").read_text())
    assert doc["status"] == "ok"
    assert np.linalg.norm(doc["translation"]) == pytest.approx(1.0)
    assert np.array(doc["fundamental"]["covariance"]).shape == (9, 9)


def test_reconstruct_reads_camera_info_yaml_and_bare_csv(matches, capsys):
    """Intrinsics as ROS camera_info YAML; a CSV without header."""
    d, _ = matches
    rc = main(["reconstruct", str(d / "bare.csv"), "--intrinsics",
               str(d / "camera.yaml"), "-o", str(d / "bare.npz"),
               "--robust", "--no-pose-uncertainty"])
    assert rc == 0
    assert len(read_cloud(d / "bare.npz")) >= 55


NINE = "".join(f"{i},2,3,{i}\n" for i in range(9))     # nine distinct


@pytest.mark.parametrize("content,args,message", [
    ("x1,y1,x2,y2\n1,2,3\n", ["600", "320", "240"], "line 2: 3 fields, expected 4"),
    ("a,b,c,d\n1,2,3,4\n", ["600", "320", "240"], "lacks columns"),
    ("1,2,3,4\n" * 5, ["600", "320", "240"], "at least 8 are needed"),
    (NINE, ["600", "320"], "expects 3"),
    (NINE, ["-600", "320", "240"], "intrinsic matrix"),
    (NINE, ["missing.yaml"], "cannot read"),
    ("1,2,3,4\n" * 9, ["600", "320", "240"], "only 1 distinct"),
])
def test_reconstruct_errors_are_one_line(tmp_path, capsys, content, args,
                                         message):
    """Bad matches or intrinsics: exit 1 and the cause on stderr."""
    path = tmp_path / "m.csv"
    path.write_text(content)
    rc = main(["reconstruct", str(path), "--intrinsics", *args, "-o",
               str(tmp_path / "o.ply")])
    err = capsys.readouterr().err
    assert rc == 1 and message in err, err
    assert err.count("\n") == 1


def test_reconstruct_checks_outputs_first_and_leaves_nothing(matches, capsys,
                                                             monkeypatch):
    """A bad output path fails before the work; a late failure leaves none."""
    d, _ = matches
    base = ["reconstruct", str(d / "m.csv"), "--intrinsics", "600", "320",
            "240"]
    assert main(base + ["-o", str(d / "nowhere" / "o.ply")]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert main(base + ["-o", str(d / "o.xyz")]) == 1
    assert "unknown cloud file type" in capsys.readouterr().err
    from lie_registration.clouds import files

    def fail(cloud, path):
        raise files.CloudFileError(f"{path}: disk full")
    monkeypatch.setattr(files, "write_cloud", fail)
    assert main(base + ["-o", str(d / "late.ply"), "--json",
                        str(d / "late.json")]) == 1
    assert "cannot write the outputs" in capsys.readouterr().err
    assert not list(d.glob("*late*")) and not list(d.glob(".late*"))


@pytest.mark.parametrize("robust", [[], ["--robust"]])
def test_reconstruct_of_random_matches_is_not_ok(tmp_path, capsys, robust):
    """100 random matches: a warning and status "suspect", not "ok"."""
    rng = np.random.default_rng(8)
    rows = np.column_stack([rng.uniform([0, 0], [640, 480], (100, 2)),
                            rng.uniform([0, 0], [640, 480], (100, 2))])
    np.savetxt(tmp_path / "random.csv", rows, delimiter=",")
    main(["reconstruct", str(tmp_path / "random.csv"), "--intrinsics",
          "600", "320", "240", "-o", str(tmp_path / "out.ply"), "--json",
          str(tmp_path / "out.json")] + robust)
    doc = json.loads((tmp_path / "out.json").read_text())
    assert doc["status"] == "suspect"
    assert "no better than random" in capsys.readouterr().err


def test_reconstruct_counts_repeated_matches_once(tmp_path, capsys):
    """Every match twice: the same F covariance and cloud as once."""
    scene = two_view_scene(np.random.default_rng(3), n=60)
    y1, y2 = scene.noisy(np.random.default_rng(4), 0.5)
    rows = np.column_stack([y1, y2])
    np.savetxt(tmp_path / "once.csv", rows, delimiter=",")
    np.savetxt(tmp_path / "twice.csv", np.vstack([rows, rows]),
               delimiter=",")
    docs = []
    for name in ("once", "twice"):
        assert main(["reconstruct", str(tmp_path / f"{name}.csv"),
                     "--intrinsics", "600", "320", "240", "-o",
                     str(tmp_path / f"{name}.ply"), "--json",
                     str(tmp_path / f"{name}.json")]) == 0
        docs.append(json.loads((tmp_path / f"{name}.json").read_text()))
    assert "60 of 120 matches repeat an earlier" in capsys.readouterr().out
    assert docs[1]["fundamental"]["duplicates"] == 60
    np.testing.assert_allclose(docs[1]["fundamental"]["covariance"],
                               docs[0]["fundamental"]["covariance"],
                               rtol=1e-6, atol=1e-18)
    assert len(read_cloud(tmp_path / "twice.ply")) == 60
