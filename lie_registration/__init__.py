"""
Maximum-likelihood similarity registration of point clouds with covariances.

The public API (names are a contract, see DESIGN.md), imported lazily so
that ``import lie_registration.estimation.so3`` stays light and nothing
here imports rclpy::

    from lie_registration import (estimate_similarity, closed_form_similarity,
                                  robust_similarity, SimilarityEstimate,
                                  Cloud, register, RegistrationConfig,
                                  RegistrationResult)

The package's rooms, imports pointing down only (test/test_layout.py):
apps -> ros -> rosmsg -> registration, vision -> clouds -> estimation.
"""

from lie_registration._lazy import exports

__version__ = "0.1.0"

_E = "lie_registration.estimation."
_PUBLIC = {
    "estimate_similarity": _E + "similarity",
    "closed_form_similarity": _E + "closed_form",
    "robust_similarity": _E + "robust",
    "SimilarityEstimate": _E + "estimate",
    "EstimationInputError": _E + "checks",
    "kcr_bound": _E + "kcr",
    "Cloud": "lie_registration.clouds.cloud",
    "register": "lie_registration.registration.pipeline",
    "RegistrationResult": "lie_registration.registration.pipeline",
    "RegistrationError": "lie_registration.registration.pipeline",
    "RegistrationConfig": "lie_registration.registration.config",
}

__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = exports(__name__, _PUBLIC, globals())
