"""Voxel centroids moved onto the surface: the density-dependent shell."""

import numpy as np
import pytest

from lie_registration.clouds import meshes
from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.registration import surface
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.pipeline import register

R, SIGMA, VOXEL = 0.03, 0.003, 0.005
QUADRIC = (surface.MIN_QUADRIC, surface.POORLY_SPREAD, surface.RIDGE)


def _sphere(n, rng, sigma=SIGMA):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return R * d + sigma * rng.normal(size=(n, 3))


def _voxels(points, sigma=SIGMA):
    """Voxel means with their covariances sigma^2 I / n."""
    out, _, counts = Cloud(points).voxel_downsample(
        VOXEL, "mean", return_index=True, return_counts=True)
    covs = np.eye(3) * sigma ** 2 / counts[:, None, None]
    return out.points, covs, counts


def _radius(points, weights=None):
    return float(np.average(np.linalg.norm(points, axis=1), weights=weights))


def test_the_voxel_shell_depends_on_density_and_the_surface_not():
    """
    A denser cloud's centroids sit farther out; on the surface they do not.

    A denser cloud fills more off-surface voxels.  Moved onto the surface,
    both densities give the same radius (the mean of the points within
    RADIUS voxels, each centroid counting by its points: on a sphere of six
    voxels' radius that lies inside it).
    """
    rng = np.random.default_rng(0)
    raw, moved, points = {}, {}, {}
    for n in (2000, 8000):
        r0, r1, rp = [], [], []
        for _ in range(6):
            p = _sphere(n, rng)
            c, covs, counts = _voxels(p)
            m, _ = surface.surface_positions(c, covs, VOXEL, counts=counts)
            r0.append(_radius(c))
            r1.append(_radius(m))
            rp.append(_radius(p))
        raw[n], moved[n], points[n] = (np.mean(r) for r in (r0, r1, rp))
    assert raw[8000] - raw[2000] > 2e-4           # 0.7 % of the radius
    assert abs(moved[8000] - moved[2000]) < 0.2 * (raw[8000] - raw[2000])
    for n in (2000, 8000):
        assert points[n] - 2e-3 < moved[n] < points[n]


def test_a_noisy_plane_is_thinned_and_its_covariances_say_so():
    """
    A noisy plane's shell shrinks along its normal; its mean stays.

    Within reach of RADIUS voxels (the outer edge of a shell two voxels
    thick keeps part of its offset); centroids move along the plane's
    normal; covariances are kept.
    """
    rng = np.random.default_rng(1)
    p = np.c_[rng.uniform(0, 0.2, (20000, 2)), SIGMA * rng.normal(
        size=20000)]
    c, covs, counts = _voxels(p)
    m, out = surface.surface_positions(c, covs, VOXEL, counts=counts)
    assert np.std(m[:, 2]) < 0.8 * np.std(c[:, 2])
    assert abs(np.mean(m[:, 2])) < 3e-4
    step = m - c
    size = np.linalg.norm(step, axis=1)
    moved = size > 1e-6
    assert moved.mean() > 0.8
    assert np.median(np.abs(step[moved, 2]) / size[moved]) > 0.9
    assert out is covs or np.array_equal(out, covs)


def test_noiseless_points_lines_and_sparse_clouds_stay():
    """Clean planes, lines, few points, LiDAR-like noise: left as they are."""
    rng = np.random.default_rng(2)
    g = np.arange(0.0, 0.1, VOXEL)
    plane = np.array([[x, y, 0.0] for x in g for y in g])
    tiny = np.broadcast_to(np.eye(3) * 1e-12, (len(plane), 3, 3))
    m, _ = surface.surface_positions(plane, tiny, VOXEL)
    assert m is plane                       # no shell: left as it is
    line = np.c_[g, np.zeros((len(g), 2))]
    covs = np.broadcast_to(np.eye(3) * SIGMA ** 2, (len(g), 3, 3))
    m, out = surface.surface_positions(line, covs, VOXEL)
    np.testing.assert_array_equal(m, line)
    np.testing.assert_array_equal(out, covs)
    few = rng.normal(size=(4, 3))
    assert surface.surface_positions(few, covs[:4], VOXEL)[0] is few
    lidar = plane + 0.02 * VOXEL * rng.normal(size=plane.shape)
    covs = np.broadcast_to(np.eye(3) * (0.02 * VOXEL) ** 2,
                           (len(plane), 3, 3))
    m, _ = surface.surface_positions(lidar, covs, VOXEL)
    assert m is lidar
    # Voxel means come out of a numba kernel, whose float64 dtype may be
    # another object than numpy's own: still returned themselves (no new
    # tree).
    grid = Cloud(lidar).voxel_downsample(VOXEL / 4, "mean")
    assert surface.surface_positions(grid.points, covs[:len(grid)],
                                     VOXEL)[0] is grid.points
    assert surface.shell_thickness(
        lidar, NeighbourIndex(lidar), VOXEL) < surface.THIN * VOXEL


def _scan(views=6):
    mesh = meshes.mesh("object")
    centre = mesh.get_axis_aligned_bounding_box().get_center()
    out = []
    for k in range(views):
        az = 2 * np.pi * k / views
        eye = centre + 0.6 * np.array([np.cos(az), np.sin(az), 0.5])
        out.append(meshes.depth_view(mesh, meshes.look_at(eye, centre),
                                     width=400, height=300))
    return np.concatenate(out)


@pytest.mark.parametrize("scale, across", [(0.5, 60), (2.0, 60),
                                           (0.7, 30), (1.3, None)])
def test_scale_on_a_range_scan_subsampled_unevenly(scale, across):
    """
    Scale on a range scan subsampled 70 % and 50 %: within 0.15 %.

    The object seen from six places, independent subsamples, noise 1 % of
    the extent, a voxel of extent / ``across`` (None: the derived one,
    about extent / 40): the median of six scale errors
    (benchmarks/bench_trust.py measures the 0.1 % target on more runs).
    At the coarse voxels the noise's shell is a voxel thick and spreads the
    centroids of a neighbourhood widely along its normal: every such
    neighbourhood must move, or the denser cloud keeps more of its shell
    (surface.py); and the source is voxelized at the final scale.
    """
    points = _scan()
    ext = meshes.extent(meshes.mesh("object"))
    sigma = 0.01 * ext
    rng = np.random.default_rng(int(10 * scale))
    errors = []
    for _ in range(6):
        truth = meshes.similarity_at(rng, np.radians(10.0), 0.0, scale)
        a = points[rng.random(len(points)) < 0.7]
        b = points[rng.random(len(points)) < 0.5]
        src = truth.inverse().apply(a) + rng.normal(size=a.shape) * \
            sigma / scale
        tgt = b + rng.normal(size=b.shape) * sigma
        cfg = RegistrationConfig()
        if across:
            cfg.set("preprocess.voxel_size", ext / across)
        res = register(
            Cloud(src, np.broadcast_to(np.eye(3) * (sigma / scale) ** 2,
                                       (len(src), 3, 3))),
            Cloud(tgt, np.broadcast_to(np.eye(3) * sigma ** 2,
                                       (len(tgt), 3, 3))),
            cfg, initial="centroid")
        errors.append(res.estimate.scale / scale - 1.0)
    assert abs(np.median(errors)) < 0.0015, errors


def _box_surface(n, side, rng):
    """Points on the faces of the cube [0, side]^3, uniform by area."""
    p = rng.uniform(0.0, side, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = side * rng.integers(0, 2, n)
    return p


def test_creases_move_no_farther_than_their_noise_and_slabs_merge():
    """
    A cube at a coarse voxel keeps its size; a thin slab's faces merge.

    The cube is 8 voxels on a side, its noise a fiftieth of a voxel: nearly
    every neighbourhood straddles an edge.  Moved onto the planes fitted
    across the edges its centroids would round the cube by a fifth of a
    voxel, onto the quadrics by a fortieth; a crease moves at most its
    points' noise.  The two faces of a
    slab 0.6 voxel thick share their normal: both merge onto the mid-plane.
    """
    rng = np.random.default_rng(7)
    sigma = 0.02 * VOXEL
    p = _box_surface(30000, 8 * VOXEL, rng) + sigma * rng.normal(
        size=(30000, 3))
    c, covs, counts = _voxels(p, sigma)
    nbr, d2 = NeighbourIndex(c).knn(c, surface.K)
    args = (c, covs, counts, nbr, d2, (surface.RADIUS * VOXEL) ** 2,
            surface.MIN_NEIGHBOURS, 0.05)
    m, shell = surface.surface_positions_numpy(
        *args, surface.CREASE, (0.1 * VOXEL) ** 2, surface.COHERENT, QUADRIC)
    np.testing.assert_allclose(
        m, surface.surface_positions(c, covs, VOXEL, counts=counts)[0],
        rtol=0, atol=1e-12)
    centre = np.full(3, 4 * VOXEL)
    assert abs(_radius(c - centre) - _radius(m - centre)) < 0.02 * VOXEL
    assert shell.mean() < 0.5
    step = np.linalg.norm(m - c, axis=1)
    assert np.all(step[~shell] <= sigma * (1 + 1e-9))
    rounded = [_radius(c - centre) - _radius(surface.surface_positions_numpy(
        *args, np.inf, 0.0, surface.COHERENT, quadric)[0] - centre)
        for quadric in (None, QUADRIC)]
    assert rounded[0] > 0.15 * VOXEL and abs(rounded[1]) < 0.05 * VOXEL
    xy = rng.uniform(0.0, 40 * VOXEL, (40000, 2))
    z = 0.6 * VOXEL * rng.integers(0, 2, 40000) + sigma * rng.normal(
        size=40000)
    c, covs, counts = _voxels(np.c_[xy, z], sigma)
    m, _ = surface.surface_positions(c, covs, VOXEL, counts=counts)
    inner = np.all((c[:, :2] > 3 * VOXEL) & (c[:, :2] < 37 * VOXEL), axis=1)
    assert np.median(np.abs(c[inner, 2] - 0.3 * VOXEL)) > 0.2 * VOXEL
    assert np.median(np.abs(m[inner, 2] - 0.3 * VOXEL)) < 0.05 * VOXEL


def test_the_kernel_and_its_numpy_twin_agree():
    """Compiled and numpy surface positions: same points, same mask."""
    from lie_registration.registration import surface_kernels
    rng = np.random.default_rng(6)
    box = _box_surface(6000, 0.04, rng) + 0.1
    parts = [_voxels(_sphere(6000, rng)),
             _voxels(box + 1e-4 * rng.normal(size=box.shape), 1e-4)]
    c, covs, counts = (np.concatenate(x) for x in zip(*parts))
    a = rng.normal(size=(len(c), 3, 3)) * 1e-4
    covs = covs + np.einsum("nij,nkj->nik", a, a)       # anisotropic
    nbr, d2 = NeighbourIndex(c).knn(c, surface.K)
    args = (c, covs, counts.astype(float), nbr, d2,
            (surface.RADIUS * VOXEL) ** 2, surface.MIN_NEIGHBOURS, 0.05,
            surface.CREASE, (0.1 * VOXEL) ** 2, surface.COHERENT, QUADRIC)
    m1, s1 = surface_kernels.surface_positions(*args)
    m2, s2 = surface.surface_positions_numpy(*args)
    np.testing.assert_array_equal(s1, s2)
    assert 0.3 < s1.mean() < 0.95              # creases among them
    np.testing.assert_allclose(m1, m2, rtol=0, atol=1e-12)
    plane = surface_kernels.surface_positions(*args[:-1])[0]
    np.testing.assert_allclose(
        plane, surface.surface_positions_numpy(*args[:-1])[0], rtol=0,
        atol=1e-12)
    assert np.abs(plane - m1).max() > 0.1 * VOXEL     # the quadric's doing


def test_plane_spreads_and_the_numpy_twin_agree():
    """The shell's probe: planes' smallest spreads; lines and few dropped."""
    from lie_registration.registration import surface_kernels
    rng = np.random.default_rng(7)
    plane = np.c_[rng.uniform(0, 1, (800, 2)), 0.01 * rng.normal(size=800)]
    line = np.c_[np.linspace(5, 6, 200), np.zeros((200, 2))] + \
        1e-4 * rng.normal(size=(200, 3))
    lone = np.array([[50.0, 50.0, 50.0]])
    pts = np.concatenate([plane, line, lone])
    nbr, d2 = NeighbourIndex(pts).knn(pts, surface.K)
    args = (pts, nbr, d2, 0.1 ** 2, surface.MIN_NEIGHBOURS, 0.05)
    a = surface_kernels.plane_spreads(*args)
    b = surface.plane_spreads_numpy(*args)
    assert len(a) == len(b)
    assert 780 <= len(a) <= 800                # the plane's rows alone
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(np.sqrt(np.median(a)), 0.01, rtol=0.2)


def _moved_radius(n, radius, sigma, rng, quadric):
    """Mean radius of a sphere's voxel means moved onto the surface."""
    d = rng.normal(size=(n, 3))
    p = radius * d / np.linalg.norm(d, axis=1, keepdims=True) + \
        sigma * rng.normal(size=(n, 3))
    c, covs, counts = _voxels(p, max(sigma, 0.05 * VOXEL))
    nbr, d2 = NeighbourIndex(c).knn(c, surface.K)
    m, _ = surface.surface_positions_numpy(
        c, covs, counts.astype(float), nbr, d2,
        (surface.RADIUS * VOXEL) ** 2, surface.MIN_NEIGHBOURS, 0.05,
        surface.CREASE, (0.1 * VOXEL) ** 2, surface.COHERENT, quadric)
    return _radius(m)


@pytest.mark.parametrize("radius, sigma", [(4 * VOXEL, 0.0),
                                           (3 * VOXEL, 0.3 * VOXEL)])
def test_the_quadric_leaves_no_sag_on_a_sphere_a_few_voxels_round(radius,
                                                                  sigma):
    """
    Centroids land on a small sphere, not below it, at any density.

    A plane fitted to the centroids within RADIUS voxels lies below a
    sphere of R = 3-4 voxels by its neighbourhood's sag (about
    ``RADIUS^2 voxel^2 / (4 R)``, a third of a voxel and more): the
    shrinkage that, unequal in two clouds of different densities, biased
    the scale at coarse voxels.  The quadric's height has no sag to second
    order: within a sixtieth of a voxel of the sphere without noise, an
    eighth with noise 0.3 voxel, whether 4 or 16 points fall in a voxel.
    """
    rng = np.random.default_rng(11)
    n = int(3000 * (radius / (3 * VOXEL)) ** 2)
    tol = 0.125 * VOXEL if sigma else VOXEL / 60
    plane = _moved_radius(n, radius, sigma, rng, None)
    assert plane < radius - 0.25 * VOXEL
    fitted = [_moved_radius(k * n, radius, sigma, rng, QUADRIC)
              for k in (1, 4)]
    assert all(abs(r - radius) < tol for r in fitted), fitted
    assert abs(fitted[1] - fitted[0]) < 0.05 * VOXEL
