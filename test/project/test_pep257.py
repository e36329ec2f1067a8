"""Docstring style: pep257 with the ament_pep257 rules, as ROS packages do."""

import pytest
from ament_pep257.main import main


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    """Every module, class and function docstring follows pep257."""
    rc = main(argv=["lie_registration", "test", "examples", "benchmarks"])
    assert rc == 0, "Found code style errors / warnings"
