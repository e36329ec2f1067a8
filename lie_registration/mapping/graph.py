"""
A pose graph of registrations, optimized by GTSAM.

Nodes are clouds; node i's pose ``X_i`` is ``map <- cloud_i``.  An edge is
a registration ``S_i_j`` (``target`` i, ``source`` j: it maps cloud j into
cloud i's frame) with its covariance of ``(w, t, s)``; it says
``X_j = X_i S_i_j``, a BetweenFactorPose3 (``model="rigid"``) or a
BetweenFactorSimilarity3 (``"similarity"``, for clouds whose scale drifts)
whose noise model is that covariance in GTSAM's tangent (tangent.py).
In a rigid graph each drive (a part joined by odometry edges) has an
unknown drift (a rotation per metre and a stretch) that its odometry edges
share, with a zero-mean prior (drift.py): the part of the odometry's error
that grows with the path, which independent edges cannot hold.
Edges are of two kinds: ``"odometry"`` (consecutive clouds of a sequence,
trusted) and ``"loop"`` (closures, which may be wrong).

``optimize`` anchors the first node of each connected part of the graph
at its initial pose (a prior of ANCHOR_SIGMA), then

0. gate: a loop edge that disagrees with the odometry alone by metres and
   by many standard deviations is dropped (``gate``): it would bend the
   graph before the robust step could weigh it;
1. robust step: GTSAM's graduated non-convexity (GncLMOptimizer, truncated
   least squares) with the odometry edges and anchors as known inliers; a
   loop edge whose whitened error stays beyond the chi-square quantile
   CLOSURE_PROBABILITY at the solution gets weight 0;
2. the inliers alone, Gaussian, by Levenberg-Marquardt from the robust
   solution, and ``gtsam.Marginals`` of that graph: the pose covariances
   (relative to the anchor) in our convention.

The covariances after step 2 are the Gaussian posterior of the kept edges;
a robust kernel's reweighted information would make them depend on the
kernel's tuning instead.  ``write_g2o`` / ``read_g2o`` store the graph of
an SE(3) map through gtsam.writeG2o / readG2o (g2o has no Sim(3) edge in
GTSAM's writer).
"""

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np

from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.mapping import drift, tangent
from lie_registration.mapping.tangent import GraphInputError

KINDS = ("odometry", "loop")
# Sigma (rad, m, log scale) of the prior that fixes each part's gauge.
ANCHOR_SIGMA = 1e-6
# A loop edge is an outlier when its error exceeds this chi-square quantile.
CLOSURE_PROBABILITY = 0.999
# The odometry gate (PoseGraph.gate): chi-square tail and metres.
GATE_TAIL = 1e-6
GATE_METRES = 1.0
# Smallest eigenvalue of an edge covariance relative to its largest (an
# edge the registration reports as exact would otherwise be singular).
MIN_EIGEN_RATIO = 1e-12


@dataclass
class Edge:
    """A registration S_target_source between two nodes (module doc)."""

    target: int
    source: int
    measurement: SimilarityEstimate
    kind: str = "odometry"


@dataclass
class GraphSolution:
    """Optimized poses with their marginal covariances, and the verdicts."""

    poses: List[SimilarityEstimate]        # map <- node, covariance (w,t,s)
    inlier: np.ndarray                     # (edges,) bool: kept edges
    anchors: List[int]                     # the node fixed in each part
    error_final: float                     # 1/2 chi-square, kept edges
    iterations: int
    redundancy: int = 0                    # kept equations - unknowns
    drift: dict = field(default_factory=dict)  # drive's node -> (w, s)

    @property
    def variance_factor(self) -> float:
        """
        Return chi-square / redundancy of the kept edges (nan without).

        The a-posteriori variance of unit weight: near 1 when the edges'
        covariances fit their misclosures, above 1 when they are too
        small.
        """
        if self.redundancy <= 0:
            return float("nan")
        return 2.0 * self.error_final / self.redundancy


@dataclass
class PoseGraph:
    """Nodes (initial poses) and edges; ``optimize`` solves it."""

    model: str = "rigid"
    nodes: List[SimilarityEstimate] = field(default_factory=list)
    edges: List[Edge] = field(default_factory=list)

    def __post_init__(self):
        """Check the model."""
        tangent.dof(self.model)

    def add_node(self, initial: SimilarityEstimate) -> int:
        """Add a node at an initial pose (map <- cloud); return its index."""
        self.nodes.append(bare(initial))
        return len(self.nodes) - 1

    def add_edge(self, target: int, source: int,
                 measurement: SimilarityEstimate, kind: str = "odometry"
                 ) -> Edge:
        """Add the registration S_target_source (with its covariance)."""
        if kind not in KINDS:
            raise GraphInputError(f"edge kind must be one of {KINDS}, got "
                                  f"{kind!r}")
        n = len(self.nodes)
        if not (0 <= target < n and 0 <= source < n) or target == source:
            raise GraphInputError(f"edge {target} <- {source}: nodes must be "
                                  f"two different indices in [0, {n})")
        tangent.covariance_to_gtsam(measurement, model=self.model)  # checks
        edge = Edge(int(target), int(source), measurement, kind)
        self.edges.append(edge)
        return edge

    # -- GTSAM -------------------------------------------------------------
    def noise_model(self, edge: Edge):
        """Return the edge's Gaussian noise model in GTSAM's tangent."""
        import gtsam
        c = tangent.covariance_to_gtsam(edge.measurement, model=self.model)
        w, v = np.linalg.eigh(c)
        floor = max(float(w.max()), 1e-30) * MIN_EIGEN_RATIO
        c = (v * np.maximum(w, floor)) @ v.T
        return gtsam.noiseModel.Gaussian.Covariance(tangent.symmetric(c))

    def factor_graph(self, edges: Optional[List[Edge]] = None,
                     anchors: Optional[List[int]] = None,
                     drifts: bool = True):
        """
        Return (NonlinearFactorGraph, the nodes' Values) of edges, anchors.

        ``drifts``: odometry edges of a rigid graph share their drive's
        drift (drift.py; a Vector per drive, keyed drift.key(first node of
        the drive), whose values _with_drifts adds); without, every edge is
        a BetweenFactor.
        """
        import gtsam
        rigid = self.model == "rigid"
        between = (gtsam.BetweenFactorPose3 if rigid
                   else gtsam.BetweenFactorSimilarity3)
        prior = gtsam.PriorFactorPose3 if rigid else \
            gtsam.PriorFactorSimilarity3
        edges = self.edges if edges is None else edges
        drive = self.drives(edges) if rigid and drifts else None
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for e in edges:
            z = tangent.to_gtsam(e.measurement, self.model)
            if drive is None or e.kind != "odometry":
                graph.add(between(e.target, e.source, z,
                                  self.noise_model(e)))
                continue
            part = int(drive[e.target])
            graph.add(drift.biased_between(e.target, e.source, part, z,
                                           self.noise_model(e)))
        # After the edges: factor k is edge k (GNC's weights).
        for part in sorted({int(drive[e.target]) for e in edges
                            if drive is not None and e.kind == "odometry"}):
            graph.add(drift.prior(part))
        sigma = gtsam.noiseModel.Isotropic.Sigma(tangent.dof(self.model),
                                                 ANCHOR_SIGMA)
        for a in anchors or []:
            graph.add(prior(a, tangent.to_gtsam(self.nodes[a], self.model),
                            sigma))
        for i, node in enumerate(self.nodes):
            values.insert(i, tangent.to_gtsam(node, self.model))
        return graph, values

    def drives(self, edges: Optional[List[Edge]] = None) -> np.ndarray:
        """Return each node's drive: the first node joined by odometry."""
        odo = [e for e in (self.edges if edges is None else edges)
               if e.kind == "odometry"]
        label = self.parts(odo)
        _, first = np.unique(label, return_index=True)
        return first[label]

    def parts(self, edges: Optional[List[Edge]] = None) -> np.ndarray:
        """Return the connected part (a label) of each node, by ``edges``."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        edges = self.edges if edges is None else edges
        n = len(self.nodes)
        rows = [e.target for e in edges]
        cols = [e.source for e in edges]
        adj = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
        return connected_components(adj, directed=False)[1]

    def anchors(self, edges: Optional[List[Edge]] = None) -> List[int]:
        """Return the first node of each connected part of the graph."""
        _, first = np.unique(self.parts(edges), return_index=True)
        return sorted(int(i) for i in first)

    def gate(self) -> np.ndarray:
        """
        Return, per edge, whether it agrees with the odometry (loops only).

        A loop edge i <- j is compared with the odometry alone: its
        misclosure ``r = Log(Z^-1 X_i^-1 X_j)`` at the odometry's poses
        against ``S = C_Z + H C_ij H^T`` (C_ij the joint marginal of the two
        nodes in the odometry-only graph, ``H = [-Ad(h^-1), I]`` the
        Jacobian of ``h = X_i^-1 X_j``).  It fails when d^2 exceeds the
        chi-square quantile 1 - GATE_TAIL *and* its translation misclosure
        exceeds GATE_METRES: a wrong closure metres off, which would bend
        the graph before the robust step could weigh it.  Edges between
        parts the odometry does not join pass.
        """
        import gtsam
        from scipy.stats import chi2
        keep = np.ones(len(self.edges), bool)
        odo = [e for e in self.edges if e.kind == "odometry"]
        loops = [k for k, e in enumerate(self.edges) if e.kind == "loop"]
        part = self.parts(odo)
        loops = [k for k in loops
                 if part[self.edges[k].target] == part[self.edges[k].source]]
        if not loops:
            return keep
        graph, values = self.factor_graph(odo, self.anchors(odo),
                                          drifts=False)
        marg = gtsam.Marginals(graph, values)
        d = tangent.dof(self.model)
        bound = chi2.isf(GATE_TAIL, d)
        for k in loops:
            e = self.edges[k]
            xi, xj = (values.atPose3(n) if self.model == "rigid"
                      else values.atSimilarity3(n)
                      for n in (e.target, e.source))
            h = xi.between(xj)
            z = tangent.to_gtsam(e.measurement, self.model)
            r = z.localCoordinates(h)
            jac = np.hstack([-h.inverse().AdjointMap(), np.eye(d)])
            keys = gtsam.KeyVector([e.target, e.source])
            cij = marg.jointMarginalCovariance(keys).fullMatrix()
            s = tangent.covariance_to_gtsam(e.measurement, model=self.model) \
                + jac @ cij @ jac.T
            d2 = float(r @ np.linalg.solve(s, r))
            metres = float(np.linalg.norm(z.transformFrom(np.zeros(3))
                                          - h.transformFrom(np.zeros(3))))
            keep[k] = d2 <= bound or metres <= GATE_METRES
        return keep

    def optimize(self, robust: bool = True,
                 marginals: bool = True) -> GraphSolution:
        """Solve the graph (module docstring); the nodes are unchanged."""
        import gtsam
        if not self.nodes:
            raise GraphInputError("the pose graph has no nodes")
        anchors = self.anchors()
        values = self._with_drifts(None)
        inlier = self.gate() if robust else np.ones(len(self.edges), bool)
        iterations = 0
        loops = [k for k, e in enumerate(self.edges)
                 if e.kind == "loop" and inlier[k]]
        if robust and loops:
            gated = [e for e, ok in zip(self.edges, inlier) if ok]
            # GNC clones its factors (a CustomFactor cannot be): the
            # drifts, a prior's width apart from zero, wait for step 2.
            graph, _ = self.factor_graph(gated, anchors, drifts=False)
            loops = [k for k, e in enumerate(gated) if e.kind == "loop"]
            params = gtsam.GncLMParams()
            params.setLossType(gtsam.GncLossType.TLS)
            known = [k for k in range(graph.size()) if k not in set(loops)]
            params.setKnownInliers(known)
            gnc = gtsam.GncLMOptimizer(graph, values, params)
            gnc.setInlierCostThresholdsAtProbability(CLOSURE_PROBABILITY)
            values = self._with_drifts(gnc.optimize())
            weights = np.asarray(gnc.getWeights())
            kept = np.flatnonzero(inlier)
            inlier[kept[loops]] = weights[loops] > 0.5
        kept = [e for e, ok in zip(self.edges, inlier) if ok]
        graph, _ = self.factor_graph(kept, anchors)
        lm = gtsam.LevenbergMarquardtOptimizer(
            graph, values, gtsam.LevenbergMarquardtParams())
        values = lm.optimize()
        iterations += lm.iterations()
        covs = None
        if marginals:
            m = gtsam.Marginals(graph, values)
            covs = [m.marginalCovariance(i) for i in range(len(self.nodes))]
        poses = []
        for i in range(len(self.nodes)):
            value = (values.atPose3(i) if self.model == "rigid"
                     else values.atSimilarity3(i))
            poses.append(tangent.from_gtsam(
                value, None if covs is None else covs[i]))
        d = tangent.dof(self.model)
        redundancy = d * (len(kept) - len(self.nodes) + len(anchors))
        rates = {int(p): np.asarray(values.atVector(drift.key(p)))
                 for p in np.unique(self.drives(kept))
                 if values.exists(drift.key(p))}
        return GraphSolution(poses=poses, inlier=inlier, anchors=anchors,
                             error_final=float(graph.error(values)),
                             iterations=int(iterations),
                             redundancy=redundancy, drift=rates)

    def _with_drifts(self, values=None):
        """Return the poses (``values`` or the nodes), the drifts at zero."""
        import gtsam
        out = gtsam.Values()
        for i, node in enumerate(self.nodes):
            if values is None:
                out.insert(i, tangent.to_gtsam(node, self.model))
            else:
                out.insert(i, values.atPose3(i) if self.model == "rigid"
                           else values.atSimilarity3(i))
        odo = [e for e in self.edges if e.kind == "odometry"]
        if self.model == "rigid" and odo:
            for part in np.unique(self.drives(odo)[[e.target for e in odo]]):
                out.insert(drift.key(int(part)),
                           np.zeros(len(drift.DRIFT_SIGMA)))
        return out

    # -- files -------------------------------------------------------------
    def write_g2o(self, path, poses: Optional[List[SimilarityEstimate]] = None,
                  edges: Optional[List[Edge]] = None) -> None:
        """Write the graph (SE(3) only) as g2o through gtsam.writeG2o."""
        import gtsam
        if self.model != "rigid":
            raise GraphInputError("g2o files hold SE(3) graphs only "
                                  "(gtsam.writeG2o has no Sim(3) edge)")
        graph, values = self.factor_graph(edges, drifts=False)
        if poses is not None:
            values = gtsam.Values()
            for i, p in enumerate(poses):
                values.insert(i, tangent.to_gtsam(p, "rigid"))
        gtsam.writeG2o(graph, values, str(path))

    @classmethod
    def read_g2o(cls, path) -> "PoseGraph":
        """
        Read an SE(3) g2o file (gtsam.readG2o) into a PoseGraph.

        Vertex estimates become the nodes' poses; an edge between
        consecutive vertices is read as "odometry", any other as "loop".
        """
        import gtsam
        graph, values = gtsam.readG2o(str(path), True)
        keys = sorted(int(k) for k in values.keys())
        if keys != list(range(len(keys))):
            raise GraphInputError(f"{path}: vertices must be numbered 0.."
                                  f"{len(keys) - 1}")
        out = cls("rigid")
        for k in keys:
            out.add_node(tangent.from_gtsam(values.atPose3(k)))
        for f in range(graph.size()):
            factor = graph.at(f)
            if not isinstance(factor, gtsam.BetweenFactorPose3):
                continue
            i, j = (int(k) for k in factor.keys())
            meas = tangent.from_gtsam(factor.measured())
            cov = np.linalg.inv(factor.noiseModel().information())
            meas.covariance = tangent.covariance_from_gtsam(meas, cov)
            out.add_edge(i, j, meas, "odometry" if j == i + 1 else "loop")
        return out


def bare(est: SimilarityEstimate) -> SimilarityEstimate:
    """Return the motion of ``est`` alone, with its covariance."""
    return SimilarityEstimate(rotation=np.array(est.rotation, dtype=float),
                              translation=np.array(est.translation,
                                                   dtype=float),
                              scale=float(est.scale), model=est.model,
                              covariance=np.array(est.covariance,
                                                  dtype=float))
