"""
A manifest: the pairs or bags of a batch, refused whole before any work.

A malformed manifest names its first fault in one line, and the command
exits 1 without creating the output directory.
"""

import pytest

from lie_registration.apps import manifest
from lie_registration.apps.cli import main


@pytest.mark.parametrize("text, message", [
    ("", "empty manifest"),
    ("# only a comment\n\n", "empty manifest"),
    ("a,b\n1,2\n", "no 'source' and 'target' columns"),
    ("source,target,intial\na,b,c\n", "unknown column 'intial'"),
    ("source\na\n", "no 'target' column"),
    ("source,target,source\na,b,c\n", "column 'source' appears twice"),
    ("source,target\na,b\nc\n", "line 3: 1 fields, the header has 2"),
    ("source,target\n", "no rows below the header"),
    ("source,target,id\na,b,x\nc,d,x\n", "id 'x' is already used by line 2"),
    ("source,target,id\na,b,../up\n", "id '../up' is not a file name"),
    ("bag,source\nx,y\n", "unknown column 'source' for a bag manifest"),
    (b"source,target\n\xff\xfe,b\n", "not a UTF-8 text file"),
])
def test_malformed_manifest_is_refused_before_any_work(tmp_path, capsys,
                                                       text, message):
    """One line, exit 1, and no output directory."""
    path = tmp_path / "m.csv"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    with pytest.raises(manifest.ManifestError, match=message):
        manifest.read_manifest(path)
    rc = main(["batch", str(path), "--output", str(tmp_path / "out"),
               "--workers", "0"])
    err = capsys.readouterr().err
    assert rc == 1 and message.split("'")[0] in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("where, message", [
    ("missing", "no such manifest file or directory"),
    ("nobags", "no rosbag2 bags below it"),
])
def test_missing_manifest_or_no_bags(tmp_path, where, message):
    """A manifest that is not there, a directory with no bag."""
    (tmp_path / "nobags").mkdir()
    (tmp_path / "nobags" / "notes.txt").write_text("x")
    with pytest.raises(manifest.ManifestError, match=message):
        manifest.read_manifest(tmp_path / where)
