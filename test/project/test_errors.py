"""One exception base: every error the package raises derives from it."""

import ast
import importlib
import inspect
import pathlib

import pytest

import lie_registration
from lie_registration import LieRegistrationError

PACKAGE = pathlib.Path(lie_registration.__file__).parent


def _core_modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = [p for p in rel.parts if p != "__init__"]
        if "ros" not in parts[1:2]:          # ros/ needs rclpy
            yield ".".join(parts)


@pytest.mark.parametrize("name", list(_core_modules()))
def test_every_error_class_derives_from_the_base(name):
    module = importlib.import_module(name)
    for obj in vars(module).values():
        if inspect.isclass(obj) and issubclass(obj, BaseException) and \
                obj.__module__ == name:
            assert issubclass(obj, LieRegistrationError), \
                f"{name}.{obj.__name__} does not derive from " \
                f"LieRegistrationError"


def test_specific_errors_keep_their_builtin_bases():
    from lie_registration import EstimationInputError, RegistrationError
    from lie_registration.registration.config import ConfigError
    assert issubclass(EstimationInputError, ValueError)
    assert issubclass(ConfigError, ValueError)
    assert issubclass(RegistrationError, RuntimeError)


def test_static_imports_match_the_lazy_table():
    """Type checkers see the same names, from the same modules (py.typed)."""
    tree = ast.parse((PACKAGE / "__init__.py").read_text())
    static = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", "") == \
                "TYPE_CHECKING":
            for imp in node.body:
                for alias in imp.names:
                    static[alias.name] = imp.module
    assert static == lie_registration._PUBLIC
    assert (PACKAGE / "py.typed").exists()
    # Each static name resolves where it is imported from, without mypy.
    for name, module in static.items():
        assert hasattr(importlib.import_module(module), name), (module, name)


def test_all_lists_every_public_name():
    assert sorted(lie_registration.__all__) == sorted(
        list(lie_registration._PUBLIC) + ["LieRegistrationError"])
