"""The lie-registration command: align, its outputs and its errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from lie_registration.clouds import simulate
from lie_registration.apps.cli import main
from lie_registration.clouds.files import read_cloud, write_cloud
from lie_registration.registration.config import RegistrationConfig
from lie_registration.estimation.estimate import SimilarityEstimate


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    """Write a synthetic pair (PLY with covariances, CSV without)."""
    d = tmp_path_factory.mktemp("pair")
    src, tgt, truth = simulate.lidar_pair(0, scale=1.1)
    write_cloud(src, d / "source.ply")
    write_cloud(tgt, d / "target.ply")
    write_cloud(type(src)(src.points), d / "source_nocov.csv")
    return d, truth


def test_align_writes_json_params_and_aligned_cloud(pair_files, capsys):
    """Summary on stdout; JSON with the result and the config used."""
    d, truth = pair_files
    out = d / "result.json"
    rc = main(["align", str(d / "source.ply"), str(d / "target.ply"),
               "--voxel-size", "0.5", "--json", str(out), "--aligned",
               str(d / "aligned.ply"), "--pairs"])
    assert rc == 0
    text = capsys.readouterr().out
    for word in ("rotation", "deg about", "translation", "scale", "+-",
                 "sigma_hat", "J =", "source points paired", "time"):
        assert word in text
    doc = json.loads(out.read_text())
    est = SimilarityEstimate.from_dict(doc)
    assert abs(est.scale - truth.scale) < 1e-3
    assert np.linalg.norm(est.translation - truth.translation) < 0.06
    assert doc["config"]["preprocess"]["voxel_size"] == 0.5
    assert len(doc["pairs"]) == doc["num_inliers"]
    params = RegistrationConfig.from_yaml(d / "result.params.yaml")
    assert params.preprocess.voxel_size == 0.5
    aligned = read_cloud(d / "aligned.ply")
    assert len(aligned) == len(read_cloud(d / "source.ply"))
    # The JSON is a valid --initial for the next run.  (A rigid model on
    # these clouds, 1.1 apart in scale, fails its verdict: exit 3.)
    assert main(["align", str(d / "source.ply"), str(d / "target.ply"),
                 "--initial", str(out)]) == 0
    assert main(["align", str(d / "source.ply"), str(d / "target.ply"),
                 "--initial", str(out), "--model", "rigid"]) == 3


def test_covariance_model_options_for_clouds_without_covariances(
        pair_files, capsys):
    """A CSV without covariance columns takes the model given on the line."""
    d, _ = pair_files
    rc = main(["align", str(d / "source_nocov.csv"), str(d / "target.ply"),
               "--covariance-model", "range_bearing", "--sigma",
               "0.03", "--sigma-angle", "0.002", "--sensor-origin", "0", "0",
               "0", "--set", "preprocess.min_range=0.1", "--json",
               str(d / "r2.json")])
    assert rc == 0
    doc = json.loads((d / "r2.json").read_text())
    assert doc["config"]["covariance"]["sigma"] == 0.03
    assert doc["config"]["preprocess"]["min_range"] == 0.1


@pytest.mark.parametrize("argv,message", [
    (["align", "missing.ply", "missing2.ply"], "missing.ply: no such file"),
    (["align", "{d}/source.ply", "{d}/target.ply", "--voxel-size", "-2"],
     "preprocess.voxel_size = -2.0 is out of range"),
    (["align", "{d}/source.ply", "{d}/target.ply", "--set", "nonsense"],
     "--set expects NAME=VALUE"),
    (["align", "{d}/source.ply", "{d}/target.ply", "--set", "a.b=1"],
     "unknown parameter 'a.b'"),
    (["align", "{d}/source.ply", "{d}/target.ply", "--initial",
      "{d}/source_nocov.csv"], "initial .*not a transform"),
    (["align", "{d}/source.ply", "{d}/nothing.xyz"],
     "unknown cloud file type"),
    (["align", "{d}/source.ply", "{d}/target.ply", "--correspondences",
      "index"], "index correspondences pair row i of .* but they have "
     "13029 and 13090 rows"),
])
def test_bad_files_and_options_give_one_line_and_exit_1(pair_files, capsys,
                                                        argv, message):
    """Each user error is one line on stderr and exit status 1."""
    d, _ = pair_files
    rc = main([a.format(d=d) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 1
    assert len(err.splitlines()) == 1
    assert err.startswith("lie-registration: error: ")
    import re
    assert re.search(message, err), err


def test_help_is_complete():
    """--help lists every option; a bad option is argparse's exit 2."""
    out = subprocess.run([sys.executable, "-m", "lie_registration.apps.cli",
                          "align", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for opt in ("--params-file", "--model", "--correspondences", "--initial",
                "--voxel-size", "--covariance-model", "--sigma",
                "--sensor-origin", "--json", "--aligned", "--set"):
        assert opt in out.stdout
    bad = subprocess.run([sys.executable, "-m", "lie_registration.apps.cli",
                          "align", "a", "b", "--model", "affine"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "invalid choice" in bad.stderr


def test_bag_and_demo_help():
    """The bag and demo subcommands document their options and the rule."""
    out = subprocess.run([sys.executable, "-m", "lie_registration.apps.cli",
                          "bag", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    text = " ".join(out.stdout.split())
    for opt in ("INPUT_BAG", "--output", "--csv", "--params-file", "--mode",
                "--source-topic", "--target-topic", "--topic", "--storage",
                "--overwrite", "--set", "--no-progress"):
        assert opt in text
    assert "ending in /source/points" in text
    assert "only one whose last name component is points" in text
    out = subprocess.run([sys.executable, "-m", "lie_registration.apps.cli",
                          "demo", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for opt in ("--bag", "--rate", "--generate-only", "--no-gps"):
        assert opt in out.stdout
    bad = subprocess.run([sys.executable, "-m", "lie_registration.apps.cli",
                          "bag", "in_bag"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--output" in bad.stderr


def test_bag_bad_parameters_are_one_line(tmp_path, capsys):
    """A bad --set or --params-file for bag: one line, exit 1."""
    rc = main(["bag", str(tmp_path), "-o", str(tmp_path / "o"), "--set",
               "node.slop=-1"])
    assert rc == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "node.slop" in err
    rc = main(["bag", str(tmp_path), "-o", str(tmp_path / "o"),
               "--params-file", str(tmp_path / "none.yaml")])
    assert rc == 1
    assert "none.yaml: cannot read" in capsys.readouterr().err
