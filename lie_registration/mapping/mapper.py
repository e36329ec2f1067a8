"""
Many clouds to one map: odometry, loop closures, one pose graph.

``MapBuilder(config)`` collects nodes, one per cloud:

* ``add_drive(clouds)``: a sequence.  Each cloud is registered by the
  odometry (``make_odometry``) to the one before; the step's motion and
  covariance become an "odometry" edge.  A new drive starts a new part of
  the graph in its own frame (its first cloud's), related to the others
  only by closures.
* ``add_scan(cloud)``: a loose scan of a site (a part of its own).

Every node keeps its scan context (descriptors.py); keyframes (every
KEYFRAME_TRAVEL of path or KEYFRAME_TURN of heading along a drive, and
every loose scan) keep their cloud, preprocessed at the sequence's voxel,
for closures and the merged map.

``close_loops()`` runs up to LOOP_ROUNDS rounds: candidates from place
descriptors between parts and from the current estimate within a part
(closures.py), each registered by ``runner`` (in this process by default;
apps/ passes executors for ``--ray``), "ok" results kept.  Closures
between two parts move the later part into the earlier one's frame by the
largest set of them that agree (closures.consistent_offsets); then the
graph is optimized (graph.py: GNC against wrong closures, then the
Gaussian solution and its marginals) and the next round searches again
from the better estimate.  ``poses`` are the current estimates (map <-
cloud); after ``optimize`` they carry the marginal covariances.
"""

import time
from dataclasses import dataclass, field
from typing import Callable, Dict, Iterable, List, Optional

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.mapping import closures, descriptors
from lie_registration.mapping.graph import GraphSolution, PoseGraph
from lie_registration.mapping.scan_odometry import ScanToScan
from lie_registration.mapping.tangent import GraphInputError
from lie_registration.registration import defaults
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.preprocess import preprocess

KEYFRAME_TRAVEL = 3.0                # m of path between keyframes
KEYFRAME_TURN = np.radians(20.0)     # or this much change of heading
LOOP_ROUNDS = 3


def make_odometry(config: RegistrationConfig):
    """Return the odometry whose steps are the edges (scan to scan)."""
    return ScanToScan(config)


@dataclass
class Node:
    """One cloud of the map."""

    drive: int                       # its sequence (a loose scan: its own)
    stamp: Optional[int]
    travel: float                    # m of path along its drive
    keyframe: bool
    status: str = "ok"               # the odometry step's verdict


@dataclass
class MapStats:
    """What the closures did, for reports."""

    candidates: int = 0
    accepted: int = 0                # verdict "ok", added as edges
    rejected_by_verdict: int = 0
    rejected_by_graph: int = 0       # "ok" but outliers of the graph
    seconds: Dict[str, float] = field(default_factory=dict)


Runner = Callable[[List[closures.PairTask], Dict[int, Cloud],
                   RegistrationConfig], Iterable[closures.PairOutcome]]


class MapBuilder:
    """A pose graph of clouds with loop closures (module docstring)."""

    def __init__(self, config: Optional[RegistrationConfig] = None,
                 runner: Optional[Runner] = None):
        """Set up an empty map; ``config.estimation.model`` is its group."""
        self.config = config or RegistrationConfig()
        self.config.validate()
        model = self.config.estimation.model
        if model == "rotation":
            raise GraphInputError("a map needs estimation.model rigid or "
                                  "similarity, got rotation")
        self.graph = PoseGraph(model)
        self.runner = runner or closures.run_in_process
        self.nodes: List[Node] = []
        self.initial: List[SimilarityEstimate] = []   # before closures
        self.clouds: Dict[int, Cloud] = {}
        self.contexts: Dict[int, np.ndarray] = {}
        self.outcomes: List[closures.PairOutcome] = []
        self.solution: Optional[GraphSolution] = None
        self.stats = MapStats()
        self._cfg: Optional[RegistrationConfig] = None
        self.marginals = True                 # covariances after optimize
        self._tried: set = set()
        self._drives = 0
        self._last: Dict[int, int] = {}       # drive -> last linked node
        self._key: Dict[int, tuple] = {}      # drive -> last keyframe

    @property
    def model(self) -> str:
        """Return "rigid" or "similarity"."""
        return self.graph.model

    @property
    def poses(self) -> List[SimilarityEstimate]:
        """Return the current pose of every node (map <- cloud)."""
        if self.solution is not None:
            return self.solution.poses
        return self.graph.nodes

    def registration_config(self, cloud: Cloud) -> RegistrationConfig:
        """Return the configuration, lengths derived from the first cloud."""
        if self._cfg is None:
            self._cfg, _ = defaults.derive(self.config, cloud)
        return self._cfg

    # -- nodes -------------------------------------------------------------
    def _add_node(self, cloud: Cloud, pose: SimilarityEstimate, node: Node
                  ) -> int:
        k = self.graph.add_node(pose)
        self.initial.append(self.graph.nodes[k])
        self.nodes.append(node)
        self.contexts[k] = descriptors.scan_context(cloud.points)
        if node.keyframe:
            cfg = self.registration_config(cloud)
            self.clouds[k] = preprocess(cloud, cfg,
                                        cfg.preprocess.voxel_size)[0]
        self.solution = None
        return k

    def add_scan(self, cloud: Cloud) -> int:
        """Add a loose scan (a part of its own); return its node."""
        drive = self.start_drive()
        return self._add_node(cloud, SimilarityEstimate(model=self.model),
                              Node(drive, cloud.stamp, 0.0, True))

    def start_drive(self) -> int:
        """Start a new drive (a part of its own); return its number."""
        drive, self._drives = self._drives, self._drives + 1
        return drive

    def add_drive(self, clouds: Iterable[Cloud],
                  progress: Optional[Callable[[int], None]] = None) -> int:
        """Add a sequence of clouds (module docstring); return its drive."""
        drive = self.start_drive()
        odometry = None
        for cloud in clouds:
            if odometry is None:
                odometry = make_odometry(self.registration_config(cloud))
            self.add_frame(drive, cloud, odometry.register_frame(cloud))
            if progress is not None:
                progress(1)
        return drive

    def add_frame(self, drive: int, cloud: Cloud, step,
                  offset: Optional[SimilarityEstimate] = None) -> int:
        """
        Add one odometry step of a drive; return its node.

        ``step`` has ``pose`` (the drive's first cloud <- this one),
        ``motion`` (the last good cloud <- this one, with its covariance)
        and ``status``; a "failed" step adds a node without an edge (at
        its predicted pose).  ``offset`` places the drive in the map.
        """
        last = self._last.get(drive)
        failed = step.status == "failed"
        travel = 0.0 if last is None else self.nodes[last].travel
        if last is not None and not failed:
            travel += float(np.linalg.norm(step.motion.translation))
        prev_key = self._key.get(drive)
        key = not failed and (
            prev_key is None or travel - prev_key[0] >= KEYFRAME_TRAVEL
            or so3.angle(prev_key[1].T @ step.pose.rotation) >= KEYFRAME_TURN)
        pose = step.pose if offset is None else offset @ step.pose
        k = self._add_node(cloud, pose, Node(drive, cloud.stamp, travel, key,
                                             step.status))
        if key:
            self._key[drive] = (travel, np.array(step.pose.rotation))
        if not failed:
            if last is not None:
                self.graph.add_edge(last, k, step.motion, "odometry")
            self._last[drive] = k
        return k

    # -- closures ----------------------------------------------------------
    def parts(self) -> np.ndarray:
        """Return the connected part of each node (its anchor's index)."""
        anchors = self.graph.anchors()
        label = np.zeros(len(self.nodes), dtype=np.int64)
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        n = len(self.nodes)
        e = self.graph.edges
        adj = coo_matrix((np.ones(len(e)), ([x.target for x in e],
                                            [x.source for x in e])),
                         shape=(n, n))
        _, label = connected_components(adj, directed=False)
        first = {int(label[a]): a for a in anchors}
        return np.array([first[int(x)] for x in label], dtype=np.int64)

    def candidates(self, queries: Optional[List[int]] = None
                   ) -> List[closures.PairTask]:
        """Return untried candidates of ``queries`` (all keyframes)."""
        keys = sorted(self.clouds)
        queries = keys if queries is None else queries
        part = self.parts()
        poses = self.poses
        tasks = []
        if len(set(part[keys])) > 1:
            tasks += closures.place_candidates(self.contexts, queries, keys,
                                               part)
        positions = np.array([p.translation for p in poses])
        travel = np.array([n.travel for n in self.nodes])
        drive = np.array([n.drive for n in self.nodes])
        tasks += closures.near_candidates(positions, travel, drive, part,
                                          queries, keys, poses)
        out = []
        for t in tasks:
            pair = (min(t.target, t.source), max(t.target, t.source))
            if pair not in self._tried:
                self._tried.add(pair)
                out.append(t)
        return out

    def close_loops(self, rounds: int = LOOP_ROUNDS) -> int:
        """Search, register and add closures, optimize; return added."""
        added = 0
        for _ in range(rounds):
            tasks = self.candidates()
            new = self.add_closures(tasks) if tasks else 0
            added += new
            if not new:
                break
        if self.solution is None:
            self.optimize()
        return added

    def add_closures(self, tasks: List[closures.PairTask]) -> int:
        """Register the tasks, add the "ok" ones, optimize; return added."""
        t0 = time.perf_counter()
        self.stats.candidates += len(tasks)
        cfg = self._cfg or self.config
        outcomes = list(self.runner(tasks, self.clouds, cfg))
        self._time("registration", t0)
        self.outcomes += outcomes
        ok = [o for o in outcomes if o.ok]
        self.stats.rejected_by_verdict += len(outcomes) - len(ok)
        new = self._join_parts(ok)
        self.stats.accepted += new
        self.optimize()
        return new

    def _add_closure(self, o: closures.PairOutcome) -> None:
        self.graph.add_edge(o.task.target, o.task.source, o.estimate,
                            "loop")
        self.solution = None

    def _join_parts(self, found: List[closures.PairOutcome]) -> int:
        """Join parts by agreeing closures (module doc); return added."""
        kept = 0
        while found:
            part = self.parts()
            poses = self.poses
            # The pair of parts with the most closures first.
            pairs: Dict[tuple, list] = {}
            for o in found:
                a, b = part[o.task.target], part[o.task.source]
                if a != b:
                    pairs.setdefault((min(a, b), max(a, b)), []).append(o)
            if not pairs:
                break
            (a, b), group = max(pairs.items(), key=lambda kv: len(kv[1]))
            # Offset of part b in part a's frame, per closure.
            offsets = []
            for o in group:
                ti, si = o.task.target, o.task.source
                m = poses[ti] @ o.estimate @ poses[si].inverse()
                offsets.append(m if part[si] == b else m.inverse())
            agree = closures.consistent_offsets(offsets)
            offset = offsets[agree[0]]
            poses = [_moved(offset, p) if part[k] == b else p
                     for k, p in enumerate(self.poses)]
            self.graph.nodes[:] = poses
            for k in agree:
                self._add_closure(group[k])
            kept += len(agree)
            done = {id(o) for o in group}
            found = [o for o in found if id(o) not in done]
        # Closures within a part need no joining.
        for o in found:
            self._add_closure(o)
        return kept + len(found)

    def optimize(self) -> GraphSolution:
        """Optimize the graph; the poses become the solution's."""
        t0 = time.perf_counter()
        if self.solution is not None:     # start from the last solution
            self.graph.nodes[:] = [_moved(SimilarityEstimate(), p)
                                   for p in self.solution.poses]
        self.solution = self.graph.optimize(marginals=self.marginals)
        loops = np.array([e.kind == "loop" for e in self.graph.edges],
                         dtype=bool)
        self.stats.rejected_by_graph = int(np.sum(loops
                                                  & ~self.solution.inlier))
        self._time("optimization", t0)
        return self.solution

    def _time(self, name: str, t0: float) -> None:
        self.stats.seconds[name] = self.stats.seconds.get(name, 0.0) + \
            time.perf_counter() - t0


def _moved(offset: SimilarityEstimate, pose: SimilarityEstimate
           ) -> SimilarityEstimate:
    """Return offset @ pose, the pose's motion only (no covariance)."""
    m = offset @ pose
    return SimilarityEstimate(rotation=m.rotation, translation=m.translation,
                              scale=m.scale, model=pose.model)
