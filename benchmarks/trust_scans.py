"""
Scale on range scans: the ``scans`` study of bench_trust.py.

A range scan is not a uniform sampling of a surface: it is what a sensor
sees from where it stands, dense near it and at grazing angles sparse.
Three scans nobody here shaped for the algorithm:

* ``object``: the object of clouds/meshes.py seen by a depth camera from
  six places around it (Open3D RaycastingScene, 400 x 300 rays a view);
* ``room``: the furnished room of clouds/meshes.py seen from four places
  inside it, two directions each;
* ``KITTI``: the real KITTI source scan (../shared/data).

Each run draws two independent subsamples of a scan (70 % of its points
for the source, 50 % for the target: two clouds of one scene, of
different densities), isotropic noise of 1 % of the scan's extent (each
cloud with its own covariance, in its own units), a rotation of 10 deg
about a random axis and the scale s; ``initial="centroid"``; the voxel
derived (0) or set to extent / 100, / 60, / 30.  Reported: the median
scale error (target: within 0.1 %) and its MAD.
"""

import numpy as np

import harness
from lie_registration.clouds import covariance, meshes
from lie_registration.clouds.cloud import Cloud
from lie_registration.registration import defaults
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import (register,
                                                    RegistrationError)

SCALES = (0.5, 0.7, 1.0, 1.3, 2.0)
VOXELS = (0, 100, 60, 30)          # 0: derived, else extent / this
FRACTIONS = (0.7, 0.5)             # source, target subsamples
NOISE = 0.01                       # of the extent
ANGLE = np.radians(10.0)
# (scan, voxels, scales) measured; the object on the whole grid.
GRID = (("object", VOXELS, SCALES), ("room", (0, 60), SCALES),
        ("KITTI", (0, 60), (0.5, 1.0, 2.0)))


def _views(mesh, eyes_and_targets, **kw):
    return np.concatenate([meshes.depth_view(mesh, meshes.look_at(e, c), **kw)
                           for e, c in eyes_and_targets])


def object_scan() -> np.ndarray:
    """Return the object seen from six places around it."""
    mesh = meshes.mesh("object")
    c = mesh.get_axis_aligned_bounding_box().get_center()
    eyes = [c + 0.6 * np.array([np.cos(a), np.sin(a), 0.5])
            for a in np.linspace(0.0, 2 * np.pi, 6, endpoint=False)]
    return _views(mesh, [(e, c) for e in eyes], width=400, height=300)


def room_scan() -> np.ndarray:
    """Return the room seen from four places inside it, two ways each."""
    mesh = meshes.mesh("indoor")
    pairs = []
    for x, y in ((-1.8, -1.2), (1.6, -1.0), (1.4, 1.6), (-1.5, 1.2)):
        eye = np.array([x, y, 1.5])
        for ax, ay in ((-x, -y), (y, -x)):
            pairs.append((eye, eye + np.array([ax, ay, -0.6])))
    return _views(mesh, pairs, width=320, height=240, fov_deg=90.0)


def kitti_scan():
    """Return the real KITTI source scan, or None without the data."""
    pair = harness.kitti_pair()
    return None if pair is None else pair[0].points


def scan_case(points, s, rng):
    """Return (source, target) subsampled, noised and moved (module doc)."""
    sigma = NOISE * defaults.extent(points)
    a = points[rng.random(len(points)) < FRACTIONS[0]]
    b = points[rng.random(len(points)) < FRACTIONS[1]]
    truth = meshes.similarity_at(rng, ANGLE, 0.0, s)
    src = truth.inverse().apply(a) + rng.normal(size=a.shape) * sigma / s
    tgt = b + rng.normal(size=b.shape) * sigma
    return (Cloud(src, covariance.isotropic(src, sigma / s)),
            Cloud(tgt, covariance.isotropic(tgt, sigma)))


def _config(points, across):
    cfg = RegistrationConfig()
    cfg.set("preprocess.max_range", 1e5)
    if across:
        cfg.set("preprocess.voxel_size", defaults.extent(points) / across)
    return cfg


def scans(runs: int, seed: int = 600) -> dict:
    """Run the study: {scan: {voxel label: {s: summary}}}."""
    makers = {"object": object_scan, "room": room_scan, "KITTI": kitti_scan}
    out = {}
    for name, voxels, scales in GRID:
        points = makers[name]()
        if points is None:
            continue
        for across in voxels:
            label = "derived" if not across else f"extent / {across}"
            cells = out.setdefault(name, {}).setdefault(label, {})
            for s in scales:
                rng = np.random.default_rng(seed + int(100 * s) + across)
                errs = []
                for _ in range(runs):
                    src, tgt = scan_case(points, s, rng)
                    try:
                        res = register(src, tgt, _config(points, across),
                                       initial="centroid")
                    except RegistrationError:
                        continue
                    errs.append(res.estimate.scale / s - 1.0)
                med = float(np.median(errs)) if errs else float("nan")
                cells[s] = {"runs": len(errs), "median": med,
                            "mad": float(np.median(np.abs(
                                np.asarray(errs) - med))) if errs else
                            float("nan")}
                print(f"{name} scan, voxel {label}, s={s}: median scale "
                      f"error {100 * med:+.3f} %", flush=True)
    return out


def scans_table(data: dict) -> str:
    """Return median scale errors: a row per scan and voxel, s across."""
    lines = ["| scan, voxel | " + " | ".join(f"s = {s:g}" for s in SCALES)
             + " |", "|---|" + "---:|" * len(SCALES)]
    for name, rows in data.items():
        for label, cells in rows.items():
            vals = [f"{100 * cells[s]['median']:+.3f} %" if s in cells
                    else "" for s in SCALES]
            lines.append(f"| {name}, {label} | " + " | ".join(vals) + " |")
    return "\n".join(lines)
