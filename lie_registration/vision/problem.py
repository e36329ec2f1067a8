"""
Multi-view problem data: cameras, points, observations; stereo tracks.

A problem is data apart from the solver (STYLE.md, after GTSAM and Ceres):
``BundleProblem`` holds cameras, points and observations, checked for
shape and index range; the readers (formats.py) fill it from files and the
solver (bundle.py) never parses a file.  ``StereoTracks`` holds rectified
stereo feature tracks over a sequence.

Camera conventions (per camera ``c``; ``R_c`` maps world to camera)::

    P = R_c X + t_c                        # the point in the camera frame
    "bal" (BAL and Bundler files, Snavely's model):
        p = -P[:2] / P[2]                  # the camera looks down -z
        x = f (1 + k1 |p|^2 + k2 |p|^4) p  # origin at the image centre,
                                           # x right, y UP (pixels)
    "pinhole" (the paper's K, Eq. (10.82); KITTI rectified images):
        p = P[:2] / P[2]                   # the camera looks down +z
        x = f (1 + k1 |p|^2 + k2 |p|^4) p + (u0, v0)
                                           # x right, y down (pixels)

The camera centre is ``-R_c^T t_c``.  Kanatani's Eq. (10.82) writes the
same camera as ``P = K R^T (I | -t)`` with R = R_c^T (camera to world) and
t the centre; bundle.py optimizes in that form.
"""

from dataclasses import dataclass, field, replace
from typing import Dict, Optional, Tuple

import numpy as np

from lie_registration.errors import LieRegistrationError

CAMERA_MODELS = ("bal", "pinhole")


class FormatError(LieRegistrationError, ValueError):
    """A problem file or problem array is malformed; the message says where."""


def _array(name: str, value, shape: Tuple, dtype=np.float64) -> np.ndarray:
    """Return value as an array of the given shape (-1 = any length)."""
    arr = np.array(value, dtype=dtype)
    ok = arr.ndim == len(shape) and all(
        want in (-1, got) for want, got in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("N" if s == -1 else str(s) for s in shape)
        raise FormatError(f"{name} must have shape {want.rstrip(', ')}), "
                          f"got {arr.shape}")
    return arr


@dataclass
class BundleProblem:
    """
    Cameras, points and their image observations (conventions above).

    ``rotations`` (C, 3, 3) and ``translations`` (C, 3) map world to
    camera; ``focal``, ``k1``, ``k2`` (C,) and ``principal_point`` (C, 2)
    are the intrinsics (zero distortion and principal point where a model
    has none); ``points`` (P, 3) are world points; observation m says that
    camera ``camera_index[m]`` sees point ``point_index[m]`` at
    ``observations[m]`` (pixels, (M, 2)).  ``camera_model`` is "bal" or
    "pinhole".  ``offsets`` (M, 3), optional: observation m is made by a
    camera rigidly attached to camera ``camera_index[m]``, ``P = R X + t +
    offsets[m]`` (a stereo rig's right camera: ``(-baseline, 0, 0)``).
    Arrays are copied to float64 / int64 and checked for shape and index
    range (not for geometry: bundle.py does that).
    """

    rotations: np.ndarray
    translations: np.ndarray
    focal: np.ndarray
    points: np.ndarray
    camera_index: np.ndarray
    point_index: np.ndarray
    observations: np.ndarray
    k1: Optional[np.ndarray] = None
    k2: Optional[np.ndarray] = None
    principal_point: Optional[np.ndarray] = None
    camera_model: str = "bal"
    name: str = ""
    attributes: Dict[str, np.ndarray] = field(default_factory=dict)
    offsets: Optional[np.ndarray] = None

    def __post_init__(self):
        """Check shapes, index ranges and the camera model; store copies."""
        if self.camera_model not in CAMERA_MODELS:
            raise FormatError(f"camera_model must be one of {CAMERA_MODELS}, "
                              f"got {self.camera_model!r}")
        self.rotations = _array("rotations", self.rotations, (-1, 3, 3))
        c = len(self.rotations)
        self.translations = _array("translations", self.translations, (c, 3))
        self.focal = _array("focal", np.broadcast_to(self.focal, (c,)), (c,))
        for name in ("k1", "k2"):
            value = getattr(self, name)
            value = 0.0 if value is None else value
            setattr(self, name, _array(name, np.broadcast_to(value, (c,)),
                                       (c,)))
        pp = 0.0 if self.principal_point is None else self.principal_point
        self.principal_point = _array(
            "principal_point", np.broadcast_to(pp, (c, 2)), (c, 2))
        self.points = _array("points", self.points, (-1, 3))
        self.observations = _array("observations", self.observations,
                                   (-1, 2))
        m = len(self.observations)
        for name, count in (("camera_index", c),
                            ("point_index", len(self.points))):
            idx = _array(name, getattr(self, name), (m,), dtype=np.float64)
            if not np.all(np.isfinite(idx)) or np.any(idx != np.round(idx)):
                raise FormatError(f"{name} must hold integers")
            idx = idx.astype(np.int64)
            bad = (idx < 0) | (idx >= count)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise FormatError(f"{name}[{i}] = {idx[i]} is out of range "
                                  f"[0, {count})")
            setattr(self, name, idx)
        self.attributes = dict(self.attributes)
        if self.offsets is not None:
            self.offsets = _array("offsets", self.offsets, (m, 3))

    @property
    def n_cameras(self) -> int:
        """Return the number of cameras C."""
        return len(self.rotations)

    @property
    def n_points(self) -> int:
        """Return the number of points P."""
        return len(self.points)

    @property
    def n_observations(self) -> int:
        """Return the number of observations M."""
        return len(self.observations)

    def camera_centers(self) -> np.ndarray:
        """Return the camera centres ``-R_c^T t_c`` in the world, (C, 3)."""
        return -np.einsum("cji,cj->ci", self.rotations, self.translations)

    def in_camera(self) -> np.ndarray:
        """Return each observed point in its camera's frame, (M, 3)."""
        r = self.rotations[self.camera_index]
        x = self.points[self.point_index]
        cam = np.einsum("mij,mj->mi", r, x) + \
            self.translations[self.camera_index]
        return cam if self.offsets is None else cam + self.offsets

    def predicted(self) -> np.ndarray:
        """Return the projections of the observed points, pixels (M, 2)."""
        cam = self.in_camera()
        sign = -1.0 if self.camera_model == "bal" else 1.0
        p = sign * cam[:, :2] / cam[:, 2:3]
        c = self.camera_index
        r2 = np.sum(p * p, axis=1)
        radial = 1.0 + self.k1[c] * r2 + self.k2[c] * r2 * r2
        return (self.focal[c] * radial)[:, None] * p + \
            self.principal_point[c]

    def residuals(self) -> np.ndarray:
        """Return predicted minus observed pixels, (M, 2)."""
        return self.predicted() - self.observations

    def rms_reprojection_error(self) -> float:
        """
        Return the RMS of the image residuals over all observations (px).

        Defined as ``sqrt(sum |x_pred - x_obs|^2 / M)``: per observation
        (both coordinates together), as GTSAM and Ceres users report it.
        """
        res = self.residuals()
        return float(np.sqrt(np.sum(res * res) / max(len(res), 1)))

    def matches(self, camera_a: int, camera_b: int
                ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Return the points seen by two cameras and where each sees them.

        Returns ``(xy_a (K, 2), xy_b (K, 2), point ids (K,))`` in the
        file's pixel convention, sorted by point id (the input of a
        two-view method such as a fundamental matrix).
        """
        for name, cam in (("camera_a", camera_a), ("camera_b", camera_b)):
            if not 0 <= int(cam) < self.n_cameras:
                raise FormatError(f"{name} = {cam} is out of range "
                                  f"[0, {self.n_cameras})")
        sel_a = np.flatnonzero(self.camera_index == int(camera_a))
        sel_b = np.flatnonzero(self.camera_index == int(camera_b))
        common, ia, ib = np.intersect1d(self.point_index[sel_a],
                                        self.point_index[sel_b],
                                        return_indices=True)
        return (self.observations[sel_a[ia]], self.observations[sel_b[ib]],
                common)

    def with_parameters(self, rotations=None, translations=None, focal=None,
                        k1=None, k2=None, principal_point=None,
                        points=None) -> "BundleProblem":
        """Return a copy with some cameras' or points' values replaced."""
        new = {k: v for k, v in dict(
            rotations=rotations, translations=translations, focal=focal,
            k1=k1, k2=k2, principal_point=principal_point,
            points=points).items() if v is not None}
        return replace(self, **new)


@dataclass
class StereoTracks:
    """
    Rectified stereo feature tracks over a sequence (gtsam's VO_* files).

    Calibration: ``fx, fy, skew, cx, cy`` (pixels) and ``baseline`` (m) of
    the rectified pair.  ``poses`` (F, 4, 4) are camera-to-world poses of
    the left camera for frame ids ``pose_frames`` (F,) (x right, y down,
    z forward; KITTI's camera frame).  Measurement m: frame
    ``frame[m]``, landmark ``landmark[m]``, left and right columns ``u_left,
    u_right`` and the common row ``v`` (pixels), and the file's own
    triangulation ``xyz`` (M, 3) in that frame's left-camera coordinates.
    """

    fx: float
    fy: float
    skew: float
    cx: float
    cy: float
    baseline: float
    pose_frames: np.ndarray
    poses: np.ndarray
    frame: np.ndarray
    landmark: np.ndarray
    u_left: np.ndarray
    u_right: np.ndarray
    v: np.ndarray
    xyz: np.ndarray
    name: str = ""

    def pose(self, frame_id: int) -> np.ndarray:
        """Return the 4x4 camera-to-world pose of one frame."""
        hit = np.flatnonzero(self.pose_frames == int(frame_id))
        if not len(hit):
            raise FormatError(f"frame {frame_id} has no pose")
        return self.poses[hit[0]]

    def frame_ids(self) -> np.ndarray:
        """Return the frames that have measurements, sorted."""
        return np.unique(self.frame)

    def in_frame(self, frame_id: int) -> np.ndarray:
        """Return the indices of one frame's measurements, by landmark."""
        sel = np.flatnonzero(self.frame == int(frame_id))
        return sel[np.argsort(self.landmark[sel], kind="stable")]
