"""
Invariant measurements between pairs of correspondences, and their graph.

TEASER++'s idea (Yang, Shi and Carlone 2020), written for per-point
covariances: for two correspondences ``i, j`` the differences
``a_ij = r_j - r_i`` (source) and ``b_ij = r'_j - r'_i`` (target) do not
depend on the translation (TIMs), and their lengths do not depend on the
rotation either: ``|b_ij| = s |a_ij|`` for two inliers, up to noise.  So

* ``log(|b_ij| / |a_ij|)`` is a vote for ``log s`` (``scale_votes``, per
  correspondence: an inlier sees all the other inliers agree on one scale,
  an outlier sees chance);
* at a given scale, ``|b_ij| - s |a_ij|`` within ``kappa sqrt(s^2 va_ij +
  vb_ij)`` decides whether ``i`` and ``j`` can both be inliers
  (``consistency_graph``).  ``va_ij = u^T (V_i + V_j) u`` is the variance of
  the source length along its own direction ``u = a_ij / |a_ij|`` (to first
  order the only component that changes a length), ``vb_ij`` likewise: an
  elongated covariance makes a pair along its long axis tolerant and a
  pair across it strict, which is how anisotropic noise decides here.

The inliers are then a clique of that graph (cliques.py).  The pair
measurements are held condensed (the upper triangle, i < j, row by row, as
scipy's pdist) and the graph as a dense (n, n) bool matrix; n stays at a
few thousand (robust.py samples larger problems).  The loops run compiled
(robust_kernels.py); the numpy code here is their twin.
"""

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
from scipy.spatial.distance import pdist

from lie_registration.estimation.robust_kernels import (COMPILED,
                                                        consistency_kernel,
                                                        log_votes_kernel,
                                                        pair_lengths_kernel,
                                                        vote_counts_kernel)
from lie_registration.estimation.sym3 import Covs, Points, SYM6

_MIN_LOG_TOLERANCE = 1e-9     # a vote's half-width is never below this


@dataclass
class PairInvariants:
    """
    The invariants of every pair i < j of n correspondences, condensed.

    ``la, lb`` (n (n-1) / 2,): source and target lengths ``|a_ij|,
    |b_ij|``; ``va, vb``: their variances along their own directions
    (None: zero covariances on that side); ``kappa``: the 1-D bound, a pair
    is consistent at scale s when ``|lb - s la| <= kappa sqrt(s^2 va +
    vb)``.
    """

    n: int
    la: np.ndarray
    lb: np.ndarray
    va: Optional[np.ndarray]
    vb: Optional[np.ndarray]
    kappa: float

    def variance(self, s: float) -> np.ndarray:
        """Return ``s^2 va + vb``: the variance of ``lb - s la``."""
        out = np.zeros_like(self.la)
        if self.va is not None:
            out += (s * s) * self.va
        if self.vb is not None:
            out += self.vb
        return out


def pair_invariants(source: Points, target: Points,
                    source_cov: Optional[Covs], target_cov: Optional[Covs],
                    kappa: float, compiled: bool = COMPILED
                    ) -> PairInvariants:
    """
    Compute the lengths and length variances of all pairs (see the module).

    :param source: (n, 3) source points; target likewise.
    :param source_cov: (n, 3, 3) covariances or None (zero).
    :param target_cov: likewise for the target.
    :param kappa: the 1-D consistency bound in standard deviations.
    :param compiled: use robust_kernels.pair_lengths_kernel (the numpy
        below is its twin).
    """
    n = len(source)
    src = np.ascontiguousarray(source - source.mean(axis=0))
    tgt = np.ascontiguousarray(target - target.mean(axis=0))
    if compiled:
        la, lb, va, vb = pair_lengths_kernel(src, tgt, _sym6(source_cov),
                                             _sym6(target_cov))
        return PairInvariants(n, la, lb, None if source_cov is None else va,
                              None if target_cov is None else vb,
                              float(kappa))
    la = pdist(src)
    lb = pdist(tgt)
    va = None if source_cov is None else length_variances(src, source_cov)
    vb = None if target_cov is None else length_variances(tgt, target_cov)
    return PairInvariants(n, la, lb, va, vb, float(kappa))


def length_variances(points: Points, covs: Covs) -> np.ndarray:
    """
    Return ``u_ij^T (V_i + V_j) u_ij``, ``u_ij = (x_j - x_i) / |x_j - x_i|``.

    Condensed (i < j).  With ``d = x_j - x_i``: ``d^T V_i d = x_j^T V_i x_j
    - 2 x_i^T V_i x_j + x_i^T V_i x_i``, (n, n) products of (n, 6) and
    (n, 3) factors, so no (n, n, 3, 3) array is formed.  ``points`` must be
    centred (the expansion loses digits far from the origin).  Zero for
    coincident points.
    """
    v = np.asarray(covs, dtype=float)
    x = np.asarray(points, dtype=float)
    v6 = np.stack([v[:, 0, 0], 2 * v[:, 0, 1], 2 * v[:, 0, 2], v[:, 1, 1],
                   2 * v[:, 1, 2], v[:, 2, 2]], axis=1)
    xq = np.stack([x[:, 0] * x[:, 0], x[:, 0] * x[:, 1], x[:, 0] * x[:, 2],
                   x[:, 1] * x[:, 1], x[:, 1] * x[:, 2], x[:, 2] * x[:, 2]],
                  axis=1)
    vx = np.einsum("nij,nj->ni", v, x)
    own = np.einsum("ni,ni->n", vx, x)
    q = v6 @ xq.T                      # x_j^T V_i x_j
    q -= 2.0 * (vx @ x.T)              # - 2 x_i^T V_i x_j
    q += own[:, None]                  # + x_i^T V_i x_i
    iu, ju = np.triu_indices(len(x), 1)
    both = q[iu, ju] + q[ju, iu]
    l2 = pdist(x, "sqeuclidean")
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(l2 > 0, both / l2, 0.0)
    return np.maximum(out, 0.0)


def _sym6(covs: Optional[Covs]) -> np.ndarray:
    """(n, 6) entries xx xy xz yy yz zz, or (0, 6) for None."""
    if covs is None:
        return np.zeros((0, 6))
    c = np.asarray(covs, dtype=float)
    return np.ascontiguousarray(c.reshape(len(c), 9)[:, SYM6])


def _kernel_array(v: Optional[np.ndarray]) -> np.ndarray:
    return np.zeros(0) if v is None else v


def consistency_graph(inv: PairInvariants, scale: float,
                      log_halfwidth: float = 0.0,
                      compiled: bool = COMPILED) -> np.ndarray:
    """
    Return the (n, n) bool adjacency: pairs consistent at this scale.

    ``|lb - s la| <= kappa sqrt(s^2 va + vb)``, widened by
    ``s la log_halfwidth`` so that any scale within ``exp(+-halfwidth)`` of
    ``scale`` counts (a scale candidate is known to a bin's width).
    Symmetric, no self-loops.  ``compiled``:
    robust_kernels.consistency_kernel, whose twin this is.
    """
    s = float(scale)
    if compiled:
        return consistency_kernel(inv.n, inv.la, inv.lb,
                                  _kernel_array(inv.va),
                                  _kernel_array(inv.vb), inv.kappa, s,
                                  float(log_halfwidth))
    bound = inv.kappa * np.sqrt(inv.variance(s))
    if log_halfwidth > 0:
        bound = bound + (s * log_halfwidth) * inv.la
    ok = np.abs(inv.lb - s * inv.la) <= bound
    adj = np.zeros((inv.n, inv.n), bool)
    iu, ju = np.triu_indices(inv.n, 1)
    adj[iu[ok], ju[ok]] = True
    adj[ju[ok], iu[ok]] = True
    return adj


@dataclass
class ScaleVotes:
    """Per-correspondence scale votes on a grid of log-scales."""

    grid: np.ndarray          # (nb,) log-scale at bin centres
    width: float              # bin width (log)
    best: np.ndarray          # (n,) largest number of agreeing partners
    mode: np.ndarray          # (n,) bin where that is reached


def scale_votes(inv: PairInvariants, max_tolerance: float = 0.5,
                max_bins: int = 400, compiled: bool = COMPILED
                ) -> Optional[ScaleVotes]:
    """
    Vote for log s: for each correspondence, how many partners agree where.

    Each pair votes for the interval ``log(lb/la) +- d`` with ``d =
    kappa sqrt(r^2 va + vb) / lb`` (r = lb / la: the tolerance at its own
    scale, in log units); pairs with ``d > max_tolerance`` abstain.  The
    intervals are accumulated per correspondence on a grid of at most
    ``max_bins`` bins over the central 99.8 % of the votes (interval starts
    +1, ends -1, then a cumulative sum), and each correspondence keeps its
    most agreed scale.  None when no pair votes.  ``compiled``:
    robust_kernels.log_votes_kernel and vote_counts_kernel (twins: the
    numpy below).
    """
    n = inv.n
    if compiled:
        ii, jj, lr, dd = log_votes_kernel(
            n, inv.la, inv.lb, _kernel_array(inv.va), _kernel_array(inv.vb),
            inv.kappa, float(max_tolerance))
    else:
        ii, jj, lr, dd = _log_votes(inv, max_tolerance)
    if not len(lr):
        return None
    dd = np.maximum(dd, _MIN_LOG_TOLERANCE)
    step = max(1, len(lr) // 20000)
    lo, hi = _quantiles(lr[::step], (0.001, 0.999))
    tol = _quantiles(dd[::step], (0.25,))[0]
    lo, hi = float(lo) - tol, float(hi) + tol
    width = max(tol / 2.0, (hi - lo) / max_bins, 1e-9)
    nb = int(np.ceil((hi - lo) / width)) + 1
    if compiled:
        counts = vote_counts_kernel(n, ii, jj, lr, dd, lo, width, nb)
    else:
        counts = _vote_counts(n, ii, jj, lr, dd, lo, width, nb)
    mode = counts.argmax(axis=1)
    best = counts[np.arange(n), mode]
    grid = lo + (np.arange(nb) + 0.5) * width
    return ScaleVotes(grid, width, best, mode)


def _quantiles(x: np.ndarray, qs) -> list:
    """Order statistics at fractions qs (np.partition, no interpolation)."""
    k = [min(len(x) - 1, int(q * (len(x) - 1))) for q in qs]
    part = np.partition(x, k)
    return [float(part[i]) for i in k]


def _log_votes(inv: PairInvariants, max_tolerance: float):
    """Numpy twin of robust_kernels.log_votes_kernel."""
    iu, ju = np.triu_indices(inv.n, 1)
    ok = (inv.la > 0) & (inv.lb > 0)
    la, lb = inv.la[ok], inv.lb[ok]
    r = lb / la
    var = np.zeros_like(la)
    if inv.va is not None:
        var += r * r * inv.va[ok]
    if inv.vb is not None:
        var += inv.vb[ok]
    d = inv.kappa * np.sqrt(var) / lb
    vote = d <= max_tolerance
    return iu[ok][vote], ju[ok][vote], np.log(r[vote]), d[vote]


def _vote_counts(n, ii, jj, lr, dd, lo, width, nb) -> np.ndarray:
    """Numpy twin of robust_kernels.vote_counts_kernel."""
    start = np.clip(np.floor((lr - dd - lo) / width), 0, nb).astype(np.int64)
    stop = np.clip(np.floor((lr + dd - lo) / width) + 1, 0,
                   nb).astype(np.int64)
    size = n * (nb + 1)
    up = (np.bincount(ii * (nb + 1) + start, minlength=size)
          + np.bincount(jj * (nb + 1) + start, minlength=size))
    down = (np.bincount(ii * (nb + 1) + stop, minlength=size)
            + np.bincount(jj * (nb + 1) + stop, minlength=size))
    counts = (up - down).reshape(n, nb + 1).astype(np.int32)
    return np.cumsum(counts, axis=1, dtype=np.int32)[:, :nb]


def scale_candidates(votes: ScaleVotes, top: int = 32,
                     separation: float = 0.0) -> List[Tuple[float, float]]:
    """
    Return candidate scales ``(log s, support)``, best first.

    The ``top`` correspondences with the most agreeing partners each
    propose their mode; proposals closer than ``separation`` (log, at least
    two bins) merge and their supports (the partners' counts) add up.
    """
    order = np.argsort(-votes.best, kind="stable")[:top]
    props = votes.grid[votes.mode[order]]
    support = votes.best[order].astype(float)
    sep = max(separation, 2.0 * votes.width)
    out: List[Tuple[float, float]] = []
    for k in np.argsort(-support, kind="stable"):
        x = float(props[k])
        for m, (y, sup) in enumerate(out):
            if abs(x - y) <= sep:
                out[m] = (y, sup + float(support[k]))
                break
        else:
            out.append((x, float(support[k])))
    out.sort(key=lambda c: -c[1])
    return out
