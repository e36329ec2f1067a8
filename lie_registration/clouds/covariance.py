"""
Covariance models: per-point 3x3 covariances for clouds that have none.

Every model maps points (N, 3) in metres to covariances (N, 3, 3) in m^2
(GICP's dimensionless form excepted), vectorized over the points:

* ``isotropic``: ``sigma^2 I``.
* ``range_bearing``: LiDAR / ToF / sonar, a range error along the ray and an
  angular error across it.
* ``stereo``: two calibrated cameras, the first-order covariance of the
  optimally triangulated point, N&K Appendix A, Eqs. (36)-(45).
* ``rectified_stereo``: a rectified pair (baseline, focal length, disparity).
* ``surface``: the spread of the k nearest neighbours (the local shape), or
  GICP's normalized plane-like form.

``model_from_config`` builds one of these from a dict such as
``{"model": "range_bearing", "sigma_range": 0.02}`` (the names are the
function and parameter names below); ``apply_model`` fills the covariances
of a Cloud that has none.  ``regularize`` and ``validate`` clean and check
covariances from any source.  Units: SI (m, rad); pixel noise in pixels.
Checks are in covariance_checks.py, the two-camera model in stereo.py;
see estimation/similarity.py for the estimator's conventions.
"""

import inspect
from typing import Callable, Dict, Mapping, Optional, Union

import numpy as np

from lie_registration.clouds.covariance_checks import (CHECKS, CovarianceError,
                                                       eigen_clamp,
                                                       first_index, flag_arg,
                                                       neighbours_arg,
                                                       points_arg,
                                                       positive_arg, ratio_arg,
                                                       sigma_arg, validate,
                                                       vector3_arg)
from lie_registration.clouds.covariance_checks import EYE
from lie_registration.clouds import kernels, shape_kernels
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.estimation.sym3 import smallest_eigenvector
from lie_registration.clouds.stereo import fundamental_from_cameras, stereo


def isotropic(points, sigma) -> np.ndarray:
    """Return ``sigma^2 I`` for every point (sigma in metres, >= 0)."""
    pts = points_arg(points)
    sigma = sigma_arg("sigma", sigma)
    return np.broadcast_to(sigma ** 2 * EYE, (len(pts), 3, 3)).copy()


def range_bearing(points, origin=(0.0, 0.0, 0.0), sigma_range: float = 0.02,
                  sigma_angle: float = 0.002) -> np.ndarray:
    """
    Return the covariance of a range-and-bearing measurement (LiDAR, ToF).

    With ``u`` the unit ray from ``origin`` (the sensor, in the points'
    frame) to the point and ``rho`` the range::

        V = sigma_range^2 u u^T + (rho sigma_angle)^2 (I - u u^T)

    ``sigma_range`` (m) is the range error along the ray; ``sigma_angle``
    (rad) is the angular error in each of two perpendicular directions
    across the ray, so the lateral error grows with distance.  A point at
    the origin (rho = 0 in floating point) has no direction; it gets the
    isotropic ``sigma_range^2 I`` (the lateral part vanishes there).
    """
    pts = points_arg(points)
    origin = vector3_arg("origin", origin)
    sigma_range = sigma_arg("sigma_range", sigma_range)
    sigma_angle = sigma_arg("sigma_angle", sigma_angle)
    if kernels.enabled():
        return kernels.range_bearing(pts, origin, sigma_range, sigma_angle)
    return range_bearing_numpy(pts, origin, sigma_range, sigma_angle)


def range_bearing_numpy(pts, origin, sigma_range, sigma_angle):
    """Numpy twin of kernels.range_bearing (checked arguments)."""
    ray = pts - origin
    rho = np.linalg.norm(ray, axis=1)
    at_origin = rho == 0.0
    u = ray / np.where(at_origin, 1.0, rho)[:, None]
    uut = u[:, :, None] * u[:, None, :]
    lateral = (rho * sigma_angle) ** 2
    cov = (sigma_range ** 2 * uut
           + lateral[:, None, None] * (EYE - uut))
    cov[at_origin] = sigma_range ** 2 * EYE
    return cov


def rectified_stereo(points, baseline, focal_px, sigma_disparity: float = 0.5,
                     sigma_px: float = 0.5) -> np.ndarray:
    """
    Return the first-order covariance of a point from a rectified stereo pair.

    Points are in the left camera frame (x right, y down, z forward, m);
    ``baseline`` in m, ``focal_px`` in pixels.  The point comes from the
    left-image position (x, y) (pixels from the principal point) and the
    disparity d as ``Z = f b / d``, ``X = x Z / f``, ``Y = y Z / f``; x, y
    have independent noise ``sigma_px`` and d independent noise
    ``sigma_disparity`` (pixels).  Returns ``J diag(sigma_px^2, sigma_px^2,
    sigma_disparity^2) J^T`` with J the Jacobian of (X, Y, Z) with respect
    to (x, y, d).  A point with Z <= 0 raises CovarianceError.

    First order: valid while ``sigma_disparity`` is small against the
    disparity ``f b / Z`` (say below 5 %); beyond that Z = f b / d is
    skewed and heavy-tailed and the real spread is larger than this.
    """
    pts = points_arg(points)
    b = positive_arg("baseline", baseline)
    f = positive_arg("focal_px", focal_px)
    sd = sigma_arg("sigma_disparity", sigma_disparity)
    sp = sigma_arg("sigma_px", sigma_px)
    x, y, z = pts.T
    behind = ~(z > 0)
    if behind.any():
        i = first_index(behind)
        raise CovarianceError(f"points[{i}] = {pts[i].tolist()} is not in "
                              f"front of the camera (Z must be > 0)")
    # With d = f b / Z: dX/dx = dY/dy = b / d = Z / f,
    # dX/dd = -x b / d^2 = -X Z / (f b), likewise Y, dZ/dd = -Z^2 / (f b).
    # J diag(p, p, q) J^T written out, without a batched 3x3 product:
    # the lateral part a^2 p on xx and yy, plus q c^2 (X, Y, Z)(X, Y, Z)^T.
    lateral = (z / f) ** 2 * sp ** 2
    k = (z / (f * b)) ** 2 * sd ** 2
    out = np.empty((len(pts), 3, 3))
    for i, u in enumerate((x, y, z)):
        for j in range(i, 3):
            out[:, i, j] = out[:, j, i] = k * u * (x, y, z)[j]
    out[:, 0, 0] += lateral
    out[:, 1, 1] += lateral
    return out


def surface(points, k: int = 20, min_eigenvalue_ratio: float = 1e-3,
            gicp: bool = False) -> np.ndarray:
    """
    Return the local-shape covariance of each point's k nearest neighbours.

    The neighbourhoods (the point itself and its k - 1 nearest others; all
    points when N < k) come from a KD-tree (clouds/neighbours.py), their
    covariances (divided by the count) from clouds/kernels.py.
    Eigenvalues are clamped below at ``min_eigenvalue_ratio`` times the
    largest, so no matrix is singular (a plane's normal keeps a small
    variance).

    ``gicp=False``: metric (m^2), the neighbourhood's own spread; the
    pipeline uses it for the along-surface error of nearest-neighbour
    pairs.  ``gicp=True``: GICP's normalized form (Segal et al. 2009, as in
    small_gicp), the eigenvalues replaced by ``(epsilon, 1, 1)`` with
    ``epsilon = min_eigenvalue_ratio``: a plane with unit in-plane spread
    (dimensionless, a "normalized" covariance).

    A neighbourhood without spread (k duplicate points) gets an isotropic
    covariance: the median largest eigenvalue of the other points times I
    (metric) or I (gicp).  Fewer than 3 points raise CovarianceError.
    """
    pts = points_arg(points)
    k = neighbours_arg("k", k)
    ratio = ratio_arg("min_eigenvalue_ratio", min_eigenvalue_ratio)
    gicp = flag_arg("gicp", gicp)
    if len(pts) == 0:
        return np.zeros((0, 3, 3))
    if len(pts) < 3:
        raise CovarianceError(f"the surface model needs at least 3 points, "
                              f"got {len(pts)}")
    return local_shape(pts, k, ratio, gicp)


def local_shape(pts: np.ndarray, k: int, ratio: float, gicp: bool,
                index: Optional[NeighbourIndex] = None,
                scale: float = 1.0) -> np.ndarray:
    """
    ``surface`` on checked arguments (float64 (N, 3) points, N >= 3).

    ``index``: a NeighbourIndex over exactly these points, to reuse a tree
    that the caller has built anyway (the pipeline's target tree).
    ``scale`` multiplies the result (the pipeline's pair spread^2).
    """
    if index is None:
        index = NeighbourIndex(pts)
    nbr, _ = index.knn(pts, min(k, len(pts)))
    if gicp:
        # Eigenvalues (eps, 1, 1): only the normal (smallest eigenvector)
        # matters, I - (1 - eps) n n^T, so no full eigen-decomposition.
        if kernels.enabled():
            normal, spread = shape_kernels.neighbourhood_normals(pts, nbr)
        else:
            normal, spread = smallest_eigenvector(
                neighbourhood_covariances_numpy(pts, nbr))
        if not np.any(spread > 0):
            raise CovarianceError("the surface model needs points that are "
                                  "not all identical")
        flat = spread <= 1e-12 * np.median(spread[spread > 0])
        if kernels.enabled():
            return shape_kernels.plane_covariances(normal, flat, ratio, scale)
        return plane_covariances_numpy(normal, flat, ratio, scale)
    if kernels.enabled():
        covs = shape_kernels.neighbourhood_covariances(pts, nbr)
    else:
        covs = neighbourhood_covariances_numpy(pts, nbr)
    values, vectors = np.linalg.eigh(covs)          # ascending
    largest = values[:, 2]
    positive = largest[largest > 0]
    if positive.size == 0:
        raise CovarianceError("the surface model needs points that are not "
                              "all identical")
    typical = float(np.median(positive))
    flat = largest <= 1e-12 * typical
    out = eigen_clamp(values, vectors, ratio * largest)
    out[flat] = typical * EYE
    return out * scale if scale != 1.0 else out


def plane_covariances_numpy(normal: np.ndarray, flat: np.ndarray,
                            ratio: float, scale: float) -> np.ndarray:
    """
    Numpy twin of shape_kernels.plane_covariances: GICP's plane form.

    ``scale (I - (1 - ratio) n n^T)`` per unit normal n, ``scale I`` where
    ``flat`` (a neighbourhood without spread).
    """
    out = EYE - (1.0 - ratio) * normal[:, :, None] * normal[:, None, :]
    out[flat] = EYE
    return out * scale


def neighbourhood_covariances_numpy(points: np.ndarray,
                                    neighbours: np.ndarray) -> np.ndarray:
    """Numpy twin of shape_kernels.neighbourhood_covariances (two-pass, / k)."""
    group = points[neighbours]                       # (N, k, 3)
    d = group - group.mean(axis=1, keepdims=True)
    return np.einsum("nki,nkj->nij", d, d) / neighbours.shape[1]


MODELS: Dict[str, Callable] = {
    "isotropic": isotropic,
    "range_bearing": range_bearing,
    "stereo": stereo,
    "rectified_stereo": rectified_stereo,
    "surface": surface,
}


class CovarianceModel:
    """
    A covariance model with its parameters bound: ``model(points)``.

    ``name`` and ``params`` are the checked spec (parameter values as
    given, after conversion); ``covariance_kind`` is ``"normalized"`` for
    GICP's form and ``"absolute"`` (m^2) otherwise.
    """

    def __init__(self, name: str, params: Mapping):
        """Bind ``params`` (already checked) to the model ``name``."""
        self.name = name
        self.params = dict(params)
        self.covariance_kind = ("normalized" if name == "surface"
                                and self.params.get("gicp", False)
                                else "absolute")

    def __call__(self, points) -> np.ndarray:
        """Return the (N, 3, 3) covariances of ``points``."""
        return MODELS[self.name](points, **self.params)

    def __repr__(self) -> str:
        """Show the spec."""
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"CovarianceModel({self.name!r}, {args})"


def model_from_config(spec: Mapping) -> CovarianceModel:
    """
    Build a covariance model ``f(points) -> (N, 3, 3)`` from a dict.

    ``spec["model"]`` is one of ``isotropic``, ``range_bearing``,
    ``stereo``, ``rectified_stereo``, ``surface``; the other keys are that
    function's parameters by name (e.g. ``{"model": "range_bearing",
    "origin": [0, 0, 0], "sigma_range": 0.02, "sigma_angle": 0.002}``).
    Parameters with defaults may be left out.  An unknown model or
    parameter, a missing one or an invalid value raises CovarianceError
    naming it, here rather than at the first cloud.
    """
    if not isinstance(spec, Mapping):
        raise CovarianceError(f"a covariance model spec must be a dict, got "
                              f"{type(spec).__name__}")
    if "model" not in spec:
        raise CovarianceError(f"covariance model spec has no 'model' (one of "
                              f"{', '.join(MODELS)})")
    name = spec["model"]
    if not isinstance(name, str) or name not in MODELS:
        raise CovarianceError(f"unknown covariance model {name!r} (expected "
                              f"one of {', '.join(MODELS)})")
    signature = inspect.signature(MODELS[name])
    names = [p for p in signature.parameters if p != "points"]
    params = {key: value for key, value in spec.items() if key != "model"}
    unknown = [key for key in params if key not in names]
    if unknown:
        raise CovarianceError(
            f"covariance model {name!r}: unknown parameter "
            f"{', '.join(map(repr, unknown))} (expected {', '.join(names)})")
    missing = [p for p in names if p not in params
               and signature.parameters[p].default is inspect.Parameter.empty]
    if missing:
        raise CovarianceError(f"covariance model {name!r}: missing parameter "
                              f"{', '.join(map(repr, missing))}")
    checked = {}
    for key, value in params.items():
        try:
            checked[key] = CHECKS[key](key, value)
        except CovarianceError as err:
            raise CovarianceError(f"covariance model {name!r}: {err}") from None
    if name == "stereo":
        try:
            fundamental_from_cameras(checked["camera_left"], checked["camera_right"])
        except CovarianceError as err:
            raise CovarianceError(f"covariance model {name!r}: {err}") from None
    return CovarianceModel(name, checked)


def apply_model(cloud, spec_or_callable: Union[Mapping, Callable],
                kind: Optional[str] = None):
    """
    Fill a cloud's missing covariances from a covariance model.

    Return ``cloud`` unchanged when it has covariances, else
    ``cloud.with_covariances(model(cloud.points), kind)``.  The model is a
    spec for ``model_from_config`` or a callable ``f(points) -> (N, 3,
    3)``.  ``kind`` (``"absolute"`` or ``"normalized"``) defaults to the
    model's ``covariance_kind`` when it has one, else the cloud's own.
    """
    if cloud.covariances is not None:
        return cloud
    if isinstance(spec_or_callable, Mapping):
        model = model_from_config(spec_or_callable)
    elif callable(spec_or_callable):
        model = spec_or_callable
    else:
        raise CovarianceError(f"a covariance model must be a spec dict or a "
                              f"callable, got {type(spec_or_callable).__name__}")
    covs = validate(model(cloud.points), "model covariances", n=len(cloud))
    if kind is None:
        kind = getattr(model, "covariance_kind", None) or \
            cloud.covariance_kind
    if kind not in ("absolute", "normalized"):
        raise CovarianceError(f"kind must be 'absolute' or 'normalized', got "
                              f"{kind!r}")
    # Checked above: build the cloud without a second validation pass.
    return type(cloud).trusted(
        cloud.points, 0.5 * (covs + covs.transpose(0, 2, 1)),
        frame_id=cloud.frame_id, stamp=cloud.stamp, covariance_kind=kind,
        attributes=cloud.attributes)
