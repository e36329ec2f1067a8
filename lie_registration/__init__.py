"""
Maximum-likelihood similarity registration of point clouds with covariances.

The public API (names are a contract, docs/architecture.md), imported lazily so
that ``import lie_registration.estimation.so3`` stays light and nothing
here imports rclpy::

    from lie_registration import (estimate_similarity, closed_form_similarity,
                                  robust_similarity, SimilarityEstimate,
                                  Cloud, register, RegistrationConfig,
                                  RegistrationResult, Odometry)

The package's rooms, imports pointing down only (test/project/test_layout.py):
apps -> ros -> rosmsg -> registration, vision -> clouds -> estimation.
"""

from typing import TYPE_CHECKING

from lie_registration._lazy import exports
from lie_registration.errors import LieRegistrationError

__version__ = "0.1.0"

if TYPE_CHECKING:    # what editors and type checkers resolve (py.typed)
    from lie_registration.clouds.cloud import Cloud
    from lie_registration.estimation.checks import EstimationInputError
    from lie_registration.estimation.closed_form import \
        closed_form_similarity
    from lie_registration.estimation.estimate import SimilarityEstimate
    from lie_registration.estimation.kcr import kcr_bound
    from lie_registration.estimation.robust import robust_similarity
    from lie_registration.estimation.similarity import estimate_similarity
    from lie_registration.registration.config import RegistrationConfig
    from lie_registration.registration.odometry import (Odometry,
                                                        OdometryStep)
    from lie_registration.registration.pipeline import (RegistrationError,
                                                        RegistrationResult,
                                                        register)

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
    "Odometry": "lie_registration.registration.odometry",
    "OdometryStep": "lie_registration.registration.odometry",
}

__all__ = [
    "Cloud",
    "EstimationInputError",
    "LieRegistrationError",
    "Odometry",
    "OdometryStep",
    "RegistrationConfig",
    "RegistrationError",
    "RegistrationResult",
    "SimilarityEstimate",
    "closed_form_similarity",
    "estimate_similarity",
    "kcr_bound",
    "register",
    "robust_similarity",
]
__getattr__, __dir__ = exports(__name__, _PUBLIC, globals())
