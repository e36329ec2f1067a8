"""
Lazy public names for a package (PEP 562), shared by every room.

A package's ``__init__`` lists ``{name: module}`` and gets ``__getattr__``
and ``__dir__`` from ``exports``: ``from lie_registration import register``
imports lie_registration.registration.pipeline on first use only, so that
importing a light module (estimation.so3) never pays for Open3D or
KISS-ICP, and nothing here imports rclpy.
"""

import importlib
from typing import Callable, Dict, Tuple


def exports(package: str, table: Dict[str, str], namespace: dict
            ) -> Tuple[Callable, Callable]:
    """Return ``(__getattr__, __dir__)`` serving ``table`` from its modules."""
    def __getattr__(name):
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute "
                                 f"{name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__():
        return sorted(set(namespace) | set(table))

    return __getattr__, __dir__
