"""
Stacked symmetric 3x3 matrices in component-major form, vectorized.

A symmetric matrix is held as its 6 unique entries ``(xx, xy, xz, yy, yz,
zz)`` and N of them as a (6, N) array, vectors as (3, N): one numpy
operation then works on every point at once (no Python loop over points).
``inv_sym`` inverts by cofactors, ``sym_matvec`` multiplies, ``kron6``
maps ``vec(V)`` to the entries of ``R V R^T``; ``mahalanobis2`` is
``e^T V^-1 e`` for (M, 3) residuals and (M, 3, 3) covariances.
``eigenvalues3`` and ``smallest_eigenvector`` take (N, 3, 3) stacks: the
closed form of the characteristic cubic, without LAPACK's per-matrix cost.
"""

import numpy as np

Mat3 = np.ndarray     # (3, 3)
Vec3 = np.ndarray     # (3,)
Points = np.ndarray   # (N, 3)
Covs = np.ndarray     # (N, 3, 3)

# Rows of a row-major 3x3 matrix kept for a symmetric one: xx xy xz yy yz zz.
SYM6 = np.array([0, 1, 2, 4, 5, 8])


# From the 6 unique entries back to the 9 of the full matrix.
FULL9 = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])


def centroid(points: Points) -> Vec3:
    """
    Mean of (N, 3) points by pairwise summation over contiguous rows.

    As accurate as ``mean(axis=0)`` (identical below 8 points, which keeps
    the GPS example's digits) and 10x faster on large clouds.
    """
    return np.ascontiguousarray(points.T).sum(axis=1) / points.shape[0]


def kron6(r: Mat3) -> np.ndarray:
    """(6, 9) map vec(V) -> the 6 unique entries of vec(R V R^T)."""
    return np.kron(r, r)[SYM6]


def inv_sym(v6: np.ndarray):
    """
    Invert stacked symmetric 3x3 matrices given as (6, N) entries.

    Returns (W as (6, N), determinant (N,)), by cofactors.
    """
    a, b, c, d, e, f = v6
    ca = d * f - e * e
    cb = c * e - b * f
    cc = b * e - c * d
    det = a * ca + b * cb + c * cc
    inv_det = 1.0 / np.where(det > 0, det, 1.0)
    w = np.stack([ca, cb, cc, a * f - c * c, b * c - a * e, a * d - b * b])
    return w * inv_det, det


def mahalanobis2(residuals: Points, covs: Covs) -> np.ndarray:
    """
    Return ``e_a^T V_a^-1 e_a`` for (M, 3) residuals and (M, 3, 3) SPD V_a.

    Vectorized with the cofactor inverse; a singular V_a gives inf.
    """
    n = len(residuals)
    v6 = np.ascontiguousarray(np.asarray(covs).reshape(n, 9).T[SYM6])
    w6, det = inv_sym(v6)
    e = np.ascontiguousarray(np.asarray(residuals).T)
    d2 = np.einsum("ij,ij->j", e, sym_matvec(w6, e))
    return np.where(det > 0, d2, np.inf)


def sym_matvec(m6: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Stacked symmetric (6, N) times (3, N) vectors."""
    a, b, c, d, e, f = m6
    x0, x1, x2 = x
    return np.stack([a * x0 + b * x1 + c * x2,
                     b * x0 + d * x1 + e * x2,
                     c * x0 + e * x1 + f * x2])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (3, N) arrays (component-major)."""
    return np.stack([a[1] * b[2] - a[2] * b[1],
                     a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


_EYE = np.eye(3)


def _cubic(a: np.ndarray):
    """
    Return (q, p, phi) of stacked symmetric 3x3: ``l = q + 2 p cos(phi + 2 pi k / 3)``.

    The trigonometric solution of the characteristic cubic (k = 0 the
    largest eigenvalue, k = 1 the smallest).
    """
    q = np.trace(a, axis1=1, axis2=2) / 3.0
    off = a[:, 0, 1] ** 2 + a[:, 0, 2] ** 2 + a[:, 1, 2] ** 2
    diag = ((a[:, 0, 0] - q) ** 2 + (a[:, 1, 1] - q) ** 2
            + (a[:, 2, 2] - q) ** 2)
    p = np.sqrt((diag + 2.0 * off) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    b = (a - q[:, None, None] * _EYE) / safe[:, None, None]
    det = (b[:, 0, 0] * (b[:, 1, 1] * b[:, 2, 2] - b[:, 1, 2] * b[:, 1, 2])
           - b[:, 0, 1] * (b[:, 0, 1] * b[:, 2, 2] - b[:, 1, 2] * b[:, 0, 2])
           + b[:, 0, 2] * (b[:, 0, 1] * b[:, 1, 2] - b[:, 1, 1] * b[:, 0, 2]))
    return q, p, np.arccos(np.clip(det / 2.0, -1.0, 1.0)) / 3.0


def eigenvalues3(covs: np.ndarray) -> np.ndarray:
    """
    Return the (N, 3) eigenvalues of stacked symmetric 3x3, ascending.

    Closed form (``_cubic``), without LAPACK's per-matrix overhead
    (``np.linalg.eigvalsh`` is ten times slower on thousands of 3x3); at
    a double eigenvalue good to about 1e-8 of the largest.
    """
    q, p, phi = _cubic(covs)
    largest = q + 2.0 * p * np.cos(phi)
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return np.stack([smallest, 3.0 * q - largest - smallest, largest],
                    axis=1)


def smallest_eigenvector(covs: np.ndarray):
    """
    Return (unit eigenvector of the smallest eigenvalue, trace) per matrix.

    Vectorized closed form for symmetric 3x3: the smallest eigenvalue by
    the trigonometric solution of the characteristic cubic, the vector as
    the largest cross product of two rows of ``C - lambda I`` (which span
    the plane orthogonal to it).  Where the two smallest eigenvalues
    coincide (a line, or isotropic spread) any vector orthogonal to the
    dominant row is an eigenvector, and one such is returned.
    """
    a = covs
    q, p, phi = _cubic(a)
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    m = a - smallest[:, None, None] * _EYE
    rows = (m[:, 0], m[:, 1], m[:, 2])
    cands = np.stack([np.cross(rows[0], rows[1]), np.cross(rows[0], rows[2]),
                      np.cross(rows[1], rows[2])], axis=1)
    norms = np.linalg.norm(cands, axis=2)
    best = np.argmax(norms, axis=1)
    vec = cands[np.arange(len(a)), best]
    size = norms[np.arange(len(a)), best]
    scale = np.max(np.abs(m.reshape(-1, 9)), axis=1)
    weak = ~(size > 1e-10 * np.maximum(scale, 1e-300) ** 2)
    if np.any(weak):
        # rank(C - lambda I) <= 1: orthogonal to its dominant row.
        mw = m[weak]
        row = mw[np.arange(len(mw)), np.argmax(np.linalg.norm(mw, axis=2),
                                               axis=1)]
        helper = np.where(np.abs(row[:, :1]) < 0.9, [[1.0, 0.0, 0.0]],
                          [[0.0, 1.0, 0.0]])
        alt = np.cross(row, helper)
        alt_norm = np.linalg.norm(alt, axis=1)
        alt = np.where(alt_norm[:, None] > 0, alt, [[0.0, 0.0, 1.0]])
        vec[weak] = alt
    vec /= np.linalg.norm(vec, axis=1, keepdims=True)
    return vec, 3.0 * q
