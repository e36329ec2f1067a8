"""
Loop-closure candidates and their verification by registration.

Candidates come from two places:

* ``near_candidates``: the current estimate.  A keyframe q is paired with
  the nearest earlier keyframe j (by estimated position) within
  LOOP_RADIUS, when j is not just behind q on the same drive (more than
  LOOP_MIN_TRAVEL of path between them) and both lie in one connected part
  of the graph; the registration starts from the estimate ``X_j^-1 X_q``.
* ``place_candidates``: place descriptors (descriptors.py), for keyframes
  the estimate cannot relate (another drive, loose scans): the scan
  context nearest within PLACE_DISTANCE; the registration starts from the
  yaw the descriptors agree at.  With ``initial="global"`` it starts from
  FPFH matches instead (registration/features.py).

A candidate is a ``PairTask``; ``register_task`` registers its two clouds
(the source is the query) and keeps the result only when the verdict is
"ok".  ``register_item`` is the same for an executor's worker (apps/).
"""

import time
from dataclasses import dataclass, field
from typing import Dict, Iterable, Iterator, List, Optional, Sequence, Union

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.mapping import descriptors
from lie_registration.registration.config import RegistrationConfig

LOOP_RADIUS = 12.0          # m: estimated distance of a near candidate
LOOP_MIN_TRAVEL = 60.0      # m of path between two keyframes of one drive
PLACE_DISTANCE = 0.2        # scan-context distance of a recognized place


@dataclass
class PairTask:
    """Register node ``source`` to node ``target`` from ``initial``."""

    target: int
    source: int
    initial: Union[str, SimilarityEstimate]   # S_target_source or "global"
    origin: str = "estimate"                  # "estimate" | "place"
    wrong: bool = False                       # injected on purpose (bench)


@dataclass
class PairOutcome:
    """A registered candidate: the estimate when "ok", else why not."""

    task: PairTask
    status: str
    reasons: List[str] = field(default_factory=list)
    estimate: Optional[SimilarityEstimate] = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """Whether the verdict is "ok" (only those become edges)."""
        return self.status == "ok"


def near_candidates(positions: np.ndarray, travel: np.ndarray,
                    drive: np.ndarray, part: np.ndarray,
                    queries: Iterable[int], pool: Sequence[int],
                    poses: Sequence[SimilarityEstimate],
                    radius: float = LOOP_RADIUS) -> List[PairTask]:
    """
    Return a near candidate (module docstring) for each query keyframe.

    ``positions`` (n, 3) estimated node positions; ``travel`` the path
    length of each node along its drive; ``drive`` and ``part`` the drive
    and connected part of each node; ``pool`` the keyframes to search.
    """
    from scipy.spatial import cKDTree
    pool = np.asarray(sorted(pool), dtype=np.int64)
    if len(pool) == 0:
        return []
    tree = cKDTree(positions[pool])
    out = []
    for q in queries:
        idx = tree.query_ball_point(positions[q], radius)
        near = pool[np.asarray(idx, dtype=np.int64)]
        ok = (near < q) & (part[near] == part[q]) & (
            (drive[near] != drive[q])
            | (np.abs(travel[q] - travel[near]) > LOOP_MIN_TRAVEL))
        near = near[ok]
        if len(near) == 0:
            continue
        d = np.linalg.norm(positions[near] - positions[q], axis=1)
        j = int(near[np.argmin(d)])
        out.append(PairTask(j, int(q), poses[j].inverse() @ poses[q]))
    return out


def place_candidates(contexts: Dict[int, np.ndarray], queries: Iterable[int],
                     pool: Sequence[int], part: np.ndarray,
                     initial: str = "yaw",
                     max_distance: float = PLACE_DISTANCE
                     ) -> List[PairTask]:
    """
    Return place candidates between keyframes of different parts.

    ``initial``: "yaw" starts from the descriptors' yaw, "global" from
    feature matches.  Each query keeps its best place in another part.
    """
    out = []
    for q in queries:
        others = [p for p in pool if part[p] != part[q]]
        for _, m, _, yaw in descriptors.candidates(contexts, [q], others,
                                                   max_distance):
            start = "global" if initial == "global" else \
                SimilarityEstimate(rotation=so3.exp([0.0, 0.0, yaw]),
                                   model="rigid")
            out.append(PairTask(m, int(q), start, "place"))
    return out


def register_task(task: PairTask, source: Cloud, target: Cloud,
                  config: RegistrationConfig) -> PairOutcome:
    """Register ``source`` to ``target`` from the task's start."""
    from lie_registration.registration.errors import RegistrationError
    from lie_registration.registration.pipeline import register
    t0 = time.perf_counter()
    try:
        result = register(source, target, config, initial=task.initial)
    except (RegistrationError, ValueError) as err:
        return PairOutcome(task, "failed", [str(err)],
                           seconds=time.perf_counter() - t0)
    return PairOutcome(task, result.status, list(result.reasons),
                       result.estimate if result.status == "ok" else None,
                       time.perf_counter() - t0)


def register_item(item, settings) -> PairOutcome:
    """Worker entry: ``item`` = (task, source, target), ``settings`` config."""
    task, source, target = item
    return register_task(task, source, target,
                         RegistrationConfig.from_dict(settings))


def run_in_process(tasks: Iterable[PairTask], clouds: Dict[int, Cloud],
                   config: RegistrationConfig) -> Iterator[PairOutcome]:
    """Register the tasks one after another in this process."""
    for task in tasks:
        yield register_task(task, clouds[task.source], clouds[task.target],
                            config)


def consistent_offsets(offsets: List[SimilarityEstimate],
                       translation: float = 1.0,
                       rotation: float = np.radians(2.0)) -> List[int]:
    """
    Return the largest set of offsets that agree with one another.

    Each offset is one closure's idea of where one part lies in another's
    frame; two agree within ``translation`` (m) and ``rotation`` (rad).
    The set is the largest neighbourhood of one offset.
    """
    best: List[int] = []
    for a in offsets:
        agree = [k for k, b in enumerate(offsets)
                 if np.linalg.norm(a.translation - b.translation) < translation
                 and so3.angle(a.rotation @ b.rotation.T) < rotation]
        if len(agree) > len(best):
            best = agree
    return best
