"""
Compiled kernels of the robust estimator (numba), each with a numpy twin.

The pruning stage works on all n (n - 1) / 2 pairs of correspondences; in
numpy that is ten passes over (n, n) arrays and a few greedy loops, about
300 ms at n = 1000 here, three times the budget.  These loops compiled
take a few ms.  Each kernel's numpy twin is named in its docstring
(invariants.py, cliques.py) and test/estimation/test_robust_kernels.py checks that the
two agree; ``COMPILED`` is False where numba is missing, and then the twins
run.  Compilation is cached on disk (``cache=True``); ``warm_up`` compiles
everything on a tiny problem (the node calls it at start).
"""

import numpy as np

try:
    import numba
except ImportError:          # pragma: no cover - numba is a dependency
    numba = None

COMPILED = numba is not None


def _jit(fn):
    if numba is None:        # pragma: no cover
        return fn
    return numba.njit(cache=True, nogil=True)(fn)


@_jit
def pair_lengths_kernel(src, tgt, vs6, vt6):
    """
    Lengths and length variances of every pair; twin: pair_invariants.

    ``src, tgt`` (n, 3) centred; ``vs6, vt6`` (n, 6) covariances as
    ``(xx, xy, xz, yy, yz, zz)`` or (0, 6) for none.  Returns (la, lb, va,
    vb), condensed over i < j (va, vb empty for none).
    """
    la, va = _lengths(src, vs6)
    lb, vb = _lengths(tgt, vt6)
    return la, lb, va, vb


@_jit
def _lengths(x, v):
    n = x.shape[0]
    m = n * (n - 1) // 2
    has = v.shape[0] == n
    out = np.empty(m)
    var = np.empty(m if has else 0)
    k = 0
    for i in range(n):
        for j in range(i + 1, n):
            d0 = x[j, 0] - x[i, 0]
            d1 = x[j, 1] - x[i, 1]
            d2 = x[j, 2] - x[i, 2]
            l2 = d0 * d0 + d1 * d1 + d2 * d2
            out[k] = np.sqrt(l2)
            if has:
                if l2 > 0.0:
                    q = (d0 * d0 * (v[i, 0] + v[j, 0])
                         + d1 * d1 * (v[i, 3] + v[j, 3])
                         + d2 * d2 * (v[i, 5] + v[j, 5])
                         + 2.0 * (d0 * d1 * (v[i, 1] + v[j, 1])
                                  + d0 * d2 * (v[i, 2] + v[j, 2])
                                  + d1 * d2 * (v[i, 4] + v[j, 4])))
                    var[k] = max(q / l2, 0.0)
                else:
                    var[k] = 0.0
            k += 1
    return out, var


@_jit
def log_votes_kernel(n, la, lb, va, vb, kappa, max_tolerance):
    """
    Per-pair log-scale and its tolerance; twin: invariants._log_votes.

    Returns (i, j, log(lb / la), d) of the pairs i < j that vote: both
    lengths positive and ``d = kappa sqrt(r^2 va + vb) / lb <=
    max_tolerance``.
    """
    m = la.shape[0]
    ii = np.empty(m, np.int64)
    jj = np.empty(m, np.int64)
    lr = np.empty(m)
    dd = np.empty(m)
    has_a = va.shape[0] == m
    has_b = vb.shape[0] == m
    k = 0
    c = 0
    for i in range(n):
        for j in range(i + 1, n):
            a = la[c]
            b = lb[c]
            if a > 0.0 and b > 0.0:
                r = b / a
                var = 0.0
                if has_a:
                    var += r * r * va[c]
                if has_b:
                    var += vb[c]
                d = kappa * np.sqrt(var) / b
                if d <= max_tolerance:
                    ii[k] = i
                    jj[k] = j
                    lr[k] = np.log(r)
                    dd[k] = d
                    k += 1
            c += 1
    return ii[:k], jj[:k], lr[:k], dd[:k]


@_jit
def vote_counts_kernel(n, ii, jj, lr, dd, lo, width, nb):
    """
    Interval stabbing counts per correspondence; twin: _vote_counts.

    Each pair adds +1 over the bins its interval ``lr +- dd`` covers, for
    both of its correspondences; returns (n, nb) counts.
    """
    counts = np.zeros((n, nb + 1), np.int32)
    for k in range(ii.shape[0]):
        start = int(np.floor((lr[k] - dd[k] - lo) / width))
        stop = int(np.floor((lr[k] + dd[k] - lo) / width)) + 1
        start = min(max(start, 0), nb)
        stop = min(max(stop, 0), nb)
        counts[ii[k], start] += 1
        counts[ii[k], stop] -= 1
        counts[jj[k], start] += 1
        counts[jj[k], stop] -= 1
    for v in range(n):
        acc = 0
        for b in range(nb):
            acc += counts[v, b]
            counts[v, b] = acc
    return counts[:, :nb]


@_jit
def consistency_kernel(n, la, lb, va, vb, kappa, s, log_halfwidth):
    """Boolean adjacency at scale s; twin: consistency_graph."""
    m = la.shape[0]
    adj = np.zeros((n, n), np.bool_)
    has_a = va.shape[0] == m
    has_b = vb.shape[0] == m
    widen = s * log_halfwidth
    c = 0
    for i in range(n):
        for j in range(i + 1, n):
            var = 0.0
            if has_a:
                var += s * s * va[c]
            if has_b:
                var += vb[c]
            bound = kappa * np.sqrt(var) + widen * la[c]
            if abs(lb[c] - s * la[c]) <= bound:
                adj[i, j] = True
                adj[j, i] = True
            c += 1
    return adj


@_jit
def peel_kernel(adj, alive):
    """Remove least-degree vertices until a clique remains; twin: peel."""
    n = adj.shape[0]
    alive = alive.copy()
    deg = np.zeros(n, np.int64)
    size = 0
    for i in range(n):
        if alive[i]:
            size += 1
            for j in range(n):
                if alive[j] and adj[i, j]:
                    deg[i] += 1
    while size > 1:
        v = -1
        low = n + 1
        for i in range(n):
            if alive[i] and deg[i] < low:
                low = deg[i]
                v = i
        if low >= size - 1:
            break
        alive[v] = False
        size -= 1
        for j in range(n):
            if alive[j] and adj[v, j]:
                deg[j] -= 1
    return alive


@_jit
def grow_kernel(adj, seed):
    """Grow a clique from seed by candidate degree; twin: grow_clique."""
    n = adj.shape[0]
    cand = adj[seed].copy()
    member = np.zeros(n, np.bool_)
    member[seed] = True
    deg = np.zeros(n, np.int64)
    for i in range(n):
        if cand[i]:
            for j in range(n):
                if cand[j] and adj[i, j]:
                    deg[i] += 1
    while True:
        u = -1
        best = -1
        for i in range(n):
            if cand[i] and deg[i] > best:
                best = deg[i]
                u = i
        if u < 0:
            break
        member[u] = True
        cand[u] = False
        for i in range(n):
            if adj[u, i]:
                continue
            if cand[i]:
                cand[i] = False
                for j in range(n):
                    if cand[j] and adj[i, j]:
                        deg[j] -= 1
        for j in range(n):
            if cand[j] and adj[u, j]:
                deg[j] -= 1
    return member


def warm_up() -> None:
    """Compile (or load from the disk cache) every kernel on a tiny input."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(6, 3))
    v6 = np.tile([1.0, 0.0, 0.0, 1.0, 0.0, 1.0], (6, 1))
    la, lb, va, vb = pair_lengths_kernel(x, x, v6, v6)
    pair_lengths_kernel(x, x, np.zeros((0, 6)), v6)
    ii, jj, lr, dd = log_votes_kernel(6, la, lb, va, vb, 3.0, 10.0)
    log_votes_kernel(6, la, lb, np.zeros(0), vb, 3.0, 10.0)
    vote_counts_kernel(6, ii, jj, lr, dd, -20.0, 1.0, 40)
    adj = consistency_kernel(6, la, lb, va, vb, 3.0, 1.0, 0.0)
    consistency_kernel(6, la, lb, np.zeros(0), vb, 3.0, 1.0, 0.0)
    peel_kernel(adj, np.ones(6, np.bool_))
    grow_kernel(adj, 0)
