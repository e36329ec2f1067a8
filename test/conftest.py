"""
Shared test set-up.

DDS safety: whatever starts pytest, discovery stays on this machine and the
process has a ROS domain of its own (tools/ros_env.sh does the same for
make).  This runs before any test module can import rclpy.
"""

import os

import numpy as np
import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 1))
# Large clouds, UDP on loopback only, whatever profile the caller exported.
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tools",
    "fastdds_loopback.xml")

from lie_registration.estimation import so3  # noqa: E402


def random_rotation(rng: np.random.Generator, angle=None) -> np.ndarray:
    """Return a uniformly random rotation, or one of a given angle."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    if angle is None:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        angle = 2.0 * np.arccos(abs(q[0]))
    return so3.exp(angle * axis)


def random_covariances(rng: np.random.Generator, n: int, ratio=10.0,
                       scale=1.0) -> np.ndarray:
    """
    Return n random anisotropic, inhomogeneous SPD covariances.

    Each has a random orientation, axis lengths spread over ``ratio`` and
    an overall size that varies from point to point by up to 4x.
    """
    rot = so3.exp(rng.normal(size=(n, 3)) * 2.0)
    ev = np.exp(rng.uniform(0.0, np.log(ratio), size=(n, 3)))
    ev *= rng.uniform(0.25, 1.0, size=(n, 1)) * scale
    return np.einsum("nij,nj,nkj->nik", rot, ev, rot)


def sample_noise(rng: np.random.Generator, covs: np.ndarray) -> np.ndarray:
    """Draw one Gaussian sample per (3, 3) covariance."""
    chol = np.linalg.cholesky(covs)
    return np.einsum("nij,nj->ni", chol, rng.normal(size=covs.shape[:-1]))


def covariance_agreement(samples: np.ndarray, model: np.ndarray):
    """
    Return (relative Frobenius error, its sampling standard error).

    The error is that of the samples' covariance S against the model V; for
    n Gaussian samples ``E ||S - V||_F^2 = (||V||_F^2 + tr(V)^2) / n``, so a
    model that holds gives an error of a few standard errors at most.
    """
    norm = np.linalg.norm(model)
    err = np.linalg.norm(np.cov(samples.T) - model) / norm
    return err, np.sqrt((norm ** 2 + np.trace(model) ** 2) / len(samples)) / norm


def shared_data(*parts: str) -> str:
    """
    Return a path in ../shared/data, or skip the test saying why.

    A clone without ../shared beside it runs everything else.
    """
    from lie_registration.apps.datasets import shared_data_dir

    try:
        return os.path.join(shared_data_dir(), *parts)
    except FileNotFoundError as err:
        pytest.skip(f"needs ../shared/data: {err}")


def one_line_error(capsys, *words) -> str:
    """Return stderr, checking it is one line holding every word."""
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for word in words:
        assert word in err, err
    return err


@pytest.fixture
def rng():
    """Return a deterministic random generator."""
    return np.random.default_rng(20261213)
