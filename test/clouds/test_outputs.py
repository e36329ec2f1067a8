"""
What a command may write over: the overwrite rule of every command.

An output that exists and was not made by this run is refused with one
line naming it and saying --overwrite; an output that is an input is
refused even with --overwrite; a directory with other content is never
replaced; batch removes only the temporaries it can prove are its own.
"""

import json
import os
import stat

import numpy as np
import pytest

from lie_registration.apps.cli import main
from lie_registration.clouds import simulate
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.files import write_cloud
from lie_registration.clouds.outputs import (check_output, is_temporary,
                                             OutputError, Outputs,
                                             temporary_name)
from lie_registration.vision.simulate import two_view_scene
from conftest import one_line_error

SMALL = {"beams": 16, "azimuth_steps": 450}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Write a small cloud pair (NPZ), matches, a manifest, a params file."""
    d = tmp_path_factory.mktemp("inputs")
    src, tgt, _ = simulate.lidar_pair(0, **SMALL)
    write_cloud(src, d / "s.npz")
    write_cloud(tgt, d / "t.npz")
    scene = two_view_scene(np.random.default_rng(3), n=40)
    y1, y2 = scene.noisy(np.random.default_rng(4), 0.5)
    np.savetxt(d / "m.csv", np.column_stack([y1, y2]), delimiter=",",
               header="x1,y1,x2,y2", comments="")
    (d / "pairs.csv").write_text("source,target\ns.npz,t.npz\n")
    (d / "params.yaml").write_text("outer:\n  max_iterations: 40\n")
    return d


def _snapshot(folder):
    """Return {relative path: bytes or 'dir'} of everything below folder."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs:
            out[os.path.relpath(os.path.join(root, name), folder)] = "dir"
        for name in files:
            path = os.path.join(root, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, folder)] = f.read()
    return out


# -- the rule itself ------------------------------------------------------

def test_check_output_refuses_inputs_existing_paths_and_directories(
        tmp_path):
    """The rule in one function: input, existing, directory, missing dir."""
    f = tmp_path / "a.json"
    f.write_text("{}")
    link = tmp_path / "link.json"
    link.symlink_to(f)
    with pytest.raises(OutputError, match="is an input"):
        check_output(link, inputs=[f], overwrite=True)
    with pytest.raises(OutputError, match="--overwrite"):
        check_output(f)
    assert check_output(f, overwrite=True) == f
    bag = tmp_path / "bag"
    bag.mkdir()
    with pytest.raises(OutputError, match="inside the input"):
        check_output(bag / "out.csv", inputs=[bag], overwrite=True)
    (bag / "thesis.tex").write_text("years")
    with pytest.raises(OutputError, match="not replaced"):
        check_output(bag, overwrite=True)
    with pytest.raises(OutputError, match="does not exist"):
        check_output(tmp_path / "nowhere" / "x.json")
    assert check_output(tmp_path / "new.json") == tmp_path / "new.json"


def test_outputs_commit_together_and_leave_nothing_on_failure(tmp_path):
    """Temporaries are hidden, recognised, renamed at the end or removed."""
    a, b = tmp_path / "a.json", tmp_path / "b.yaml"
    with Outputs() as out:
        out.claim(a)
        out.claim(b)
        with pytest.raises(OutputError, match="twice"):
            out.claim(tmp_path / "." / "a.json")
        out.write_text(a, "1")
        assert not a.exists() and is_temporary(out.temporary(a).name)
        out.write_text(b, "2")
    assert a.read_text() == "1" and b.read_text() == "2"
    with pytest.raises(RuntimeError):
        with Outputs(overwrite=True) as out:
            out.claim(a)
            out.write_text(a, "3")
            raise RuntimeError("late failure")
    assert a.read_text() == "1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.yaml"]
    assert is_temporary(temporary_name(tmp_path / "x.ply").name)
    assert not is_temporary("x.ply.part") and not is_temporary(".x.partial")


# -- item 3: align and reconstruct never write over their inputs ----------

@pytest.mark.parametrize("option, target", [
    ("--json", "t.npz"), ("--aligned", "s.npz"), ("--json", "params.yaml")])
def test_align_refuses_to_write_over_an_input(inputs, capsys, option,
                                              target):
    """Even with --overwrite: the input stays as it was."""
    before = _snapshot(inputs)
    for extra in ([], ["--overwrite"]):
        argv = ["align", str(inputs / "s.npz"), str(inputs / "t.npz"),
                option, str(inputs / target)] + extra
        if target == "params.yaml":
            argv += ["--params-file", str(inputs / "params.yaml")]
        assert main(argv) == 1
        one_line_error(capsys, str(inputs / target), "input")
    assert _snapshot(inputs) == before


def test_align_refuses_one_path_for_two_outputs(inputs, tmp_path, capsys):
    """--json x.ply --aligned x.ply: one line, nothing written or leaked."""
    x = tmp_path / "x.ply"
    assert main(["align", str(inputs / "s.npz"), str(inputs / "t.npz"),
                 "--json", str(x), "--aligned", str(x)]) == 1
    one_line_error(capsys, str(x), "twice")
    assert list(tmp_path.iterdir()) == []


def test_align_refuses_an_existing_output_unless_overwrite(inputs, tmp_path,
                                                           capsys):
    """A second run names the file and --overwrite; with it, replaces."""
    out = tmp_path / "r.json"
    out.write_text("my notes")
    argv = ["align", str(inputs / "s.npz"), str(inputs / "t.npz"),
            "--json", str(out)]
    assert main(argv) == 1
    one_line_error(capsys, str(out), "--overwrite")
    assert out.read_text() == "my notes"
    assert main(argv + ["--overwrite"]) == 0
    assert json.loads(out.read_text())["status"] in ("ok", "suspect")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "r.json", "r.params.yaml"]


def test_a_fifo_or_device_is_never_replaced(inputs, tmp_path, capsys):
    """--overwrite replaces a file, never a FIFO or a device (/dev/null)."""
    fifo = tmp_path / "r.json"
    os.mkfifo(fifo)
    with pytest.raises(OutputError, match="is an existing character device"):
        check_output("/dev/null", overwrite=True)
    assert main(["align", str(inputs / "s.npz"), str(inputs / "t.npz"),
                 "--json", str(fifo), "--overwrite"]) == 1
    one_line_error(capsys, str(fifo), "is an existing FIFO, not a file")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_reconstruct_refuses_to_write_over_its_matches(inputs, tmp_path,
                                                       capsys):
    """-o MATCHES.csv is refused; an existing -o needs --overwrite."""
    before = _snapshot(inputs)
    for extra in ([], ["--overwrite"]):
        assert main(["reconstruct", str(inputs / "m.csv"), "--intrinsics",
                     "600", "320", "240", "-o", str(inputs / "m.csv")]
                    + extra) == 1
        one_line_error(capsys, str(inputs / "m.csv"), "input")
    assert _snapshot(inputs) == before
    out = tmp_path / "c.ply"
    out.write_text("precious")
    argv = ["reconstruct", str(inputs / "m.csv"), "--intrinsics", "600",
            "320", "240", "-o", str(out)]
    assert main(argv) == 1
    one_line_error(capsys, str(out), "--overwrite")
    assert out.read_text() == "precious"
    assert main(argv + ["--overwrite"]) == 0
    assert out.read_bytes().startswith(b"ply")


# -- item 1: demo --bag never removes what is at PATH ----------------------

@pytest.mark.parametrize("kind", ["directory", "file"])
def test_demo_bag_refuses_an_existing_path(tmp_path, capsys, kind):
    """A directory with content or a file at PATH is left as it was."""
    path = tmp_path / "thesis"
    if kind == "directory":
        path.mkdir()
        (path / "chapter1.tex").write_text("three years of work")
    else:
        path.write_text("three years of work")
    before = _snapshot(tmp_path)
    for extra in ([], ["--overwrite"]):
        assert main(["demo", "--bag", str(path), "--generate-only"]
                    + extra) == 1
        one_line_error(capsys, str(path))
    assert _snapshot(tmp_path) == before


# -- item 2: batch cleans only its own directory ---------------------------

def test_batch_refuses_a_directory_that_is_not_a_batch_directory(
        inputs, tmp_path, capsys):
    """Its *.part and hidden .*.partial entries survive, with --overwrite too."""
    out = tmp_path / "work"
    out.mkdir()
    (out / "draft.part").write_text("mine")
    (out / ".cache.partial").mkdir()
    (out / ".cache.partial" / "data").write_text("mine too")
    (out / ".notes.part-1").write_text("and this")
    before = _snapshot(out)
    argv = ["batch", str(inputs / "pairs.csv"), "--output", str(out),
            "--workers", "0", "--no-progress"]
    assert main(argv) == 1
    one_line_error(capsys, str(out), "--overwrite")
    assert _snapshot(out) == before
    assert main(argv + ["--overwrite"]) == 0
    after = _snapshot(out)
    assert {k: v for k, v in after.items() if k in before} == before
    # Now it is a batch directory: a rerun needs no --overwrite, and what
    # the user left there still stands.
    assert main(argv) == 0
    assert {k: v for k, v in _snapshot(out).items() if k in before} == before


class _Frames:
    """The little of a simulated Drive that write_drive reads."""

    def __init__(self, n=2):
        """Make ``n`` frames of three points each."""
        self.frames = [type("Frame", (), {"index": k, "cloud": Cloud(
            np.eye(3) + k)})() for k in range(n)]

    def __iter__(self):
        """Yield the frames."""
        return iter(self.frames)

    def stamps_ns(self):
        """Return the stamps (ns)."""
        return np.arange(len(self.frames)) * 10 ** 8

    def poses(self):
        """Return identity poses, one a frame."""
        return np.tile(np.eye(4), (len(self.frames), 1, 1))


def test_write_drive_replaces_only_a_drive_directory(tmp_path):
    """The simulator's writer follows the rule: never a thesis."""
    from lie_registration.clouds import drive_files
    from lie_registration.clouds.files import CloudFileError

    out = drive_files.write_drive(_Frames(), tmp_path / "drive")
    assert sorted(p.name for p in out.iterdir()) == [
        "000000.ply", "000001.ply", "poses.tum", "times.txt"]
    with pytest.raises(CloudFileError, match="exists already"):
        drive_files.write_drive(_Frames(), out)
    drive_files.write_drive(_Frames(3), out, overwrite=True)
    assert len(list(out.glob("*.ply"))) == 3
    (out / "notes.txt").write_text("mine")
    with pytest.raises(CloudFileError, match="not replaced"):
        drive_files.write_drive(_Frames(), out, overwrite=True)
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drive"]
