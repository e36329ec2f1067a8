"""
The worlds of simulated drives: a town of street blocks, and a tunnel.

* ``street_world``: a grid of blocks with streets between them; ground
  that undulates (a few long sinusoids, tens of centimetres) with
  centimetre roughness; building blocks along every street with gaps and
  an occasional tower on top; parked cars along the kerbs; poles; trees
  whose crowns are rough (a noisy sphere plus loose leaf triangles that
  rays pass between); facades with ledges and pilasters; street sides
  that are parks (trees and a hedge, no buildings); bins and benches;
  moving cars circling blocks in both directions, on
  the right-hand lane.  Routes: ``"block"`` (one block, each lap revisits
  the start) and ``"figure8"`` (around two neighbouring blocks, through
  the start twice a lap; left and right turns).
* ``tunnel_world``: a straight arched tunnel, featureless along its axis
  (the degenerate case for registration); route ``"tunnel"``.

The pieces (meshes, terrain, cars) are in world.py.
"""

from typing import List

import numpy as np

from lie_registration.clouds.paths import Path
from lie_registration.clouds.world import (CAR_SIZES, LABELS, Mesh,
                                           MovingCar, Terrain, World,
                                           WorldError, box, car_shape,
                                           crown, cylinder, ground)

# Street layout (m): setback of the facades from the street centreline,
# lane offset of moving cars, kerb offset of parked cars, poles, trees.
FACADE, LANE, KERB, POLE, TREE = 9.0, 3.5, 5.5, 7.0, 7.6
STOREY = 3.2               # storey height: facade ledges (m)
PARK = 0.15                # share of street sides that are parks
MARGIN = 50.0              # ground beyond the outer streets (m)
TURN_RADIUS = 12.0         # fillet radius of the routes (m)
CAR_TURN_RADIUS = 6.0


def _rectangle(x0, y0, x1, y1) -> np.ndarray:
    """Counter-clockwise corners, starting mid-way up the east side."""
    return np.array([(x1, 0.5 * (y0 + y1)), (x1, y1), (x0, y1), (x0, y0),
                     (x1, y0)])


def _street_row(rng, a, b, offset, normal, along, spacing, make) -> list:
    """Place objects every ``spacing`` (jittered) on a street side."""
    parts, s = [], a + rng.uniform(0, spacing)
    while s < b:
        parts.append(make(along * s + normal * offset, s))
        s += spacing * rng.uniform(0.6, 1.4)
    return parts


def _building(rng, centre, run, depth, height, yaw, front) -> List[Mesh]:
    """
    Return a building block: a box, an odd tower, facade relief.

    Relief on the street side (``front`` is the unit vector from the
    building towards the street): storey ledges (0.35 m deep) on half of
    the buildings, pilasters (vertical strips) every few metres on a
    third, so facades are not bare planes.
    """
    parts = [box((run, depth, height), centre, -0.5, yaw, "building")]
    if rng.random() < 0.25 and run > 10:
        parts.append(box((0.6 * run, 0.6 * depth, rng.uniform(3, 10)),
                         centre - front * 0.2 * depth, height - 0.5, yaw,
                         "building"))
    face = centre + front * depth / 2
    if rng.random() < 0.5:
        for z in np.arange(STOREY, height - 1.0, STOREY):
            parts.append(box((run, 0.7, 0.25), face, z, yaw, "building"))
    if rng.random() < 0.35:
        along = np.array([np.cos(yaw), np.sin(yaw)])
        for u in np.arange(-run / 2 + 0.5, run / 2, rng.uniform(3.0, 5.0)):
            parts.append(box((0.5, 0.4, height), face + along * u, -0.5, yaw,
                             "building"))
    return parts


def _street_side(rng, p0, p1, side: float, trees: bool) -> List[Mesh]:
    """Return the buildings (or a park), cars, poles, trees of a street side."""
    d = p1 - p0
    length = np.linalg.norm(d)
    along = d / length
    normal = side * np.array([-along[1], along[0]])
    yaw = np.arctan2(along[1], along[0])
    parts = []
    park = rng.random() < PARK
    s = FACADE + rng.uniform(0, 3)
    while not park and s < length - FACADE:             # buildings
        run = min(rng.uniform(8, 25), length - FACADE - s)
        depth, height = rng.uniform(8, 15), rng.choice([
            rng.uniform(4, 9), rng.uniform(9, 16), rng.uniform(16, 25)])
        centre = p0 + along * (s + run / 2) + normal * (
            FACADE + rng.uniform(0, 1.5) + depth / 2)
        parts += _building(rng, centre, run, depth, height, yaw, -normal)
        gap = rng.uniform(0, 5) if rng.random() > 0.15 else rng.uniform(10, 20)
        s += run + gap
    lo, hi = TURN_RADIUS + 2, length - TURN_RADIUS - 2
    for w in _street_row(rng, lo, hi, KERB, normal, along, 6.5,
                         lambda q, _: q):
        if rng.random() < 0.45:
            size = CAR_SIZES[rng.integers(len(CAR_SIZES))]
            parts.append(_car_at(size, p0 + w, yaw + rng.normal(0, .03),
                                 "parked_car"))
    for q in _street_row(rng, lo, hi, POLE, normal, along, 30.0,
                         lambda q, _: p0 + q):
        parts.append(cylinder(rng.uniform(0.08, 0.15), rng.uniform(5, 8), q,
                              -0.3, "pole"))
        if rng.random() < 0.4:                          # a bin or a bench
            parts.append(cylinder(0.3, 1.0, q + along * 1.5, -0.3,
                                  "furniture") if rng.random() < 0.5 else
                         box((1.8, 0.5, 0.8), q - along * 2.5 + normal * 0.5,
                             -0.3, yaw, "furniture"))
    if trees or park:
        for q in _street_row(rng, lo, hi, TREE, normal, along, 11.0,
                             lambda q, _: p0 + q):
            h, r = rng.uniform(2.2, 3.5), rng.uniform(1.5, 2.8)
            parts.append(cylinder(rng.uniform(0.12, 0.3), h + r * 0.5, q,
                                  -0.3, "vegetation"))
            parts.append(crown(np.r_[q, h + r], r, rng))
    if park:                                            # a hedge behind
        for u in np.arange(lo, hi, 1.2):
            parts.append(crown(np.r_[p0 + along * u + normal * (FACADE + 1),
                                     0.6], 0.8, rng, leaves=40))
    return parts


def _car_at(size, xy, yaw, label) -> Mesh:
    m = car_shape(*size, label=label)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Mesh(m.vertices @ rot.T + [xy[0], xy[1], 0.0], m.triangles,
                m.labels)


def street_world(seed: int = 0, blocks=(3, 3), block_size: float = 80.0,
                 moving_cars: int = 12, terrain_amplitude: float = 0.4
                 ) -> World:
    """
    Return a grid of ``blocks`` (nx, ny) city blocks, streets between them.

    Street centrelines at multiples of ``block_size`` (m), centred on the
    origin; the routes circle the middle block (``"block"``, west of the
    middle for an even nx) and that block and its east neighbour
    (``"figure8"``), starting at the middle of the block's east street,
    heading north.
    """
    nx, ny = (int(b) for b in blocks)
    if nx < 2 or ny < 1:
        raise WorldError(f"blocks must be at least (2, 1), got {blocks}")
    if not block_size >= 2 * (TURN_RADIUS + FACADE):
        raise WorldError(f"block_size must be >= {2 * (TURN_RADIUS + FACADE)}"
                         f" m, got {block_size}")
    rng = np.random.default_rng(seed)
    xs = (np.arange(nx + 1) - nx / 2) * block_size
    ys = (np.arange(ny + 1) - ny / 2) * block_size
    terrain = Terrain(rng, terrain_amplitude)
    parts = [ground(terrain, (xs[0] - MARGIN, ys[0] - MARGIN),
                    (xs[-1] + MARGIN, ys[-1] + MARGIN), rng)]
    streets = [((x, ys[0]), (x, ys[-1])) for x in xs] + \
              [((xs[0], y), (xs[-1], y)) for y in ys]
    for p0, p1 in streets:
        p0, p1 = np.array(p0), np.array(p1)
        d = (p1 - p0) / np.linalg.norm(p1 - p0)
        for a in range(len(xs) - 1 if d[0] else len(ys) - 1):
            q0 = p0 + d * a * block_size
            for side in (-1.0, 1.0):
                parts += _street_side(rng, q0, q0 + d * block_size, side,
                                      trees=rng.random() < 0.6)
    # The buildings stand on the terrain: shift each part to its height.
    for part in parts[1:]:
        c = part.vertices[:, :2].mean(axis=0)
        part.vertices[:, 2] += terrain.height(c[None])[0]
    shapes = [car_shape(*size) for size in CAR_SIZES]
    i, j = (nx - 1) // 2, (ny - 1) // 2
    mid = _rectangle(xs[i], ys[j], xs[i + 1], ys[j + 1])
    # Figure eight: the middle block counter-clockwise, then on through the
    # start and around its east neighbour clockwise.
    eight = np.vstack([mid, [(xs[i + 1], ys[j + 1]), (xs[i + 2], ys[j + 1]),
                             (xs[i + 2], ys[j]), (xs[i + 1], ys[j])]])
    routes = {"block": Path(mid, TURN_RADIUS),
              "figure8": Path(eight, TURN_RADIUS)}
    cars = []
    for k in range(moving_cars):
        bi, bj = rng.integers(nx), rng.integers(ny)
        ccw = rng.random() < 0.5
        off = LANE if ccw else -LANE           # drive on the right
        rect = _rectangle(xs[bi] - off, ys[bj] - off, xs[bi + 1] + off,
                          ys[bj + 1] + off)
        path = Path(rect if ccw else rect[::-1], CAR_TURN_RADIUS)
        cars.append(MovingCar(path, rng.uniform(5.0, 12.0),
                              rng.uniform(0, path.length),
                              int(rng.integers(len(shapes)))))
    return World(Mesh.concatenate(parts), terrain, shapes, cars, routes)


def tunnel_world(length: float = 300.0, width: float = 9.0,
                 wall_height: float = 3.0, features: int = 0,
                 seed: int = 0) -> World:
    """
    Return a straight tunnel along +x: flat floor, vertical walls, an arch.

    The cross-section is the same everywhere, so a scan constrains nothing
    along the axis (translation in x is unobservable); ``features`` boxes
    (wall niches) at random places along the walls break the symmetry.
    Route ``"tunnel"``: along the centreline from x = 10 m, open.
    """
    rng = np.random.default_rng(seed)
    half = width / 2
    arch = np.linspace(0.0, np.pi, 13)
    profile = np.vstack([[(half, 0.0)],
                         np.column_stack([half * np.cos(arch),
                                          wall_height + half * np.sin(arch)]),
                         [(-half, 0.0)]])                  # (y, z), open floor
    xs = np.arange(0.0, length + 1e-9, 5.0)
    m = len(profile)
    v = np.column_stack([np.repeat(xs, m), np.tile(profile, (len(xs), 1))])
    a = (np.arange(len(xs) - 1)[:, None] * m + np.arange(m)[None, :]).ravel()
    b = (np.arange(len(xs) - 1)[:, None] * m +
         (np.arange(m) + 1) % m)[None, :].reshape(-1)
    tri = np.vstack([np.stack([a, b, a + m], 1), np.stack([b, b + m, a + m],
                                                          1)])
    parts = [Mesh(v, tri.astype(np.int32),
                  np.full(len(tri), LABELS["wall"], np.uint8))]
    terrain = Terrain(rng, 0.0)
    parts.append(ground(terrain, (0.0, -half), (length, half), rng, 0.0))
    for _ in range(features):
        side = rng.choice([-1.0, 1.0])
        parts.append(box((1.5, 0.6, 2.0), (rng.uniform(10, length - 10),
                                           side * (half - 0.3)), 0.0, 0.0,
                         "wall"))
    route = Path([(10.0, 0.0), (length - 10.0, 0.0)], TURN_RADIUS,
                 closed=False)
    return World(Mesh.concatenate(parts), terrain,
                 [car_shape(*size) for size in CAR_SIZES], [],
                 {"tunnel": route})
