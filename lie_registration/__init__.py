"""
Maximum-likelihood similarity registration of point clouds with covariances.

The public API (names are a contract, see DESIGN.md) is imported lazily so
that ``import lie_registration.so3`` stays light and nothing here imports
rclpy:

    from lie_registration import (estimate_similarity,
                                  closed_form_similarity, SimilarityEstimate,
                                  Cloud, register, RegistrationConfig,
                                  RegistrationResult)
"""

import importlib

__version__ = "0.1.0"

_PUBLIC = {
    "estimate_similarity": "lie_registration.similarity",
    "closed_form_similarity": "lie_registration.similarity",
    "SimilarityEstimate": "lie_registration.similarity",
    "EstimationInputError": "lie_registration.similarity",
    "kcr_bound": "lie_registration.similarity",
    "Cloud": "lie_registration.cloud",
    "register": "lie_registration.pipeline",
    "RegistrationResult": "lie_registration.pipeline",
    "RegistrationError": "lie_registration.pipeline",
    "RegistrationConfig": "lie_registration.config",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name):
    """Import a public name from its module on first use (PEP 562)."""
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'lie_registration' has no attribute "
                             f"{name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    """List the public API with the module's own names."""
    return sorted(set(globals()) | set(_PUBLIC))
