"""
The command line under bad input and signals (the issue 13 audit).

One line, no traceback, no half-written outputs, for align and bag.
"""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from lie_registration.apps import align as align_command
from lie_registration.apps import signals
from lie_registration.apps.cli import build_parser, main
from lie_registration.clouds import simulate
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.files import (CloudFileError, read_cloud,
                                           write_cloud)
from lie_registration.clouds.outputs import is_temporary
from lie_registration.rosmsg import bags
from rosmsg.test_bags import cloud_msg, SMALL, write_bag

CLI = [sys.executable, "-m", "lie_registration.apps.cli"]


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """Write a small synthetic pair as NPZ files with covariances."""
    d = tmp_path_factory.mktemp("edges")
    src, tgt, truth = simulate.lidar_pair(0, **SMALL)
    write_cloud(src, d / "s.npz")
    write_cloud(tgt, d / "t.npz")
    return d


def _one_line(capsys, text):
    err = capsys.readouterr().err
    assert "Traceback" not in err and text in err, err
    return err


@pytest.mark.parametrize("content, text", [
    (b"", "empty file"),
    (None, "cannot read (truncated or not a NPZ file"),
])
def test_empty_and_truncated_npz(pair, tmp_path, capsys, content, text):
    """One line naming the file, exit 1."""
    bad = tmp_path / "bad.npz"
    data = (pair / "s.npz").read_bytes()
    bad.write_bytes(data[:len(data) // 2] if content is None else content)
    assert main(["align", str(bad), str(pair / "t.npz")]) == 1
    _one_line(capsys, f"{bad}: {text}")


def test_outputs_are_checked_before_the_work_and_never_half_written(
        pair, tmp_path, capsys, monkeypatch):
    """An unwritable --aligned fails at once; a late failure leaves nothing."""
    from lie_registration.registration import pipeline

    calls = []
    monkeypatch.setattr(pipeline, "register",
                        lambda *a, **k: calls.append(1))
    out = tmp_path / "r.json"
    assert main(["align", str(pair / "s.npz"), str(pair / "t.npz"),
                 "--json", str(out), "--aligned",
                 str(tmp_path / "missing" / "a.ply")]) == 1
    _one_line(capsys, "directory")
    assert main(["align", str(pair / "s.npz"), str(pair / "t.npz"),
                 "--aligned", str(tmp_path / "a.xyz")]) == 1
    _one_line(capsys, "unknown cloud file type")
    assert main(["align", str(pair / "s.npz"), str(pair / "t.npz"),
                 "--json", str(tmp_path)]) == 1
    _one_line(capsys, "is an existing directory")
    assert not calls                            # no registration ran
    monkeypatch.undo()
    # The aligned cloud cannot be written after the work: nothing remains.
    from lie_registration.clouds import files

    def fail(cloud, path):
        raise files.CloudFileError(f"{path}: disk full")
    monkeypatch.setattr(files, "write_cloud", fail)
    assert main(["align", str(pair / "s.npz"), str(pair / "t.npz"),
                 "--voxel-size", "1.0", "--json", str(out), "--aligned",
                 str(tmp_path / "a.ply")]) == 1
    _one_line(capsys, "cannot write the outputs")
    assert sorted(os.listdir(tmp_path)) == []


@pytest.mark.parametrize("item, text", [
    ("outer.max_iterations=[1,", "not valid YAML"),
    ("=3", "expects NAME=VALUE"),
    ("outer.max_iterations", "expects NAME=VALUE"),
    ("outer.nope=1", "unknown parameter"),
    ("covariance.origin=[0, .nan, 0]", "covariance.origin[1]"),
])
def test_malformed_set_values(pair, capsys, item, text):
    """--set errors are one line, for align and bag alike."""
    assert main(["align", str(pair / "s.npz"), str(pair / "t.npz"),
                 "--set", item]) == 1
    _one_line(capsys, text)
    assert main(["bag", str(pair), "-o", str(pair / "o"), "--set",
                 item]) == 1
    _one_line(capsys, text)


def test_help_has_no_default_none_and_version_prints(capsys):
    """Defaults shown are real ones; --version gives the version."""
    text = build_parser()._subparsers._group_actions[0].choices[
        "align"].format_help()
    assert "(default: None)" not in text and "default: False" not in text
    assert "[auto; preprocess.voxel_size]" in " ".join(text.split())
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.startswith("lie-registration 0.1.0")


def test_nan_rows_are_dropped_and_counted_like_pointcloud2(
        tmp_path, capsys):
    """CSV rows with NaN/Inf points or covariances: dropped, counted."""
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3))
    cloud = Cloud(pts, np.tile(np.eye(3) * 1e-4, (50, 1, 1)))
    write_cloud(cloud, tmp_path / "c.csv")
    lines = (tmp_path / "c.csv").read_text().splitlines()
    lines[3] = "nan," + lines[3].split(",", 1)[1]
    cols = lines[7].split(",")
    cols[4] = "inf"
    lines[7] = ",".join(cols)
    (tmp_path / "c.csv").write_text("\n".join(lines) + "\n")
    got, dropped = read_cloud(tmp_path / "c.csv", return_dropped=True)
    assert dropped == 2 and len(got) == 48
    np.testing.assert_array_equal(got.points[2], pts[3])
    assert main(["align", str(tmp_path / "c.csv"), str(tmp_path / "c.csv"),
                 "--correspondences", "index"]) == 0
    assert "dropped 2 pairs with a NaN/Inf value" in capsys.readouterr().err


def test_write_cloud_with_swapped_arguments_says_so(tmp_path):
    """write_cloud(path, cloud) is a mistake the message names."""
    cloud = Cloud(np.zeros((3, 3)))
    with pytest.raises(CloudFileError, match="arguments are swapped"):
        write_cloud(str(tmp_path / "a.ply"), cloud)
    with pytest.raises(CloudFileError, match="must be a Cloud"):
        write_cloud(np.zeros((3, 3)), tmp_path / "a.ply")


def test_broken_pipe_is_quiet(pair):
    """lie-registration ... | head -1: no BrokenPipeError."""
    proc = subprocess.run(
        ["sh", "-c", " ".join(CLI + ["align", str(pair / "s.npz"),
                                     str(pair / "t.npz"), "--voxel-size",
                                     "1.0"]) + " | head -c 1"],
        capture_output=True, text=True, timeout=120)
    assert "BrokenPipe" not in proc.stderr and "Traceback" not in \
        proc.stderr, proc.stderr


def _interrupt(argv, sig, when, cwd):
    proc = subprocess.Popen(CLI + argv, cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    when(proc)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    return proc.returncode, err


@pytest.mark.parametrize("delay", [0.4, 1.2])
def test_sigint_at_any_time_is_one_line(pair, tmp_path, delay):
    """Ctrl-C during imports (Open3D) or the work: exit 130, no traceback."""
    rc, err = _interrupt(["align", str(pair / "s.npz"), str(pair / "t.npz"),
                          "--json", str(tmp_path / "r.json")],
                         signal.SIGINT, lambda p: time.sleep(delay),
                         tmp_path)
    assert "Traceback" not in err, err
    # 130, or killed by SIGINT once the message is out (-2): a shell says
    # 130 for both.
    assert rc in (0, 130, -signal.SIGINT), (rc, err)
    if rc == 130:
        assert "interrupted" in err
        assert not any(tmp_path.iterdir())
    if rc == -signal.SIGINT:
        assert "interrupted" in err


class _DropsAnInterrupt:
    """Raises KeyboardInterrupt where Python cannot raise (as ctypes)."""

    def __del__(self):
        raise KeyboardInterrupt


def test_interrupt_python_drops_is_delivered_again(capsys):
    """A Ctrl-C in a callback (numba's, importlib's): sent again, quiet."""
    with signals.handlers():
        start = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            _DropsAnInterrupt()
            time.sleep(5)
        assert time.monotonic() - start < 4
    assert "Exception ignored" not in capsys.readouterr().err


def test_interrupt_wrapped_by_c_code_is_one_line(monkeypatch, capsys):
    """A SystemError with the KeyboardInterrupt as cause (numba): 130."""
    def align(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as err:
            raise SystemError("returned a result with an exception set") \
                from err
    monkeypatch.setattr(align_command, "run", align)
    assert main(["align", "a.npz", "b.npz"]) == 130
    assert capsys.readouterr().err == "lie-registration: interrupted\n"


@pytest.fixture
def slow_bag(tmp_path):
    """Write a bag of 12 small pairs (a few seconds of work)."""
    src, tgt, _ = simulate.lidar_pair(2, **SMALL)
    items = []
    for k in range(12):
        stamp = (100 + k) * 10 ** 9
        items += [("/source/points", bags.POINTCLOUD2, stamp,
                   cloud_msg(src, stamp)),
                  ("/target/points", bags.POINTCLOUD2, stamp + 1,
                   cloud_msg(tgt, stamp))]
    return write_bag(tmp_path / "in", items)


def test_sigterm_during_bag_leaves_nothing(slow_bag, tmp_path):
    """SIGTERM mid-run: exit 143, no temporary bag or CSV left."""
    def started(proc):
        end = time.monotonic() + 60
        while time.monotonic() < end and not any(
                is_temporary(p.name) for p in tmp_path.iterdir()):
            time.sleep(0.02)
        time.sleep(0.3)
    rc, err = _interrupt(["bag", str(slow_bag), "-o", str(tmp_path / "out"),
                          "--csv", str(tmp_path / "r.csv")],
                         signal.SIGTERM, started, tmp_path)
    assert rc == 143 and "terminated" in err and "Traceback" not in err, \
        (rc, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]


def test_bag_refuses_an_existing_params_file_and_fails_if_all_fail(
        slow_bag, tmp_path, capsys):
    """OUTPUT.params.yaml needs --overwrite; every pair failed -> exit 1."""
    (tmp_path / "out.params.yaml").write_text("keep")
    argv = ["bag", str(slow_bag), "-o", str(tmp_path / "out"),
            "--no-progress"]
    assert main(argv) == 1
    _one_line(capsys, "parameter file exists already")
    assert (tmp_path / "out.params.yaml").read_text() == "keep"
    # Every pair fails (no overlap within 1 mm): exit status 1.
    assert main(argv + ["--overwrite", "--set",
                        "preprocess.max_range=0.5"]) == 1
    _one_line(capsys, "every pair failed")
