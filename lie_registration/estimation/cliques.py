"""
A large clique of a dense consistency graph: the mutually consistent pairs.

The inliers among correspondences form a clique of the consistency graph
(invariants.py); TEASER++ takes its maximum clique.  These graphs are
dense (a large fraction of all pairs is consistent), and on them the exact
maximum-clique searches of the graph libraries (python-igraph's
``largest_cliques``, networkit's ``MaximalCliques``), and even building
their graphs, cost far more than a robust estimate of N = 1000 pairs may
take.  So the clique is approximated here, on the dense boolean
adjacency, by two greedy procedures that each return a clique, and the
larger is kept:

* ``peel_clique``: remove the vertex of least degree until what remains
  is a clique (the degeneracy order, from which PMC's heuristic starts);
  one O(n) step per removed vertex;
* ``grow_clique``: from a seed of high degree, add the candidate with the
  most neighbours among the remaining candidates until none is left;
  O(n) per member plus O(n^2) in all to keep the candidate degrees (run
  when the peeled clique is small, where it is cheap).

A planted clique of inliers has higher degrees than the chance cliques of
outliers, which is what both follow.  Each has a compiled twin in
robust_kernels.py (``compiled=True``, the default where numba is present).
"""

from typing import Optional

import numpy as np

from lie_registration.estimation.robust_kernels import (COMPILED,
                                                        grow_kernel,
                                                        peel_kernel)

Adjacency = np.ndarray   # (n, n) bool, symmetric, no self-loops


def peel_clique(adj: Adjacency, alive: Optional[np.ndarray] = None,
                compiled: bool = COMPILED) -> np.ndarray:
    """
    Return a clique (sorted indices) by removing least-degree vertices.

    Stops when every remaining vertex is adjacent to all the others.
    ``alive`` (bool (n,)) restricts the start to a vertex subset.  Ties go
    to the lowest index (as in peel_kernel).
    """
    n = adj.shape[0]
    alive = np.ones(n, bool) if alive is None else np.array(alive, bool)
    if compiled:
        return np.flatnonzero(peel_kernel(adj, alive))
    rows = adj.astype(np.int32)
    deg = rows[:, alive].sum(axis=1)
    size = int(alive.sum())
    big = np.iinfo(np.int32).max
    while size > 1:
        masked = np.where(alive, deg, big)
        v = int(masked.argmin())
        if masked[v] >= size - 1:
            break
        alive[v] = False
        deg -= rows[v]
        size -= 1
    return np.flatnonzero(alive)


def grow_clique(adj: Adjacency, seed: int, compiled: bool = COMPILED
                ) -> np.ndarray:
    """
    Return a clique (sorted indices) grown greedily from ``seed``.

    The candidates are the common neighbours of the members; the next
    member is the candidate with the most neighbours among the candidates
    (lowest index on ties), their degrees kept up to date as candidates
    drop out.
    """
    if compiled:
        return np.flatnonzero(grow_kernel(adj, int(seed)))
    rows = adj.astype(np.int32)
    cand = adj[seed].copy()
    members = [int(seed)]
    deg = rows[:, cand].sum(axis=1)
    while cand.any():
        idx = np.flatnonzero(cand)
        u = int(idx[deg[idx].argmax()])
        members.append(u)
        dropped = cand & ~adj[u]
        dropped[u] = True
        cand &= ~dropped
        deg -= rows[dropped].sum(axis=0)
    return np.array(sorted(members))


def large_clique(adj: Adjacency, seeds: int = 8, compiled: bool = COMPILED
                 ) -> np.ndarray:
    """
    Return the larger of the peeled clique and cliques grown from seeds.

    Peeling first; when its clique is small (under a quarter of the
    vertices: many outliers, where growing is cheap and finds cliques that
    peeling can lose) also grow from the ``seeds`` vertices of highest
    degree (skipping seeds whose degree cannot beat the best so far).
    Indices sorted.
    """
    n = adj.shape[0]
    if n == 0:
        return np.zeros(0, int)
    best = peel_clique(adj, compiled=compiled)
    if 4 * len(best) >= n:
        return best
    deg = adj.sum(axis=1)
    for seed in np.argsort(-deg, kind="stable")[:seeds]:
        if deg[seed] + 1 <= len(best):
            break
        c = grow_clique(adj, int(seed), compiled=compiled)
        if len(c) > len(best):
            best = c
    return best


def is_clique(adj: Adjacency, members: np.ndarray) -> bool:
    """Return whether every two members are adjacent."""
    sub = adj[np.ix_(members, members)]
    return bool(sub.sum() == len(members) * (len(members) - 1))


def chance_clique_size(n: int, density: float) -> float:
    """
    Return the clique number of a random graph G(n, p): 2 log n / log(1/p).

    (Matula's leading term, plus one.)  A clique not clearly above it may
    be a coincidence of outliers rather than the inliers.
    """
    if n <= 1 or density <= 0:
        return 1.0
    if density >= 1:
        return float(n)
    return min(float(n), 2.0 * np.log(n) / np.log(1.0 / density) + 1.0)
