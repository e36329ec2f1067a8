"""
The methods ours is measured against, and the simulated drive.

Each peer runs a library's own registration as its documentation does;
the benchmark chooses the shared settings (voxel, correspondence distance,
iterations, threads) and gives ours the same.

- ``small_gicp_gicp`` and ``open3d_icp``: run(source, target) ->
  (estimate, what the library reports), from raw Clouds and an identity
  start; ``run.params`` holds the settings passed to the library.
- ``kiss_matcher``: KISS-Matcher's global solvers (its own features, or
  given pairs), returning the 4x4 S_target_source.
- ``o3d_cloud``: an Open3D cloud of points, optionally voxel-downsampled;
  ``to_estimate``: a 4x4 [s R, t] as a SimilarityEstimate.
- ``drive_scans``/``drive_pair``: simulated 64-beam scans along a drive
  through one street, the stream the node and the speed benchmarks see.
"""

from typing import Optional

import numpy as np

from lie_registration.clouds import simulate
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate


def to_estimate(m) -> Optional[SimilarityEstimate]:
    """Return [s R, t] as an estimate (R projected); None if det <= 0."""
    m = np.asarray(m, dtype=float)
    s = float(np.cbrt(np.linalg.det(m[:3, :3])))
    if not s > 0:
        return None
    return SimilarityEstimate(rotation=so3.project(m[:3, :3] / s),
                              translation=m[:3, 3].copy(), scale=s)


def o3d_cloud(points, voxel: Optional[float] = None):
    """Return an open3d PointCloud of the points, downsampled with a voxel."""
    import open3d as o3d
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.asarray(points, dtype=float)))
    return cloud if voxel is None else cloud.voxel_down_sample(voxel)


def small_gicp_gicp(voxel: float, threads: int, distance: float = 1.0,
                    iterations: Optional[int] = None):
    """
    Return small_gicp's GICP: ``small_gicp.align(target, source, "GICP")``.

    Its own voxel grid (``downsampling_resolution`` = voxel), k = 10
    covariances and KD-tree; ``iterations`` None keeps its default.
    """
    import small_gicp
    params = {"downsampling_resolution": voxel,
              "max_correspondence_distance": distance,
              "num_threads": threads}
    if iterations is not None:
        params["max_iterations"] = iterations

    def run(source, target):
        res = small_gicp.align(target.points, source.points,
                               registration_type="GICP", **params)
        return to_estimate(res.T_target_source), {
            "converged": bool(res.converged),
            "iterations": int(res.iterations),
            "num_inliers": int(res.num_inliers)}
    run.params = params
    return run


def open3d_icp(kind: str, voxel: float, distance: float, iterations: int,
               knn: int = 20):
    """
    Return Open3D's ICP on voxel-downsampled clouds, identity start.

    ``kind`` "gicp": registration_generalized_icp on k = ``knn``
    neighbourhood covariances; "icp_scale": point-to-point ICP with
    ``with_scaling=True``.  Convergence: relative fitness and RMSE 1e-6.
    Open3D takes no thread argument (its OpenMP pool: OMP_NUM_THREADS).
    """
    import open3d as o3d
    reg = o3d.pipelines.registration
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-6,
                                          relative_rmse=1e-6,
                                          max_iteration=iterations)

    def run(source, target):
        src = o3d_cloud(source.points, voxel)
        tgt = o3d_cloud(target.points, voxel)
        if kind == "gicp":
            search = o3d.geometry.KDTreeSearchParamKNN(knn)
            src.estimate_covariances(search)
            tgt.estimate_covariances(search)
            res = reg.registration_generalized_icp(
                src, tgt, distance, np.eye(4),
                reg.TransformationEstimationForGeneralizedICP(), criteria)
        else:
            res = reg.registration_icp(
                src, tgt, distance, np.eye(4),
                reg.TransformationEstimationPointToPoint(with_scaling=True),
                criteria)
        return to_estimate(res.transformation), {
            "fitness": float(res.fitness),
            "inlier_rmse": float(res.inlier_rmse),
            "num_inliers": len(res.correspondence_set)}
    run.params = {"voxel_down_sample": voxel,
                  "max_correspondence_distance": distance,
                  "max_iteration": iterations}
    if kind == "gicp":
        run.params["covariance_knn"] = knn
    return run


def kiss_matcher(source, target, factor: float = 1.0,
                 given_pairs: bool = False, **config) -> np.ndarray:
    """
    Return KISS-Matcher's rigid S_target_source (4x4) of two point arrays.

    ``given_pairs``: ``prune_and_solve`` on source[i] <-> target[i] (ROBIN
    + GNC), else ``estimate`` (its own features, ROBIN, GNC).  The points
    are multiplied by ``factor`` first, since it refuses small voxels;
    ``config`` goes to KISSMatcherConfig (voxel_size in scaled units).
    """
    import kiss_matcher as km
    matcher = km.KISSMatcher(km.KISSMatcherConfig(**config))
    a, b = ([p.reshape(3, 1) for p in (factor * np.asarray(x)).astype(
        np.float32)] for x in (source, target))
    sol = (matcher.prune_and_solve if given_pairs else matcher.estimate)(a, b)
    m = np.eye(4)
    m[:3, :3] = np.asarray(sol.rotation)
    m[:3, 3] = np.asarray(sol.translation).ravel() / factor
    return m


def drive_scans(frames: int, seed: int = 0, **scan_kw):
    """
    Return (clouds, poses): independent LiDAR scans along a drive.

    Frame k at (-6 + k, 0.05 k, 1.8) m, yaw 0.01 k rad in urban_scene(seed);
    64 beams x 1730 azimuth steps (~100k points) unless ``scan_kw`` differs.
    """
    scan_kw = {"beams": 64, "azimuth_steps": 1730, **scan_kw}
    scene = simulate.urban_scene(seed)
    rng = np.random.default_rng(seed)
    poses = [simulate.pose(0.01 * k, (-6.0 + 1.0 * k, 0.05 * k, 1.8))
             for k in range(frames)]
    return [simulate.lidar_scan(scene, p, rng, **scan_kw)
            for p in poses], poses


def drive_pair(seed: int = 0, **scan_kw):
    """Return (source, target, truth): frames 1 and 0 of ``drive_scans``."""
    (target, source), (p0, p1) = drive_scans(2, seed, **scan_kw)
    rel = np.linalg.inv(p0) @ p1                  # T_target_source
    return source, target, SimilarityEstimate(rotation=rel[:3, :3],
                                              translation=rel[:3, 3])


def open3d_multiway(points, voxel: float, loops):
    """
    Return Open3D's multiway registration of clouds (its tutorial recipe).

    As Open3D's "Multiway registration" tutorial: clouds voxel-downsampled
    with normals (radius 2 voxels, 30 neighbours); for each pair, point-to-
    plane ICP from identity within 15 voxels, then within 1.5 voxels, and
    the information matrix from get_information_matrix_from_point_clouds;
    consecutive pairs are odometry edges (certain), ``loops`` (target,
    source) pairs uncertain edges; global_optimization with
    Levenberg-Marquardt, max_correspondence_distance 1.5 voxels,
    edge_prune_threshold 0.25, reference node 0.  The tutorial registers
    every pair (index i < j, cloud i registered to cloud j); ``loops``
    gives it the candidate pairs ours registered.
    Returns (poses (n, 4, 4) world <- cloud, the pose graph).
    """
    import open3d as o3d
    reg = o3d.pipelines.registration
    coarse, fine = 15 * voxel, 1.5 * voxel
    clouds = []
    for p in points:
        c = o3d_cloud(p, voxel)
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
            radius=2 * voxel, max_nn=30))
        clouds.append(c)

    def pairwise(source, target):
        est = reg.TransformationEstimationPointToPlane()
        icp = reg.registration_icp(clouds[source], clouds[target], coarse,
                                   np.eye(4), est)
        icp = reg.registration_icp(clouds[source], clouds[target], fine,
                                   icp.transformation, est)
        info = reg.get_information_matrix_from_point_clouds(
            clouds[source], clouds[target], fine, icp.transformation)
        return icp.transformation, info

    graph = reg.PoseGraph()
    odom = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(odom))
    for k in range(len(clouds) - 1):
        t, info = pairwise(k, k + 1)        # maps cloud k into cloud k + 1
        odom = t @ odom
        graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(odom)))
        graph.edges.append(reg.PoseGraphEdge(k, k + 1, t, info,
                                             uncertain=False))
    for pair in loops:
        i, j = sorted(int(k) for k in pair)
        t, info = pairwise(i, j)
        graph.edges.append(reg.PoseGraphEdge(i, j, t, info, uncertain=True))
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=fine, edge_prune_threshold=0.25,
        reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph,
                                reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(),
                                option)
    return np.array([n.pose for n in graph.nodes]), graph
