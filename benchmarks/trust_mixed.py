"""
Accuracy at defaults on a scene of mixed shapes: bench_trust's ``mixed``.

A floor (4 x 4 m) with a box, a sphere and a torus on it, Open3D
primitives; each cloud its own uniform sampling of 30,000 points with
isotropic noise of 1 cm, the source moved by 5 deg about a random axis and
0.36 m in a random direction.  Ours at the defaults (``register(source,
target)``, covariances from the default model as a user's clouds without
covariance fields get them), with the similarity model and with
``estimation.model: rigid``, beside Open3D's generalized ICP on clouds
voxelized at 0.1 m (bench_trust.open3d_gicp: the same start, pairs within
three voxels).  Reported: median translation error (mm) and rotation error
(deg) over the runs.
"""

import numpy as np

import harness
from lie_registration.clouds import meshes
from lie_registration.clouds.cloud import Cloud
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import (register,
                                                    RegistrationError)

POINTS = 30000
NOISE = 0.01                 # m
ANGLE = np.radians(5.0)
SHIFT = 0.36                 # m
GICP_VOXEL = 0.1             # m


def mixed_mesh():
    """Return the floor with a box, a sphere and a torus on it."""
    import open3d as o3d
    g = o3d.geometry.TriangleMesh
    floor = g.create_box(4.0, 4.0, 0.05)
    floor.translate((-2.0, -2.0, -0.05))
    box = g.create_box(1.0, 0.6, 0.5)
    box.translate((-1.4, -0.9, 0.0))
    sphere = g.create_sphere(0.35, 40)
    sphere.translate((0.9, 0.8, 0.35))
    torus = g.create_torus(0.45, 0.12, 48, 24)
    torus.translate((0.6, -1.0, 0.12))
    return floor + box + sphere + torus


def mixed_case(mesh, rng):
    """Return (source, target, truth): two noisy samplings, moved."""
    truth = meshes.similarity_at(rng, ANGLE, SHIFT)
    tgt = meshes.sample_surface(mesh, POINTS, rng)
    src = truth.inverse().apply(meshes.sample_surface(mesh, POINTS, rng))
    tgt = tgt + NOISE * rng.normal(size=tgt.shape)
    src = src + NOISE * rng.normal(size=src.shape)
    return Cloud(src), Cloud(tgt), truth


def mixed(runs: int, seed: int = 700) -> dict:
    """Run the study: per method, median errors and the runs."""
    from bench_trust import open3d_gicp
    mesh = mixed_mesh()
    rng = np.random.default_rng(seed)
    rigid = RegistrationConfig()
    rigid.set("estimation.model", "rigid")
    methods = {"ours (similarity, defaults)": lambda s, t: register(
        s, t).estimate, "ours (rigid, defaults)": lambda s, t: register(
        s, t, rigid).estimate,
        f"Open3D GICP at {GICP_VOXEL:g} m": lambda s, t: open3d_gicp(
            s, t, GICP_VOXEL)}
    rows = {name: [] for name in methods}
    for _ in range(runs):
        src, tgt, truth = mixed_case(mesh, rng)
        for name, fn in methods.items():
            try:
                est = fn(src, tgt)
            except RegistrationError:
                continue
            rows[name].append(harness.pose_errors(est, truth))
    out = {}
    for name, errs in rows.items():
        out[name] = {"runs": len(errs), "translation_mm": float(
            1e3 * np.median([e["translation_m"] for e in errs])),
            "rotation_deg": float(np.median([e["rotation_deg"]
                                             for e in errs]))}
        print(f"mixed scene, {name}: {out[name]['translation_mm']:.2f} mm, "
              f"{out[name]['rotation_deg']:.4f} deg", flush=True)
    return out


def mixed_table(data: dict) -> str:
    """Return the median errors per method."""
    lines = ["| method | runs | median translation error | median "
             "rotation error |", "|---|---:|---:|---:|"]
    for name, v in data.items():
        lines.append(f"| {name} | {v['runs']} | {v['translation_mm']:.2f} mm"
                     f" | {v['rotation_deg']:.4f} deg |")
    return "\n".join(lines)
