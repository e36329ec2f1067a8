"""
Readers of multi-view problems: BAL, Bundler, KITTI stereo tracks.

They fill the data of vision/problem.py (``BundleProblem``,
``StereoTracks``; its docstring has the camera conventions) from files;
the solver (bundle.py) never parses a file.  Readers use numpy's text
loading (no hand-written tokenizer), check a section's length against the
count its header announces before they parse it, and raise
``FormatError`` naming the file and line of a malformed entry.  The data
sets ship in the gtsam wheel (``gtsam_data_path``).
"""

import os
import re
import warnings
from typing import Optional, Tuple

import numpy as np

from lie_registration.estimation import so3
from lie_registration.vision.problem import (BundleProblem, FormatError,
                                             StereoTracks)

_ROW = re.compile(r"at row (\d+)")


def _loadtxt(path: str, lines: np.ndarray, numbers: np.ndarray, what: str,
             columns: Optional[int] = None) -> np.ndarray:
    """Parse text lines with np.loadtxt; errors name the file's line."""
    if not len(lines):
        return np.zeros((0, columns or 0))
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
                          f"{str(lines[0])!r}")
    if np.any(head == 0):
        raise FormatError(f"{path}: line {numbers[0]}: {what} header "
                          f"{str(lines[0])!r}: a problem needs at least one "
                          f"of each")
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
