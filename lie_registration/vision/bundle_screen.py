"""
Bad input of bundle adjustment: what is dropped, what raises, and why.

``screen(problem, behind)`` returns the problem bundle_adjust can adjust:
NaN / Inf observations are dropped; points seen by fewer than two cameras
(a rig's offset camera counts as one) are dropped with their observations;
cameras left with no observation are dropped; a point behind a camera
raises (``behind="drop"`` drops those observations instead); a view graph
in several pieces raises, naming them.  ``BundleInputError`` says why.
"""

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from lie_registration.errors import LieRegistrationError
from lie_registration.vision import cameras
from lie_registration.vision.problem import BundleProblem


class BundleInputError(LieRegistrationError, ValueError):
    """A bundle-adjustment problem that cannot be adjusted; says why."""


def screen(problem: BundleProblem, behind: str):
    """Return (clean problem, camera ids, point ids, dropped counts)."""
    if behind not in ("raise", "drop"):
        raise BundleInputError(f"behind must be 'raise' or 'drop', got "
                               f"{behind!r}")
    dropped = dict(nonfinite_observations=0, behind_camera=0,
                   points_fewer_than_two_views=0, cameras_without_views=0)
    bad_f = ~(problem.focal > 0)
    if bad_f.any():
        c = int(np.argmax(bad_f))
        raise BundleInputError(f"focal[{c}] = {problem.focal[c]:g}: focal "
                               f"lengths must be > 0 (drop unregistered "
                               f"cameras first)")
    for name in ("points", "translations", "rotations"):
        arr = getattr(problem, name)
        if not np.isfinite(arr).all():
            i = int(np.argmax(~np.isfinite(arr.reshape(len(arr), -1)
                                           ).all(axis=1)))
            raise BundleInputError(f"{name}[{i}] is not finite")
    keep = np.isfinite(problem.observations).all(axis=1)
    dropped["nonfinite_observations"] = int((~keep).sum())
    front = cameras.model_sign(problem.camera_model) * \
        problem.in_camera()[:, 2] > 0
    if behind == "raise" and not front[keep].all():
        m = int(np.flatnonzero(keep & ~front)[0])
        raise BundleInputError(
            f"point {problem.point_index[m]} is behind camera "
            f"{problem.camera_index[m]} (observation {m}; "
            f"{int((keep & ~front).sum())} such observations; "
            f"behind='drop' drops them)")
    dropped["behind_camera"] = int((keep & ~front).sum())
    keep &= front
    cam, pt = problem.camera_index, problem.point_index
    view = cam            # a rig's offset cameras are views of their own
    if problem.offsets is not None:
        _, group = np.unique(problem.offsets, axis=0, return_inverse=True)
        view = cam * (int(group.max()) + 1) + group.ravel()
    while True:           # dropping points can empty a camera, and back
        pairs = np.unique(np.column_stack([pt[keep], view[keep]]), axis=0)
        views = np.bincount(pairs[:, 0], minlength=problem.n_points)
        few = keep & (views[pt] < 2)
        if not few.any():
            break
        keep &= ~few
    used_pts = np.unique(pt[keep])
    used_cams = np.unique(cam[keep])
    dropped["points_fewer_than_two_views"] = problem.n_points - len(used_pts)
    dropped["cameras_without_views"] = problem.n_cameras - len(used_cams)
    if len(used_cams) < 2:
        raise BundleInputError(f"need at least two cameras that share "
                               f"points; {len(used_cams)} left after "
                               f"screening ({dropped})")
    cam_new = np.full(problem.n_cameras, -1)
    cam_new[used_cams] = np.arange(len(used_cams))
    pt_new = np.full(problem.n_points, -1)
    pt_new[used_pts] = np.arange(len(used_pts))
    c_idx, p_idx = cam_new[cam[keep]], pt_new[pt[keep]]
    _check_connected(c_idx, p_idx, len(used_cams), len(used_pts), used_cams)
    if keep.all() and len(used_pts) == problem.n_points and \
            len(used_cams) == problem.n_cameras:
        return problem, used_cams, used_pts, dropped       # nothing dropped
    pp = problem.principal_point[used_cams]
    clean = BundleProblem(
        problem.rotations[used_cams], problem.translations[used_cams],
        problem.focal[used_cams], problem.points[used_pts], c_idx, p_idx,
        problem.observations[keep], k1=problem.k1[used_cams],
        k2=problem.k2[used_cams], principal_point=pp,
        camera_model=problem.camera_model, name=problem.name,
        offsets=None if problem.offsets is None else problem.offsets[keep])
    return clean, used_cams, used_pts, dropped


def _check_connected(cam, pt, n_cam, n_pts, cam_ids) -> None:
    """Raise if the camera-point graph falls into several pieces."""
    graph = scipy.sparse.coo_matrix(
        (np.ones(len(cam)), (cam, n_cam + pt)),
        shape=(n_cam + n_pts, n_cam + n_pts))
    count, label = scipy.sparse.csgraph.connected_components(
        graph, directed=False)
    if count > 1:
        cam_label = label[:n_cam]
        sizes = np.bincount(cam_label, minlength=count)
        other = int(cam_ids[np.flatnonzero(cam_label != cam_label[0])[0]])
        raise BundleInputError(
            f"the view graph is disconnected: {count} groups of cameras "
            f"that share no point (cameras per group {sizes.tolist()}; "
            f"camera {other} is not linked to camera {int(cam_ids[0])}); "
            f"adjust each group on its own")
