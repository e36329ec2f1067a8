"""The README's Python quick start is examples/quickstart.py, and it runs."""

import os
import re
import subprocess
import sys

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def _readme_block() -> str:
    text = open(os.path.join(REPO, "README.md")).read()
    section = text.split("## Quick start: Python", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_quick_start_is_the_example_file():
    """The code in the README is the file CI runs, character for character."""
    with open(os.path.join(REPO, "examples", "quickstart.py")) as f:
        assert _readme_block() == f.read()


def test_quick_start_runs_as_written():
    """It runs in a fresh interpreter and recovers the true scales."""
    out = subprocess.run([sys.executable, "examples/quickstart.py"],
                         cwd=REPO, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert "known pairs: scale 1.050" in out.stdout
    assert "two scans: scale 1.100" in out.stdout
