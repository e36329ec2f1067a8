"""registration/kernel_cache.py: it warms every compiled kernel there is."""

import importlib
import pathlib
import subprocess
import sys

import pytest

import lie_registration
from lie_registration.registration import kernel_cache

PACKAGE = pathlib.Path(lie_registration.__file__).parent


def _core_modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = [p for p in path.relative_to(PACKAGE.parent).with_suffix(
            "").parts if p != "__init__"]
        if "ros" not in parts[1:2]:
            yield ".".join(parts)


def test_every_numba_kernel_of_the_package_is_in_the_cache_step():
    """A new kernel module must join kernel_cache.MODULES (install step)."""
    numba = pytest.importorskip("numba")
    from numba.core.registry import CPUDispatcher
    found = set()
    for name in _core_modules():
        module = importlib.import_module(name)
        for attr, obj in vars(module).items():
            if isinstance(obj, CPUDispatcher) and \
                    obj.py_func.__module__ == name:
                found.add(f"{name}.{attr}")
    assert found and numba.__version__
    assert found <= set(kernel_cache.dispatchers()), \
        found - set(kernel_cache.dispatchers())


def test_a_second_process_loads_everything_from_the_cache():
    """After warm_up, a new process compiles nothing: it only loads."""
    code = ("from lie_registration.registration import kernel_cache as k\n"
            "k.warm_up(); print(*k.cache_counts())\n")
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", code], check=True,
                             capture_output=True, text=True, timeout=600)
    loaded, compiled = map(int, out.stdout.split())
    assert compiled == 0 and loaded > 0, out.stdout
