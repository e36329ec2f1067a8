"""
Similarity from correspondences with outliers: prune, GNC, then ML.

``robust_similarity(source, target, source_cov, target_cov, *, model,
noise_bound)`` is for given pairs of which many may be wrong (feature
matches, GPS stations that moved, loop-closure candidates):

1. **Pruning** (TEASER++'s idea, invariants.py and cliques.py): the
   lengths of pair differences vote for the scale, correspondence by
   correspondence; at each candidate scale the pairs whose lengths agree
   within their covariances form a consistency graph, and a large clique
   of it is the set of mutually consistent correspondences.  The candidate
   with the largest clique wins.
2. **GNC-TLS** (gnc.py) on the clique, in the Mahalanobis metric of
   ``W_a = (s^2 R V_a R^T + V'_a)^-1``, then truncated least squares over
   all pairs (``r_a^2 <= c^2``), which recovers inliers the clique missed.
3. **ML on the inliers**: estimate_similarity with the full statistics;
   ``est.inliers`` says which pairs were used.

What counts as an inlier: ``e_a^T W_a e_a <= noise_bound^2``.  With
covariances (absolute, m^2) the default bound is the 99.9 % quantile of
chi-square with 3 d.o.f. (4.03 standard deviations); the pair test of step
1 is its 1-D counterpart.  Without covariances ``noise_bound`` is required
and is the largest distance ``|r' - (s R r + t)|`` of an inlier, in target
units, as TEASER++'s noise bound (the pair test is then ``2 noise_bound``).
A missing side, when the other is given, is noise-free.

An estimate whose inliers are no more than a chance clique of outliers
would be (cliques.chance_clique_size) is returned with ``degenerate=True``
and the reason; fewer than 3 consistent pairs raise TooFewInliersError.
"""

import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np
from scipy.stats import chi2

from lie_registration.estimation.checks import (as_covariances, as_points,
                                                check_model, check_pair,
                                                EstimationInputError)
from lie_registration.estimation.cliques import (chance_clique_size,
                                                 large_clique)
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.gnc import gnc_tls, Residuals, tls_refine
from lie_registration.estimation.threads import single_blas_thread
from lie_registration.estimation.invariants import (consistency_graph,
                                                    pair_invariants,
                                                    scale_candidates,
                                                    scale_votes)

DEFAULT_PROBABILITY = 0.999   # chi-square quantile of the default bound
# Voted scales tried before the whole grid is scanned (_cliques).
FIRST_CANDIDATES = 3


class TooFewInliersError(EstimationInputError):
    """Fewer mutually consistent pairs than the model needs."""


@dataclass
class RobustReport:
    """How the robust estimate was reached (for diagnostics, benchmarks)."""

    noise_bound: float = 0.0
    graph_size: int = 0               # correspondences in the graph
    candidates: List[float] = field(default_factory=list)   # scales tried
    scale: float = 1.0                # the winning candidate
    clique: int = 0                   # its clique size
    chance: float = 0.0               # a random clique's expected size
    scanned: bool = False             # whether the whole grid was scanned
    timing: Dict[str, float] = field(default_factory=dict)


def robust_similarity(source, target, source_cov=None, target_cov=None, *,
                      model: str = "similarity",
                      noise_bound: Optional[float] = None,
                      max_graph: int = 2000, seed: int = 0,
                      absolute_covariance: Optional[bool] = None,
                      ) -> SimilarityEstimate:
    """
    Estimate ``target ~ s R source + t`` from pairs with outliers.

    :param source: (N, 3) points r_a, N >= 3.
    :param target: (N, 3) corresponding points r'_a, some of them wrong.
    :param source_cov: (N, 3, 3) or (3, 3) covariances of the source
        points (absolute, m^2, unless noise_bound is given in their units);
        None: noise-free when target_cov is given.
    :param target_cov: likewise for the target points.
    :param model: "similarity", "rigid" or "rotation".
    :param noise_bound: the largest Mahalanobis distance
        ``sqrt(e^T W e)`` of an inlier (default 4.03, chi-square 99.9 %);
        without covariances, required, the largest residual length.
    :param max_graph: at most this many correspondences (a random sample)
        enter the consistency graph; every one takes part after it.
    :param seed: seed of that sample.
    :param absolute_covariance: report ``covariance_absolute = H^-1`` too;
        None: when covariances are given and noise_bound is not (the
        default bound takes them as absolute).
    :returns: SimilarityEstimate of the ML estimate on the inliers, with
        ``inliers`` (N,) bool.
    :raises EstimationInputError: malformed input (shapes, NaN, N < 3,
        coincident points, covariances not PSD, noise_bound missing or not
        positive); TooFewInliersError: fewer than 3 consistent pairs.
    """
    est, _ = robust_estimate(source, target, source_cov, target_cov,
                             model=model, noise_bound=noise_bound,
                             max_graph=max_graph, seed=seed,
                             absolute_covariance=absolute_covariance)
    return est


def robust_estimate(source, target, source_cov=None, target_cov=None, *,
                    model: str = "similarity",
                    noise_bound: Optional[float] = None,
                    max_graph: int = 2000, seed: int = 0,
                    absolute_covariance: Optional[bool] = None):
    """Return (estimate, RobustReport); see robust_similarity."""
    with single_blas_thread():
        return _robust_estimate(source, target, source_cov, target_cov,
                                model, noise_bound, max_graph, seed,
                                absolute_covariance)


def _robust_estimate(source, target, source_cov, target_cov, model,
                     noise_bound, max_graph, seed, absolute_covariance):
    t0 = time.perf_counter()
    check_model(model)
    src = as_points(source, "source")
    tgt = as_points(target, "target")
    check_pair(src, tgt)
    n = len(src)
    vs = as_covariances(source_cov, n, "source_cov")
    vt = as_covariances(target_cov, n, "target_cov")
    rep = RobustReport()
    if absolute_covariance is None:
        absolute_covariance = noise_bound is None and (
            vs is not None or vt is not None)
    c, kappa, vs, vt = _bounds(noise_bound, vs, vt, n)
    rep.noise_bound = c
    res = Residuals(src, tgt, vs, vt, model, c * c)

    # 1. pruning: scale candidates, consistency graph, clique
    graph = np.arange(n)
    if n > max_graph:
        rng = np.random.default_rng(seed)
        graph = np.sort(rng.choice(n, max_graph, replace=False))
    rep.graph_size = len(graph)
    inv = pair_invariants(src[graph], tgt[graph],
                          None if not vs.any() else vs[graph],
                          None if not vt.any() else vt[graph], kappa)
    rep.timing["invariants"] = time.perf_counter() - t0
    hypotheses = _cliques(inv, model, rep)
    rep.timing["pruning"] = time.perf_counter() - t0

    # 2. GNC-TLS on a clique, then TLS over all pairs; with several
    # hypotheses (none clearly above chance) the most inliers win.
    best = None
    why = f"no pairs are mutually consistent within noise_bound {c:.4g}"
    for members, scale, chance in hypotheses:
        clique = graph[members]
        if len(clique) < 3:
            why = (f"only {len(clique)} of {n} pairs are mutually "
                   f"consistent within noise_bound {c:.4g}: a {model} "
                   "needs 3")
            continue
        start = res.fit(clique, None)
        est, keep = gnc_tls(res, clique, start)
        inliers = np.zeros(n, bool)
        inliers[clique[keep]] = True
        if inliers.sum() < 3:
            why = (f"only {int(inliers.sum())} pairs of the consistent set "
                   f"of {len(clique)} fit one {model} within noise_bound "
                   f"{c:.4g}")
            continue
        est, inliers = tls_refine(res, est, inliers)
        if best is None or inliers.sum() > best[1].sum():
            best = (est, inliers)
            rep.scale, rep.clique, rep.chance = scale, len(clique), chance
    if best is None:
        raise TooFewInliersError(why)
    est, inliers = best
    rep.timing["gnc"] = time.perf_counter() - t0

    # 3. ML on the inliers, with the statistics
    idx = np.flatnonzero(inliers)
    final = res.fit(idx, est, statistics=True,
                    absolute=bool(absolute_covariance))
    final.inliers = inliers
    k = len(idx)
    final.stop_reason = (f"robust: {k} inliers of {n} (clique {rep.clique} "
                         f"at scale {rep.scale:.4g}, chance "
                         f"{rep.chance:.1f}); ML: {final.stop_reason}")
    if k <= rep.chance and not final.degenerate:
        final.degenerate = True
        final.degeneracy = (
            f"{k} inliers of {n}: no more than a chance set of mutually "
            f"consistent outliers would give ({rep.chance:.1f}); the "
            "estimate is not supported by the data")
    rep.timing["total"] = time.perf_counter() - t0
    return final, rep


def _bounds(noise_bound, vs, vt, n):
    """Return (c, kappa, source covs, target covs) with no None."""
    if noise_bound is not None:
        try:
            c = float(noise_bound)
        except (TypeError, ValueError):
            c = float("nan")
        if not (np.isfinite(c) and c > 0):
            raise EstimationInputError(
                f"noise_bound must be a positive number, got {noise_bound!r}")
    zeros = np.zeros((n, 3, 3))
    if vs is None and vt is None:
        if noise_bound is None:
            raise EstimationInputError(
                "noise_bound is needed when neither source_cov nor "
                "target_cov is given (the largest residual of an inlier, in "
                "target units)")
        # W = I: r = |e| <= c; a pair's lengths then agree within 2c.
        return c, np.sqrt(2.0) * c, zeros, np.broadcast_to(np.eye(3),
                                                           (n, 3, 3))
    if noise_bound is None:
        c = float(np.sqrt(chi2.ppf(DEFAULT_PROBABILITY, 3)))
    p = float(chi2.cdf(c * c, 3))
    kappa = float(np.sqrt(chi2.ppf(min(p, 1.0 - 1e-15), 1)))
    vs = zeros if vs is None else np.asarray(vs, dtype=float)
    vt = zeros if vt is None else np.asarray(vt, dtype=float)
    if vs.strides[0] == 0:
        vs = np.array(vs)
    if vt.strides[0] == 0:
        vt = np.array(vt)
    return c, kappa, vs, vt


def _cliques(inv, model, rep, keep: int = 3):
    """
    Return clique hypotheses [(graph indices, scale, chance size)].

    The FIRST_CANDIDATES best voted scales are tried in order; the first whose
    clique is clearly above chance (more than twice the clique number of
    the rest of the graph as a random graph) is the one hypothesis.
    Otherwise the whole scale grid is scanned and the ``keep`` largest
    cliques (at scales apart) are returned, largest first.
    """
    if model != "similarity":
        return [_evaluate(inv, 0.0, 0.0, rep)]
    votes = scale_votes(inv)
    if votes is None:
        # no pair is long enough to vote: the spread ratio as the one guess
        ratio = np.sqrt(np.sum(inv.lb ** 2) / max(np.sum(inv.la ** 2),
                                                  1e-300))
        return [_evaluate(inv, float(np.log(ratio)), 0.5, rep)]
    found = []
    for log_s, _ in scale_candidates(votes)[:FIRST_CANDIDATES]:
        found.append(_evaluate(inv, log_s, votes.width, rep))
        if len(found[-1][0]) > 2.0 * found[-1][2]:
            return found[-1:]
    # Not clearly above chance: scan every scale of the grid (points two
    # bins apart, each widened by a bin, cover every scale).
    rep.scanned = True
    found += [_evaluate(inv, float(log_s), votes.width, rep)
              for log_s in votes.grid[::2]]
    found.sort(key=lambda h: -len(h[0]))
    out = []
    for h in found:
        if all(abs(np.log(h[1] / o[1])) > 2 * votes.width for o in out):
            out.append(h)
        if len(out) == keep:
            break
    return out


def _evaluate(inv, log_s, halfwidth, rep):
    """Return (clique, scale, chance size of the rest) at one scale."""
    s = float(np.exp(log_s))
    adj = consistency_graph(inv, s, halfwidth)
    clique = large_clique(adj)
    # Edges among the vertices outside the clique (each counted twice):
    # all, less those at the clique's vertices, plus the clique's own.
    deg = adj.sum(axis=1)
    k = len(clique)
    m = inv.n - k
    rest2 = float(deg.sum()) - 2.0 * float(deg[clique].sum()) + k * (k - 1)
    density = rest2 / max(m * (m - 1), 1)
    rep.candidates.append(s)
    return clique, s, chance_clique_size(m, density)
