"""
Multi-view problem data and its readers: BAL, Bundler, KITTI stereo tracks.

A problem is data apart from the solver (STYLE.md, after GTSAM and Ceres):
``BundleProblem`` holds cameras, points and observations; the readers fill
it from files and the solver (bundle.py) never parses a file.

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

Readers use numpy's text loading (no hand-written tokenizer) and raise
``FormatError`` naming the file and line of a malformed entry.  The
data sets ship in the gtsam wheel (``gtsam_data_path``).
"""

import os
import re
import warnings
from dataclasses import dataclass, field, replace
from typing import Dict, Optional, Tuple

import numpy as np

from lie_registration.errors import LieRegistrationError
from lie_registration.estimation import so3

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


_ROW = re.compile(r"at row (\d+)")


def _loadtxt(path: str, lines: np.ndarray, numbers: np.ndarray, what: str,
             columns: Optional[int] = None) -> np.ndarray:
    """Parse text lines with np.loadtxt; errors name the file's line."""
    try:
        values = np.loadtxt(lines, ndmin=2, dtype=np.float64)
    except ValueError as err:
        match = _ROW.search(str(err))
        row = int(match.group(1)) if match else 0
        if "columns changed" in str(err):       # numpy counts these from 1
            row -= 1
        line = int(numbers[min(max(row, 0), len(numbers) - 1)]) \
            if len(numbers) else 0
        raise FormatError(f"{path}: line {line}: malformed {what} "
                          f"({err})") from None
    if columns is not None and values.shape[1] != columns and len(values):
        raise FormatError(f"{path}: line {int(numbers[0])}: {what} must have "
                          f"{columns} numbers per line, got "
                          f"{values.shape[1]}")
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        raise FormatError(f"{path}: line {int(numbers[np.argmax(bad)])}: "
                          f"non-finite value in {what}")
    return values


def _numbers(path, lines, numbers, what: str) -> np.ndarray:
    """Parse lines of any length into one flat array of numbers."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            flat = np.fromstring(" ".join(lines), sep=" ")
        except (ValueError, DeprecationWarning):
            flat = None
    if flat is None or not np.all(np.isfinite(flat)):
        for line, number in zip(lines, numbers):     # the error path only
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                try:
                    ok = np.isfinite(np.fromstring(line, sep=" ")).all()
                except (ValueError, DeprecationWarning):
                    ok = False
            if not ok:
                raise FormatError(f"{path}: line {number}: malformed {what} "
                                  f"(not all finite numbers): {line!r}")
    return flat


def _content(path) -> Tuple[str, np.ndarray, np.ndarray]:
    """Return the file's non-blank, non-comment lines and their numbers."""
    path = os.fspath(path)
    try:
        with open(path, "r", encoding="ascii", errors="replace") as fh:
            text = fh.read()
    except OSError as err:
        raise FormatError(f"{path}: cannot read ({err.strerror})") from None
    lines = np.array(text.splitlines() or [""], dtype=str)
    stripped = np.char.strip(lines)
    keep = (stripped != "") & ~np.char.startswith(stripped, "#")
    return path, lines[keep], np.flatnonzero(keep) + 1


def _counts(path, lines, numbers, what: str, n: int) -> np.ndarray:
    """Parse a header line of n non-negative integers."""
    if not len(lines):
        raise FormatError(f"{path}: empty file (no {what} header)")
    head = _loadtxt(path, lines[:1], numbers[:1], f"{what} header", n)[0]
    if np.any(head < 0) or np.any(head != np.round(head)):
        raise FormatError(f"{path}: line {numbers[0]}: {what} header must "
                          f"be {n} non-negative integers, got "
                          f"{lines[0]!r}")
    return head.astype(np.int64)


def _section(path, lines, numbers, start: int, count: int, what: str):
    """Return lines[start:start+count] and numbers; error if file ends."""
    if start + count > len(lines):
        where = numbers[-1] if len(numbers) else 0
        raise FormatError(f"{path}: line {where}: file ends inside the {what} "
                          f"({count} lines expected from line "
                          f"{numbers[min(start, len(numbers) - 1)]})")
    return lines[start:start + count], numbers[start:start + count]


def read_bal(path) -> BundleProblem:
    """
    Read a Bundle Adjustment in the Large (BAL) problem file.

    Layout: ``C P M``; M lines ``camera point x y``; 9 C camera values
    (Rodrigues rotation vector, translation, f, k1, k2); 3 P point
    coordinates.  Camera model "bal" (module docstring).
    """
    path, lines, numbers = _content(path)
    c, p, m = _counts(path, lines, numbers, "BAL 'cameras points "
                      "observations'", 3)
    obs_l, obs_n = _section(path, lines, numbers, 1, m, "observations")
    obs = _loadtxt(path, obs_l, obs_n, "observation 'camera point x y'", 4)
    rest_l, rest_n = lines[1 + m:], numbers[1 + m:]
    vals = _loadtxt(path, rest_l, rest_n, "camera/point values")
    flat = vals.ravel()     # one value per line in the published files
    if len(flat) != 9 * c + 3 * p:
        raise FormatError(f"{path}: expected {9 * c} camera and {3 * p} "
                          f"point values after the observations, got "
                          f"{len(flat)}")
    cams = flat[:9 * c].reshape(c, 9)
    _check_index_columns(path, obs, obs_n, c, p)
    return BundleProblem(
        rotations=so3.exp(cams[:, 0:3]), translations=cams[:, 3:6],
        focal=cams[:, 6], k1=cams[:, 7], k2=cams[:, 8],
        points=flat[9 * c:].reshape(p, 3),
        camera_index=obs[:, 0], point_index=obs[:, 1],
        observations=obs[:, 2:4], camera_model="bal",
        name=os.path.basename(path))


def write_bal(problem: BundleProblem, path) -> None:
    """
    Write a "bal" problem as a BAL file (read_bal's inverse, 17 digits).

    Principal points must be zero (the format has none).
    """
    if problem.camera_model != "bal" or np.any(problem.principal_point):
        raise FormatError("write_bal needs camera_model 'bal' and zero "
                          "principal points")
    cams = np.column_stack([so3.log(problem.rotations), problem.translations,
                            problem.focal, problem.k1, problem.k2])
    with open(os.fspath(path), "w", encoding="ascii") as fh:
        fh.write(f"{problem.n_cameras} {problem.n_points} "
                 f"{problem.n_observations}\n")
        rows = np.column_stack([problem.camera_index, problem.point_index,
                                problem.observations])
        np.savetxt(fh, rows, fmt=["%d", "%d", "%.17g", "%.17g"])
        np.savetxt(fh, np.concatenate([cams.ravel(),
                                       problem.points.ravel()]),
                   fmt="%.17g")


def _check_index_columns(path, table, numbers, n_cameras, n_points,
                         columns=(0, 1)) -> None:
    """Raise FormatError naming the line of an out-of-range index."""
    for col, count, name in ((columns[0], n_cameras, "camera"),
                             (columns[1], n_points, "point")):
        idx = table[:, col]
        bad = (idx < 0) | (idx >= count) | (idx != np.round(idx))
        if bad.any():
            i = int(np.argmax(bad))
            raise FormatError(f"{path}: line {numbers[i]}: {name} index "
                              f"{idx[i]:g} is not in [0, {count})")


def read_bundler(path) -> BundleProblem:
    """
    Read a Bundler v0.3 ``bundle.out`` file.

    Layout: ``C P``; per camera ``f k1 k2``, three rows of R, ``t``; per
    point its position, its colour and the view list ``n  camera key x y
    ...``.  Camera model "bal" (module docstring: Bundler's own).  Cameras
    Bundler did not reconstruct (all zero, f = 0) are kept as read and
    flagged in ``attributes["registered"]``; the point colours are in
    ``attributes["color"]`` and the keypoint ids in ``attributes["key"]``.
    """
    path, lines, numbers = _content(path)
    c, p = _counts(path, lines, numbers, "Bundler 'cameras points'", 2)
    cam_l, cam_n = _section(path, lines, numbers, 1, 5 * c, "cameras")
    cams = _loadtxt(path, cam_l, cam_n, "camera line", 3).reshape(c, 5, 3)
    pt_l, pt_n = _section(path, lines, numbers, 1 + 5 * c, 3 * p, "points")
    xyz_rgb = _loadtxt(path, np.concatenate([pt_l[0::3], pt_l[1::3]]),
                       np.concatenate([pt_n[0::3], pt_n[1::3]]),
                       "point position or colour", 3)
    views, view_n = pt_l[2::3], pt_n[2::3]
    flat = _numbers(path, views, view_n, "view list")
    tokens = np.array([len(s) for s in np.char.split(views)], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(tokens)[:-1]]).astype(np.int64)
    n_views = flat[starts] if p else np.zeros(0)
    bad = (n_views != np.round(n_views)) | (n_views < 0) | \
        (tokens != 1 + 4 * n_views)
    if bad.any():
        i = int(np.argmax(bad))
        raise FormatError(f"{path}: line {view_n[i]}: view list must be "
                          f"'n' and n 'camera key x y' groups, got "
                          f"{tokens[i]} numbers for n = {n_views[i]:g}")
    n_views = n_views.astype(np.int64)
    keep = np.ones(len(flat), dtype=bool)
    keep[starts] = False
    table = flat[keep].reshape(-1, 4)
    point_of = np.repeat(np.arange(p), n_views)
    _check_index_columns(path, np.column_stack([table[:, 0], point_of]),
                         np.repeat(view_n, n_views), c, p)
    return BundleProblem(
        rotations=cams[:, 1:4, :], translations=cams[:, 4, :],
        focal=cams[:, 0, 0], k1=cams[:, 0, 1], k2=cams[:, 0, 2],
        points=xyz_rgb[:p], camera_index=table[:, 0], point_index=point_of,
        observations=table[:, 2:4], camera_model="bal",
        name=os.path.basename(path),
        attributes={"registered": cams[:, 0, 0] != 0,
                    "color": xyz_rgb[p:].astype(np.uint8),
                    "key": table[:, 1].astype(np.int64)})


def read_stereo_tracks(calibration, poses, factors) -> StereoTracks:
    """
    Read rectified stereo tracks: gtsam's VO_calibration / poses / factors.

    ``calibration``: one line ``fx fy skew cx cy baseline``; ``poses``:
    lines ``frame`` + 16 numbers (row-major 4x4 camera-to-world);
    ``factors``: lines ``frame landmark uL uR v X Y Z`` (StereoTracks).
    """
    cpath, cl, cn = _content(calibration)
    cal = _loadtxt(cpath, cl, cn, "calibration 'fx fy skew cx cy baseline'",
                   6)
    if len(cal) != 1 or cal[0, 5] <= 0 or cal[0, 0] <= 0 or cal[0, 1] <= 0:
        raise FormatError(f"{cpath}: expected one line with fx, fy > 0 and "
                          f"baseline > 0")
    ppath, pl, pn = _content(poses)
    pose = _loadtxt(ppath, pl, pn, "pose 'frame' + 16 numbers", 17)
    fpath, fl, fn = _content(factors)
    fac = _loadtxt(fpath, fl, fn, "factor 'frame landmark uL uR v X Y Z'", 8)
    fx, fy, skew, cx, cy, b = cal[0]
    return StereoTracks(
        fx=fx, fy=fy, skew=skew, cx=cx, cy=cy, baseline=b,
        pose_frames=pose[:, 0].astype(np.int64),
        poses=pose[:, 1:].reshape(-1, 4, 4),
        frame=fac[:, 0].astype(np.int64), landmark=fac[:, 1].astype(np.int64),
        u_left=fac[:, 2], u_right=fac[:, 3], v=fac[:, 4], xyz=fac[:, 5:8],
        name=os.path.basename(fpath))


def gtsam_data_path(name: str = "") -> str:
    """
    Return the path of a file in the gtsam wheel's Data folder.

    Raises FileNotFoundError (with the reason) when gtsam is not installed
    or has no such file: tests skip on it, benchmarks report it.
    """
    try:
        import gtsam
    except ImportError as err:
        raise FileNotFoundError(f"gtsam is not installed ({err}); "
                                f"pip install gtsam") from None
    path = os.path.join(os.path.dirname(gtsam.__file__), "Data", name)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} does not exist")
    return path


def read_kitti_vo(sequence: str = "00") -> StereoTracks:
    """Read gtsam's KITTI stereo tracks (``VO_*<sequence>.txt``)."""
    return read_stereo_tracks(
        gtsam_data_path(f"VO_calibration{sequence}.txt"),
        gtsam_data_path(f"VO_camera_poses{sequence}.txt"),
        gtsam_data_path(f"VO_stereo_factors{sequence}.txt"))
