"""BAL, Bundler and KITTI stereo-track readers and the problem's conventions."""

import numpy as np
import pytest

from conftest import random_rotation
from lie_registration.estimation import so3
from lie_registration.vision import (BundleProblem, FormatError,
                                     gtsam_data_path, read_bal, read_bundler,
                                     read_kitti_vo)


def _data(name):
    try:
        return gtsam_data_path(name)
    except FileNotFoundError as err:
        pytest.skip(str(err))


def _synthetic(rng, model="bal", n_cam=3, n_pts=6):
    """Return a problem whose observations are its exact projections."""
    rot = np.stack([random_rotation(rng, 0.3) for _ in range(n_cam)])
    pts = rng.normal(size=(n_pts, 3))
    sign = -1.0 if model == "bal" else 1.0
    trans = np.tile([0.0, 0.0, sign * 8.0], (n_cam, 1))
    cam = np.repeat(np.arange(n_cam), n_pts)
    pt = np.tile(np.arange(n_pts), n_cam)
    prob = BundleProblem(rot, trans, 500.0 + 10 * np.arange(n_cam), pts,
                         cam, pt, np.zeros((len(cam), 2)),
                         k1=rng.normal(scale=0.1, size=n_cam),
                         k2=rng.normal(scale=0.01, size=n_cam),
                         camera_model=model)
    prob.observations = prob.predicted()
    return prob


def _write_bal(path, prob):
    """Write a problem in BAL layout (the reader's inverse, for tests)."""
    rows = [f"{prob.n_cameras} {prob.n_points} {prob.n_observations}"]
    rows += [f"{c} {p} {float(x)!r} {float(y)!r}" for c, p, (x, y) in zip(
        prob.camera_index, prob.point_index, prob.observations)]
    cams = np.column_stack([so3.log(prob.rotations), prob.translations,
                            prob.focal, prob.k1, prob.k2])
    rows += [repr(float(v)) for v in cams.ravel()]
    rows += [repr(float(v)) for v in prob.points.ravel()]
    path.write_text("\n".join(rows) + "\n")


def test_bal_round_trip_and_conventions(tmp_path, rng):
    """A written BAL problem reads back exactly; projections match the model."""
    prob = _synthetic(rng)
    f = tmp_path / "p.txt"
    _write_bal(f, prob)
    back = read_bal(f)
    for name in ("rotations", "translations", "focal", "k1", "k2", "points",
                 "camera_index", "point_index", "observations"):
        np.testing.assert_allclose(getattr(back, name), getattr(prob, name),
                                   rtol=0, atol=1e-12, err_msg=name)
    assert back.rms_reprojection_error() < 1e-9
    # The model by hand for one observation: p = -P/Pz, f (1 + k1 r2 + k2 r4).
    m = 4
    c = prob.camera_index[m]
    big_p = prob.rotations[c] @ prob.points[prob.point_index[m]] + \
        prob.translations[c]
    p = -big_p[:2] / big_p[2]
    r2 = p @ p
    want = prob.focal[c] * (1 + prob.k1[c] * r2 + prob.k2[c] * r2 ** 2) * p
    np.testing.assert_allclose(prob.predicted()[m], want, atol=1e-12)
    np.testing.assert_allclose(
        prob.camera_centers()[c], -prob.rotations[c].T @ prob.translations[c])


def test_shipped_bal_and_bundler_files():
    """Read the real gtsam problems: counts, points in front, residuals."""
    for name, cams, pts, obs in (("dubrovnik-3-7-pre.txt", 3, 7, 19),
                                 ("dubrovnik-1-1-pre.txt", 1, 1, 1)):
        prob = read_bal(_data(name))
        assert (prob.n_cameras, prob.n_points, prob.n_observations) == \
            (cams, pts, obs)
        assert np.all(prob.in_camera()[:, 2] < 0)
        np.testing.assert_allclose(np.linalg.det(prob.rotations), 1.0)
    prob = read_bundler(_data("Balbianello.out"))
    assert (prob.n_cameras, prob.n_points, prob.n_observations) == \
        (5, 544, 1417)
    assert np.all(prob.in_camera()[:, 2] < 0)
    assert prob.rms_reprojection_error() < 1.0     # a finished Bundler run
    assert prob.attributes["registered"].all()
    xa, xb, ids = prob.matches(0, 1)
    assert len(xa) == len(xb) == len(ids) > 100
    sel = (prob.camera_index == 0) & (prob.point_index == ids[0])
    np.testing.assert_array_equal(prob.observations[sel][0], xa[0])


def test_bundler_synthetic(tmp_path):
    """Unregistered cameras and points without views are read as written."""
    text = "\n".join([
        "# Bundle file v0.3", "2 2",
        "500 0.1 0.01", "1 0 0", "0 1 0", "0 0 1", "0 0 -5",
        "0 0 0", "0 0 0", "0 0 0", "0 0 0", "0 0 0",
        "0.5 0.25 0", "255 0 10", "1 0 7 -50 -25",
        "1 1 1", "1 2 3", "0", ""])
    f = tmp_path / "bundle.out"
    f.write_text(text)
    prob = read_bundler(f)
    assert prob.n_observations == 1
    assert prob.attributes["registered"].tolist() == [True, False]
    assert prob.attributes["key"].tolist() == [7]
    assert prob.attributes["color"][0].tolist() == [255, 0, 10]
    # P = (0.5, 0.25, -5): p = (0.1, 0.05), r2 = 0.0125.
    radial = 1 + 0.1 * 0.0125 + 0.01 * 0.0125 ** 2
    np.testing.assert_allclose(prob.predicted()[0],
                               500 * radial * np.array([0.1, 0.05]))


@pytest.mark.parametrize("text,line,words", [
    ("2 1\n0 0 1 2\n", 1, "header"),
    ("1 1 2\n0 0 1 2\n", 2, "file ends inside"),
    ("1 1 1\n0 0 1 x\n" + "0\n" * 12, 2, "malformed"),
    ("1 1 1\n0 0 1\n" + "0\n" * 12, 2, "4 numbers"),
    ("1 1 1\n0 3 1 2\n" + "0\n" * 12, 2, "point index 3"),
    ("1 1 1\n0 0 1 2\n" + "0\n" * 11, None, "expected 9 camera"),
    ("1 1 1\n0 0 1 2\n" + "0\n" * 5 + "nan\n" + "0\n" * 6, 8, "non-finite"),
])
def test_bal_malformed(tmp_path, text, line, words):
    """Malformed BAL files raise FormatError naming the line."""
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(FormatError, match=words) as info:
        read_bal(f)
    if line is not None:
        assert f"line {line}:" in str(info.value)


@pytest.mark.parametrize("views,words", [
    ("2 0 7 -50 -25", "view list must be"),
    ("1 0 7 -50 zz", "malformed view list"),
    ("1 4 7 -50 -25", "camera index 4"),
])
def test_bundler_malformed(tmp_path, views, words):
    """Malformed Bundler view lists name their line."""
    text = "\n".join(["# Bundle file v0.3", "1 1", "500 0 0", "1 0 0",
                      "0 1 0", "0 0 1", "0 0 -5", "0 0 0", "1 1 1", views])
    f = tmp_path / "bundle.out"
    f.write_text(text)
    with pytest.raises(FormatError, match=words) as info:
        read_bundler(f)
    assert "line 10:" in str(info.value)
    with pytest.raises(FormatError, match="cannot read"):
        read_bundler(tmp_path / "missing.out")


def test_problem_checks_shapes_and_indices(rng):
    """Name the array whose shape or index is wrong."""
    prob = _synthetic(rng)
    args = dict(rotations=prob.rotations, translations=prob.translations,
                focal=prob.focal, points=prob.points,
                camera_index=prob.camera_index,
                point_index=prob.point_index,
                observations=prob.observations)
    for name, value, words in (
            ("translations", np.zeros((2, 3)), "translations must have"),
            ("observations", np.zeros((5, 3)), "observations must have"),
            ("camera_index", prob.camera_index + 3, "camera_index"),
            ("point_index", prob.point_index + 0.5, "integers")):
        with pytest.raises(FormatError, match=words):
            BundleProblem(**{**args, name: value})
    with pytest.raises(FormatError, match="camera_model"):
        BundleProblem(**args, camera_model="fisheye")
    with pytest.raises(FormatError, match="camera_b"):
        prob.matches(0, 9)


def test_kitti_stereo_tracks():
    """The KITTI 00 tracks: calibration, poses, and XYZ from the disparity."""
    try:
        tracks = read_kitti_vo("00")
    except FileNotFoundError as err:
        pytest.skip(str(err))
    assert tracks.fx == pytest.approx(718.856)
    assert tracks.baseline == pytest.approx(0.5371657189)
    assert len(tracks.pose_frames) == 135 == len(tracks.frame_ids())
    np.testing.assert_allclose(tracks.pose(0), np.eye(4), atol=1e-12)
    z = tracks.fx * tracks.baseline / (tracks.u_left - tracks.u_right)
    x = (tracks.u_left - tracks.cx) * z / tracks.fx
    y = (tracks.v - tracks.cy) * z / tracks.fy
    err = np.abs(np.column_stack([x, y, z]) - tracks.xyz)
    assert np.median(err) < 1e-3
    sel = tracks.in_frame(5)
    assert np.all(tracks.frame[sel] == 5)
    assert np.all(np.diff(tracks.landmark[sel]) >= 0)
