"""An initial transform's text: keywords, a 4x4 matrix, x y z qx qy qz qw."""

import numpy as np
import pytest

from lie_registration.registration.errors import RegistrationInputError
from lie_registration.registration.initial import parse_initial


@pytest.mark.parametrize("spec, expect", [
    ("", None), ("identity", "identity"), ("centroid", "centroid"),
    ("1 0 0 1  0 1 0 2  0 0 1 3  0 0 0 1", [1.0, 2.0, 3.0]),
    ("1;2;3;0;0;0;1", [1.0, 2.0, 3.0]),
])
def test_initial_cells(spec, expect):
    """Keywords, a 4x4 matrix, x y z qx qy qz qw."""
    got = parse_initial(spec)
    if expect is None or isinstance(expect, str):
        assert got == expect
    else:
        assert np.allclose(got.translation, expect)
        assert np.allclose(got.rotation, np.eye(3))


@pytest.mark.parametrize("spec, message", [
    ("1 2 3 0 0 0 2", "has norm 2, not 1"),
    ("1 2 3 nan 0 0 1", "'nan' is not a finite number"),
    ("nan 0 0 0 0 0 1", "'nan' is not a finite number"),
    (" ".join(["nan"] * 16), "initial '[nan ]+': 'nan' is not a finite"),
    ("0 0 0 0  0 0 0 0  0 0 0 0  0 0 0 1", "determinant 0"),
    ("1 2 3", "3 numbers; expected 16"),
    ("no/such.json", "initial no/such.json: cannot read"),
])
def test_bad_initial_cells(spec, message):
    """A bad transform names what is wrong."""
    with pytest.raises(RegistrationInputError, match=message):
        parse_initial(spec)
