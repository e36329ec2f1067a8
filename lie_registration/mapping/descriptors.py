"""
Place descriptors of LiDAR scans: a scan context, vectorized.

A scan context (Kim and Kim, "Scan Context", IROS 2018) is a polar grid
around the sensor, RINGS rings out to MAX_RANGE by SECTORS sectors of
azimuth; each cell holds the largest height of the points in it, heights
taken above the scan's low percentile LOW_PERCENTILE (the ground near the
sensor), so the mount height does not matter, and 0 for an empty cell.
Two scans of one place taken with the sensor yawed by ``a`` have contexts
that agree after a circular shift of ``a / (2 pi / SECTORS)`` sectors.

* ``scan_context(points)``: the (RINGS, SECTORS) grid of one scan;
* ``ring_key(context)``: the fraction of occupied cells per ring, which
  does not change with yaw: the key a KD-tree searches (``candidates``);
* ``distance(a, b)``: one minus the mean cosine similarity of the columns
  occupied in both, at the best circular shift (all shifts at once, by
  FFT over the sectors), and the yaw that shift means.  0 for equal
  contexts, 1 for unrelated ones.

The sensor's z axis must point up (its frame's horizontal plane is the
grid's); points are in the sensor frame.
"""

from typing import List, Tuple

import numpy as np

RINGS = 20
SECTORS = 60
MAX_RANGE = 80.0               # m
LOW_PERCENTILE = 5.0
# At most this many nearest ring keys are compared in full.
RING_KEY_NEIGHBOURS = 10


def scan_context(points: np.ndarray, max_range: float = MAX_RANGE
                 ) -> np.ndarray:
    """Return the (RINGS, SECTORS) scan context of points (N, 3)."""
    p = np.asarray(points, dtype=float)
    out = np.zeros(RINGS * SECTORS)
    if len(p) == 0:
        return out.reshape(RINGS, SECTORS)
    r = np.hypot(p[:, 0], p[:, 1])
    keep = (r > 0) & (r < max_range)
    p, r = p[keep], r[keep]
    if len(p) == 0:
        return out.reshape(RINGS, SECTORS)
    h = p[:, 2] - np.percentile(p[:, 2], LOW_PERCENTILE)
    ring = np.minimum((r / max_range * RINGS).astype(np.int64), RINGS - 1)
    az = np.arctan2(p[:, 1], p[:, 0]) + np.pi          # [0, 2 pi]
    sector = np.minimum((az / (2 * np.pi) * SECTORS).astype(np.int64),
                        SECTORS - 1)
    np.maximum.at(out, ring * SECTORS + sector, np.maximum(h, 0.0))
    return out.reshape(RINGS, SECTORS)


def ring_key(context: np.ndarray) -> np.ndarray:
    """Return the yaw-invariant key: the occupied fraction of each ring."""
    return np.mean(np.asarray(context) > 0, axis=-1)


def _unit_columns(c: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(c, axis=0)
    return np.where(norm > 0, c / np.where(norm > 0, norm, 1.0), 0.0)


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """
    Return the scan-context distance of ``a`` to ``b`` at every shift.

    Entry k compares column c of ``a`` with column c + k of ``b``
    (circularly): ``1 - sum_c cos(a_c, b_{c+k}) / n_k`` with n_k the
    columns occupied in both; 1 where none is.
    """
    ua, ub = _unit_columns(a), _unit_columns(b)
    fa, fb = np.fft.rfft(ua, axis=1), np.fft.rfft(ub, axis=1)
    corr = np.fft.irfft(np.conj(fa) * fb, n=SECTORS, axis=1).sum(axis=0)
    ma = np.any(a > 0, axis=0).astype(float)
    mb = np.any(b > 0, axis=0).astype(float)
    both = np.fft.irfft(np.conj(np.fft.rfft(ma)) * np.fft.rfft(mb),
                        n=SECTORS)
    both = np.rint(both)
    return np.where(both > 0, 1.0 - corr / np.maximum(both, 1.0), 1.0)


def distance(a: np.ndarray, b: np.ndarray) -> Tuple[float, float]:
    """
    Return (distance, yaw) of the best shift between two contexts.

    ``yaw`` (rad) is the rotation about z that takes scan ``b``'s frame to
    scan ``a``'s: a point at azimuth phi in ``b`` is at phi + yaw in ``a``.
    """
    d = distances(a, b)
    k = int(np.argmin(d))
    shift = k if k <= SECTORS // 2 else k - SECTORS
    return float(d[k]), float(-shift * 2 * np.pi / SECTORS)


def candidates(contexts: List[np.ndarray], queries: List[int],
               pool: List[int], max_distance: float,
               neighbours: int = RING_KEY_NEIGHBOURS
               ) -> List[Tuple[int, int, float, float]]:
    """
    Return (query, match, distance, yaw) for each query's best place.

    Each query's context is compared with the ``neighbours`` contexts of
    ``pool`` whose ring keys are nearest (scipy's KD-tree), and the best
    one under ``max_distance`` is returned; the query itself is skipped.
    """
    from scipy.spatial import cKDTree
    pool = [int(p) for p in pool]
    if not pool:
        return []
    keys = np.array([ring_key(contexts[p]) for p in pool])
    tree = cKDTree(keys)
    k = min(neighbours + 1, len(pool))
    out = []
    for q in queries:
        _, idx = tree.query(ring_key(contexts[q]), k=k)
        best = None
        for m in np.atleast_1d(idx):
            m = pool[int(m)]
            if m == q:
                continue
            d, yaw = distance(contexts[m], contexts[q])
            if d < max_distance and (best is None or d < best[2]):
                best = (int(q), m, d, yaw)
        if best is not None:
            out.append(best)
    return out
