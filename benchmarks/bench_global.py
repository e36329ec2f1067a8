#!/usr/bin/env python3
"""
Global start: register(..., initial="global") beside Open3D and KISS-Matcher.

Clouds nobody here designed the method for, each with ``--runs`` random
motions applied to the target (any rotation 0-180 deg about a random
axis, a translation up to the cloud's extent):

* ``object``: an object of Open3D primitives (0.2 m, clouds/meshes.py),
  two independent samplings of 20,000 points, anisotropic noise (sd 0.1 %
  and 0.5 % of the extent, random long axis);
* ``indoor``: a room fragment (5 m), two independent samplings of 40,000
  points cut to 80 % slabs from either end of the shorter side (60 %
  overlap), anisotropic noise
  (sd 2 and 8 mm);
* ``street``: two simulated 16-beam LiDAR scans of a street from poses
  1.5 m apart (clouds/simulate.py, range-bearing noise, 10 % spurious
  returns);
* ``room third``: a third of a closed room (the furnished 6 x 5 x 2.7 m
  room of clouds/meshes.py, the end of its long side up to a third of its
  length, end wall included) against the whole room, two independent
  samplings of 40,000 points over the room (the fragment keeps its
  third), anisotropic noise (sd 2 and 8 mm): the fragment's walls fit the
  room's other end as well, only the furniture tells them apart;
* ``kitti``: the real KITTI pair in ../shared/data/kitti_pair (its
  reference transform composed with each motion).

A third study, ``starts``: the KITTI pair from perturbed starts (rotation
up to 40 deg about a random axis, translation up to 12 m), the default
configuration (which falls back to a global start on a "failed" verdict)
and the same with ``outer.fallback: none``, beside small_gicp's GICP from
the same starts; right: rotation < 0.05 rad and translation < 0.05 m
against the reference (small_gicp's own test tolerance for this pair).

Two sets per cloud: **rigid** (s = 1), where the peers run, and
**similarity** (s log-uniform in [0.5, 2] as well), ours only beside
Open3D's RANSAC with scaling (the same features in both clouds, as a user
without the scale would run it).  Methods:

* ``ours``: register(source, target, cfg, initial="global") (features,
  robust_similarity with scale, then the local ML registration);
* ``O3D RANSAC``: Open3D FPFH (normals 2 voxels, features 5 voxels) +
  registration_ransac_based_on_feature_matching (mutual filter, edge-length
  0.9 and distance checkers, 100,000 iterations / 0.999), and ``+ICP``:
  point-to-plane ICP from it (threshold 1 voxel), as Open3D's tutorial;
* ``O3D FGR``: registration_fgr_based_on_feature_matching on the same
  features (+ICP likewise);
* ``KISS-Matcher``: its ``estimate`` (its own features, ROBIN, GNC), voxel
  = the voxel (coordinates scaled up for the object, whose voxel it
  refuses as too small).

Success: rotation < 1 deg, translation < 1 % of the extent, scale within
1 %.  Times: wall time per run from the raw clouds (features included),
one BLAS thread.
"""

from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

import harness
import peers
from global_starts import START_LIMITS, starts_study, starts_table
from lie_registration.clouds import meshes
from lie_registration.clouds import simulate
from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.robust_kernels import warm_up
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import (register,
                                                    RegistrationError)

SUCCESS = (1.0, 0.01, 0.01)      # deg, fraction of extent, relative scale


@dataclass
class Scene:
    """Two clouds, the truth S_target_source, the extent and our config."""

    name: str
    source: Cloud
    target: Cloud
    truth: SimilarityEstimate
    extent: float
    voxel: float
    cfg: RegistrationConfig


def _config(voxel):
    cfg = RegistrationConfig()
    cfg.set("preprocess.voxel_size", voxel)
    cfg.set("preprocess.max_range", 1e5)
    cfg.set("outer.threads", 2)
    return cfg


def _noisy_cloud(points, rng, sd):
    covs = meshes.anisotropic_covariances(len(points), rng, *sd)
    return Cloud(meshes.noisy(points, covs, rng), covs)


def object_scene(rng) -> Scene:
    """Return the five-primitive object, 0.2 m, two samplings."""
    mesh = meshes.object_mesh(0.2)
    sd = (0.0002, 0.001)
    a = _noisy_cloud(meshes.sample(mesh, 20000, rng), rng, sd)
    b = _noisy_cloud(meshes.sample(mesh, 20000, rng), rng, sd)
    return Scene("object", a, b, SimilarityEstimate(), 0.2, 0.004,
                 _config(0.004))


def indoor_scene(rng) -> Scene:
    """Return the room fragment, 5 m, two samplings cut to slabs."""
    mesh = meshes.indoor_mesh(5.0)
    sd = (0.002, 0.008)
    a = meshes.sample(mesh, 40000, rng)
    b = meshes.sample(mesh, 40000, rng)
    # cut across the room's shorter side, so that neither fragment is
    # nearly square (a square floor with two walls has a 90-degree
    # near-symmetry no registration can resolve)
    lo, hi = a[:, 1].min(), a[:, 1].max()
    cut = 0.8 * (hi - lo)
    a = a[a[:, 1] <= lo + cut]
    b = b[b[:, 1] >= hi - cut]
    return Scene("indoor", _noisy_cloud(a, rng, sd), _noisy_cloud(b, rng, sd),
                 SimilarityEstimate(), 5.0, 0.1,
                 _config(0.05))


def room_third_scene(rng) -> Scene:
    """Return a third of the closed room against the whole room."""
    mesh = meshes.mesh("indoor")
    sd = (0.002, 0.008)
    a = meshes.sample(mesh, 40000, rng)
    b = meshes.sample(mesh, 40000, rng)
    lo, hi = a[:, 0].min(), a[:, 0].max()
    a = a[a[:, 0] <= lo + (hi - lo) / 3.0]
    ext = meshes.extent(mesh)
    return Scene("room third", _noisy_cloud(a, rng, sd),
                 _noisy_cloud(b, rng, sd), SimilarityEstimate(), ext, 0.1,
                 _config(0.05))


def street_scene(rng) -> Scene:
    """Return two simulated LiDAR scans of a street, 1.5 m apart."""
    src, tgt, truth = simulate.lidar_pair(int(rng.integers(1000)),
                                          outlier_fraction=0.1)
    ext = float(np.linalg.norm(np.ptp(src.points, axis=0)))
    return Scene("street", src, tgt, truth, ext, 0.5,
                 _config(0.5))


def kitti_scene(_rng):
    """Return the KITTI pair with its reference (None without the data)."""
    kitti = harness.kitti_pair()
    if kitti is None:
        return None
    src, tgt, ref = kitti
    ext = float(np.linalg.norm(np.ptp(src.points, axis=0)))
    return Scene("kitti", src, tgt, SimilarityEstimate.from_matrix(ref), ext,
                 0.5, _config(0.5))


def motion(rng, extent, scaled):
    """Return a random S: any rotation, |t| <= extent, s in [0.5, 2]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    t = rng.normal(size=3)
    t *= rng.uniform(0, extent) / np.linalg.norm(t)
    s = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0)))) if scaled \
        else 1.0
    return SimilarityEstimate(rotation=so3.exp(rng.uniform(0, np.pi) * axis),
                              translation=t, scale=s)


FAILED = (180.0, 9.0, 9.0)


def errors(est, truth, extent):
    """Return (rotation deg, translation / (s extent), |scale error|)."""
    e = harness.pose_errors(est, truth, extent)
    return e["rotation_deg"], e["translation_rel"], abs(e["scale_rel"])


def success(e) -> bool:
    """Return the success test."""
    return e[0] < SUCCESS[0] and e[1] < SUCCESS[1] and e[2] < SUCCESS[2]


# -- peers -------------------------------------------------------------------

def _o3d_features(points, voxel):
    import open3d as o3d
    down = peers.o3d_cloud(points, voxel)
    search = o3d.geometry.KDTreeSearchParamHybrid
    down.estimate_normals(search(radius=2 * voxel, max_nn=30))
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        down, search(radius=5 * voxel, max_nn=100))
    return down, feat


def _icp(src, tgt, m, voxel):
    import open3d as o3d
    reg = o3d.pipelines.registration
    return reg.registration_icp(
        src, tgt, voxel, m,
        reg.TransformationEstimationPointToPlane()).transformation


def o3d_peer(kind, scaling=False):
    """Return run(source points, target points, voxel) -> {name: matrix}."""
    import open3d as o3d
    reg = o3d.pipelines.registration

    def run(a, b, voxel):
        src, fs = _o3d_features(a, voxel)
        tgt, ft = _o3d_features(b, voxel)
        if kind == "ransac":
            res = reg.registration_ransac_based_on_feature_matching(
                src, tgt, fs, ft, True, 1.5 * voxel,
                reg.TransformationEstimationPointToPoint(scaling), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                 reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
                reg.RANSACConvergenceCriteria(100000, 0.999))
        else:
            res = reg.registration_fgr_based_on_feature_matching(
                src, tgt, fs, ft, reg.FastGlobalRegistrationOption(
                    maximum_correspondence_distance=0.5 * voxel))
        m = res.transformation
        return m, (None if scaling else _icp(src, tgt, m, voxel))
    return run


def kiss_matcher_peer(a, b, voxel):
    """KISS-Matcher's estimate on the raw points (rigid)."""
    f = max(1.0, 0.3 / voxel)
    return peers.kiss_matcher(a, b, f, voxel_size=voxel * f), None


# -- runs --------------------------------------------------------------------

def _ours(scene, target):
    try:
        res = register(scene.source, target, scene.cfg, initial="global")
    except RegistrationError as err:
        return None, str(err)
    return res.estimate, res.status


def run_scene(scene, runs, scaled, rng, methods):
    """Return {method: [(errors, seconds), ...]} for one scene and set."""
    out = {}
    for _ in range(runs):
        m = motion(rng, scene.extent, scaled)
        target = scene.target.transformed(m)
        truth = m @ scene.truth
        (est, why), sec, _ = harness.timed(_ours, scene, target)
        e = errors(est, truth, scene.extent) if est else FAILED
        out.setdefault("ours", []).append((e, sec, why))
        for name, fn in methods.items():
            (first, refined), sec, _ = harness.timed(
                fn, scene.source.points, target.points, scene.voxel)
            for label, mat in ((name, first), (name + " +ICP", refined)):
                if mat is None:
                    continue
                est = peers.to_estimate(mat)
                e = errors(est, truth, scene.extent) if est else (180.0,) * 3
                out.setdefault(label, []).append((e, sec, ""))
    return out


def summarize(out):
    """Return per-method success count, median time and median errors."""
    rows = {}
    for name, runs in out.items():
        ok = [success(e) for e, _, _ in runs]
        good = np.array([e for (e, _, _), k in zip(runs, ok) if k])
        rows[name] = {
            "success": int(sum(ok)), "runs": len(runs),
            "median_s": float(np.median([s for _, s, _ in runs])),
            "median_errors_success": (np.median(good, axis=0).tolist()
                                      if len(good) else None),
            "wrong_ok": sum(w == "ok" for (_, _, w), k in zip(runs, ok)
                            if not k),
            "failures": [[list(e), w] for (e, _, w), k in zip(runs, ok)
                         if not k][:5]}
    return rows


def _wrong_ok(name, row) -> str:
    """Our wrong results that the verdict passed as "ok", if any."""
    return f" ({row['wrong_ok']} wrong \"ok\")" if name == "ours" and \
        row["wrong_ok"] else ""


def table(results) -> str:
    """Return a markdown table of success and median time per cloud."""
    names = sorted({n for rows in results.values() for n in rows},
                   key=lambda n: (n != "ours", n))
    cells = [{"cloud": cloud, **{
        n: "-" if rows.get(n) is None else
        f"{rows[n]['success']}/{rows[n]['runs']}"
        f"{_wrong_ok(n, rows[n])}, {rows[n]['median_s']:.2f} s"
        for n in names}}
        for cloud, rows in results.items()]
    return harness.markdown_table(cells, ["cloud", *names])


def main() -> None:
    """Run the benchmark, print and publish the tables, write the JSON."""
    parser = harness.arguments(__doc__.splitlines()[1])
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--clouds", nargs="*",
                        default=["object", "indoor", "room third", "street",
                                 "kitti"])
    parser.add_argument("--starts", type=int, default=24,
                        help="perturbed starts of the KITTI pair (0: none)")
    parser.add_argument("--no-peers", action="store_true")
    args = parser.parse_args()
    if args.quick:
        args.runs = 2
    warm_up()
    rng = np.random.default_rng(11)
    makers = {"object": object_scene, "indoor": indoor_scene,
              "room third": room_third_scene, "street": street_scene,
              "kitti": kitti_scene}
    rigid_peers = {} if args.no_peers else {
        "O3D RANSAC": o3d_peer("ransac"), "O3D FGR": o3d_peer("fgr"),
        "KISS-Matcher": kiss_matcher_peer}
    scaled_peers = {} if args.no_peers else {
        "O3D RANSAC scaling": o3d_peer("ransac", scaling=True)}
    rigid, scaled = {}, {}
    with threadpool_limits(1):
        for name in args.clouds:
            scene = makers[name](rng)
            if scene is None:
                print(f"{name}: data not found, skipped")
                continue
            rigid[name] = summarize(run_scene(scene, args.runs, False, rng,
                                              rigid_peers))
            scaled[name] = summarize(run_scene(scene, args.runs, True, rng,
                                               scaled_peers))
            print(f"{name}: ours rigid {rigid[name]['ours']['success']}/"
                  f"{args.runs}, scaled {scaled[name]['ours']['success']}/"
                  f"{args.runs}", flush=True)
    with threadpool_limits(1):
        starts = starts_study(2 if args.quick else args.starts, rng)
    text = "" if not rigid else (
        f"{args.runs} random motions per cloud (any rotation); cells: "
        f"successes / runs (ours: with the wrong results our verdict "
        f"passed as \"ok\", if any), median wall time per run from the "
        f"raw clouds.\n\nRigid set (s = 1)\n\n{table(rigid)}\n\n"
        f"Similarity set (s in [0.5, 2])\n\n{table(scaled)}")
    if starts is not None:
        runs = len(starts["rows"]["small_gicp GICP"])
        text += (f"\n\nThe KITTI pair from {runs} perturbed starts (0-{START_LIMITS[0]:g} deg, "
                 f"0-{START_LIMITS[1]:g} m); right: rotation < 0.05 rad and "
                 f"translation < 0.05 m; seconds per call, fallback "
                 f"included\n\n{starts_table(starts)}")
    harness.report("bench_global", args, {
        "success": SUCCESS, "rigid": rigid, "similarity": scaled,
        "starts": starts}, text, heading="Global start", docs="accuracy.md")


if __name__ == "__main__":
    main()
