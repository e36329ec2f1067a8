"""Code style: flake8 with the ament_flake8 rules, as ROS packages do."""

import pytest
from ament_flake8.main import main_with_errors


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    """The package, tests, examples and benchmarks pass flake8."""
    rc, errors = main_with_errors(argv=[
        "lie_registration", "test", "examples", "benchmarks", "setup.py"])
    assert rc == 0, "Found %d code style errors / warnings:\n" % len(
        errors) + "\n".join(errors)
