"""
The pieces of simulated worlds: labelled meshes, terrain, cars.

A ``World`` is a static triangle mesh (float64 vertices, a label per
triangle, ``LABELS``), a ``Terrain`` (the smooth ground height and its
gradient, which the vehicles follow), the car shapes in their body frames,
the moving cars (each on its own ``Path`` at its own speed, so it is
somewhere else in every scan) and named routes for the sensor's vehicle.
The primitives (``box``, ``cylinder``, ``crown``, ``car_shape``,
``ground``) are numpy meshes built from Open3D's; streets.py composes
them into worlds.  Coordinates: x east, y north, z up, metres.
"""

from dataclasses import dataclass, field
from typing import Dict, List, Sequence

import numpy as np

from lie_registration.errors import LieRegistrationError
from lie_registration.clouds.paths import Path

LABELS = {"ground": 1, "building": 2, "parked_car": 3, "moving_car": 4,
          "pole": 5, "vegetation": 6, "wall": 7, "furniture": 8}
GROUND_CELL = 1.0          # ground grid spacing (m)
GROUND_ROUGHNESS = 0.015   # per-vertex height noise (m)


class WorldError(LieRegistrationError, ValueError):
    """A world's size or layout is out of range."""


@dataclass
class Mesh:
    """Triangles with a label each: vertices (V, 3), triangles (T, 3)."""

    vertices: np.ndarray
    triangles: np.ndarray
    labels: np.ndarray

    def planes(self):
        """
        Return each triangle's unit normal (T, 3) and offset ``n . a`` (T,).

        Computed once and kept; a degenerate triangle has a zero normal.
        """
        if getattr(self, "_planes", None) is None:
            a, b, c = (self.vertices[self.triangles[:, k]] for k in range(3))
            n = np.cross(b - a, c - a)
            norm = np.linalg.norm(n, axis=1, keepdims=True)
            n /= np.where(norm > 0, norm, 1.0)
            self._planes = (n, np.einsum("ij,ij->i", n, a))
        return self._planes

    @staticmethod
    def concatenate(parts: Sequence["Mesh"]) -> "Mesh":
        """Return one mesh holding all parts (triangle order kept)."""
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return Mesh(np.vstack([p.vertices for p in parts]),
                    np.vstack([p.triangles + o
                               for p, o in zip(parts, offsets)]
                              ).astype(np.int32),
                    np.concatenate([p.labels for p in parts]))


def _from_o3d(mesh, label: str, transform=None) -> Mesh:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if transform is not None:
        v = v @ transform[:3, :3].T + transform[:3, 3]
    tri = np.asarray(mesh.triangles, dtype=np.int32)
    return Mesh(v, tri, np.full(len(tri), LABELS[label], np.uint8))


def _placement(x, y, z, yaw=0.0) -> np.ndarray:
    m = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = x, y, z
    return m


def box(size, centre_xy, z0: float, yaw: float, label: str) -> Mesh:
    """Return a box of ``size`` (lx, ly, lz) standing at z0, turned by yaw."""
    import open3d as o3d
    lx, ly, lz = size
    m = o3d.geometry.TriangleMesh.create_box(lx, ly, lz)
    m.translate((-lx / 2, -ly / 2, 0.0))
    return _from_o3d(m, label, _placement(*centre_xy, z0, yaw))


def cylinder(radius: float, height: float, centre_xy, z0: float,
             label: str) -> Mesh:
    """Return a vertical closed cylinder standing at z0."""
    import open3d as o3d
    m = o3d.geometry.TriangleMesh.create_cylinder(radius, height, 12, 2)
    return _from_o3d(m, label, _placement(*centre_xy, z0 + height / 2))


def crown(centre, radius: float, rng: np.random.Generator,
          leaves: int = 200) -> Mesh:
    """
    Return rough foliage: a noisy sphere and loose leaf triangles.

    The sphere's vertices are moved radially by up to a third of the radius
    (a lumpy, non-smooth surface); ``leaves`` small triangles (0.1-0.4 m)
    are spread through a shell just outside it, so beams pass between them
    and return from different depths, as vegetation does.
    """
    import open3d as o3d
    s = o3d.geometry.TriangleMesh.create_sphere(1.0, 8)
    v = np.asarray(s.vertices)
    v = v * (radius * rng.uniform(0.7, 1.1, size=(len(v), 1)))
    core = Mesh(v + centre, np.asarray(s.triangles, dtype=np.int32),
                np.full(len(s.triangles), LABELS["vegetation"], np.uint8))
    d = rng.normal(size=(leaves, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    mid = centre + d * radius * rng.uniform(0.8, 1.3, size=(leaves, 1))
    corners = mid[:, None, :] + rng.normal(
        scale=rng.uniform(0.05, 0.2, size=(leaves, 1, 1)), size=(leaves, 3, 3))
    loose = Mesh(corners.reshape(-1, 3),
                 np.arange(3 * leaves, dtype=np.int32).reshape(-1, 3),
                 np.full(leaves, LABELS["vegetation"], np.uint8))
    return Mesh.concatenate([core, loose])


def car_shape(length: float, width: float, height: float,
              label: str = "moving_car") -> Mesh:
    """
    Return a car in its body frame: x forward, origin on the ground.

    A body from 0.2 m to 60 % of the height, a cabin above it set back a
    little, four wheels; rays pass under the body between the wheels.
    """
    body = 0.6 * height
    parts = [box((length, width, body - 0.2), (0.0, 0.0), 0.2, 0.0, label),
             box((0.55 * length, 0.9 * width, height - body),
                 (-0.05 * length, 0.0), body, 0.0, label)]
    for fx in (-0.32, 0.32):
        for fy in (-1.0, 1.0):
            parts.append(box((0.65, 0.25, 0.6),
                             (fx * length, fy * (width / 2 - 0.13)), 0.0,
                             0.0, label))
    return Mesh.concatenate(parts)


CAR_SIZES = ((4.5, 1.8, 1.5), (4.0, 1.7, 1.45), (5.0, 2.0, 1.9))


class Terrain:
    """
    Smooth ground height ``z(x, y) = sum_i a_i sin(k_i . (x, y) + phi_i)``.

    Amplitudes of a few decimetres over wavelengths of 60-250 m: slopes of
    about 1 %, which give the vehicles small pitch and roll.  ``gradient``
    is the exact derivative.  ``amplitude=0`` is flat.
    """

    def __init__(self, rng: np.random.Generator, amplitude: float = 0.4,
                 waves: int = 4):
        """Draw the waves."""
        length = rng.uniform(60.0, 250.0, waves)
        ang = rng.uniform(0.0, 2 * np.pi, waves)
        self.k = (2 * np.pi / length)[:, None] * np.stack(
            [np.cos(ang), np.sin(ang)], axis=1)
        self.a = amplitude * rng.uniform(0.3, 1.0, waves) / np.sqrt(waves)
        self.phase = rng.uniform(0.0, 2 * np.pi, waves)

    def height(self, xy) -> np.ndarray:
        """Return z at the points xy (n, 2)."""
        return np.sin(np.asarray(xy) @ self.k.T + self.phase) @ self.a

    def gradient(self, xy) -> np.ndarray:
        """Return (dz/dx, dz/dy) at the points xy (n, 2)."""
        return (np.cos(np.asarray(xy) @ self.k.T + self.phase)
                * self.a) @ self.k


def ground(terrain: Terrain, lo, hi, rng: np.random.Generator,
           roughness: float = GROUND_ROUGHNESS) -> Mesh:
    """Return the terrain as a grid mesh over [lo, hi] with rough vertices."""
    xs = np.arange(lo[0], hi[0] + GROUND_CELL / 2, GROUND_CELL)
    ys = np.arange(lo[1], hi[1] + GROUND_CELL / 2, GROUND_CELL)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
    z = terrain.height(xy) + rng.normal(scale=roughness, size=len(xy))
    nx, ny = len(xs), len(ys)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    quads = np.stack([a, a + ny, a + ny + 1, a + 1], axis=1)
    tri = np.vstack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return Mesh(np.column_stack([xy, z]), tri.astype(np.int32),
                np.full(len(tri), LABELS["ground"], np.uint8))


@dataclass
class MovingCar:
    """A car driving ``path`` at ``speed`` (m/s), at arc length phase at t=0."""

    path: Path
    speed: float
    phase: float
    shape: int

    def pose(self, terrain: Terrain, t) -> tuple:
        """Return (R (n, 3, 3), p (n, 3)): world_from_body at times t (s)."""
        xy, heading, _ = self.path.evaluate(self.phase + self.speed *
                                            np.asarray(t, dtype=np.float64))
        c, s = np.cos(heading), np.sin(heading)
        rot = np.zeros((len(xy), 3, 3))
        rot[:, 0, 0], rot[:, 0, 1] = c, -s
        rot[:, 1, 0], rot[:, 1, 1] = s, c
        rot[:, 2, 2] = 1.0
        return rot, np.column_stack([xy, terrain.height(xy)])


@dataclass
class World:
    """Static mesh, terrain, car shapes, moving cars and named routes."""

    static: Mesh
    terrain: Terrain
    car_shapes: List[Mesh]
    cars: List[MovingCar]
    routes: Dict[str, Path]
    _scenes: dict = field(default_factory=dict, repr=False)

    def scene(self, key="static"):
        """Return the RaycastingScene of the static mesh or a car shape."""
        if key not in self._scenes:
            import open3d as o3d
            mesh = self.static if key == "static" else self.car_shapes[key]
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
            self._scenes[key] = scene
        return self._scenes[key]
