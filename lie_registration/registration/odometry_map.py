"""
The map side of Odometry: frames into the local map, and their history.

Each accepted frame gets an index and a record of where it was and how
uncertain its pose (``_record``) at once; its scan goes into the map
(``_fill``) when the frame is finished (``flush``), which the node runs
after the frame's outputs are out, and every ``register_frame`` runs
before its own cloud.  A frame due for a measured stiffness of association
is finished the same way: measured on its alignment against the map
without it, and carried to the frames after (odometry.py).
"""

import time

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.estimation import so3
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.estimation.threads import single_blas_thread
from lie_registration.registration.scan_to_map import finish


class MapFrames:
    """The map stages of Odometry (module doc); needs its state."""

    def flush(self) -> float:
        """
        Finish the last frame: its stiffness if due, then the map; seconds.

        A frame due for a measured stiffness (odometry.STIFFNESS_EVERY)
        reports its covariance with the stiffness carried from before, and
        the measurement, on its alignment against the map without it, is
        carried to the frames after.  Results do not depend on when this
        runs, as long as it runs before the next frame (which sees to it).
        """
        if self._pending is None:
            return 0.0
        t0 = time.perf_counter()
        aligned, scan, pose, index = self._pending
        self._pending = None
        with single_blas_thread():
            if aligned is not None:
                self._previous = finish(aligned, None)
                self._since_stiffness = 0
            self._fill(scan, pose, index)
        return time.perf_counter() - t0

    def _map_covariance(self, est, reg) -> np.ndarray:
        """
        Return the covariance of the map's frame where the scan met it.

        A voxel sits where the frames that filled it put it: it carries
        their pose error (rotation ``dw``, translation ``dt``), which here,
        ``d`` away from that frame, is ``(dw, dt - [d]x dw)``.  The scan
        registers to the pairs' voxels, so the map's frame under
        it has the pair-weighted mean of those frames' covariances (mostly
        old voxels: the error grows with how fast the map renews, not with
        the frames).
        """
        frames, counts = np.unique(self.map.frames(reg.pairs.target),
                                   return_counts=True)
        out = np.zeros((7, 7))
        for j, weight in zip(frames, counts / counts.sum()):
            where, cov = self._history.get(int(j), self._history[min(
                self._history)])
            g = np.eye(7)
            g[3:6, :3] = -so3.hat(est.translation - where)
            out += weight * (g @ cov @ g.T)
        return out

    def _insert(self, scan: Cloud, pose: SimilarityEstimate, timing) -> None:
        t0 = time.perf_counter()
        self._fill(scan, pose, self._record(pose))
        timing["map"] = time.perf_counter() - t0

    def _record(self, pose: SimilarityEstimate) -> int:
        """Give the frame at ``pose`` the next index; return it."""
        self._history[self.index] = (np.array(pose.translation, float),
                                     self._pose.covariance.copy())
        self.index += 1
        return self.index - 1

    def _fill(self, scan: Cloud, pose: SimilarityEstimate, index: int):
        """Put frame ``index``'s scan into the map at ``pose``."""
        self.map.insert(pose.apply(scan.points),
                        pose.apply_covariances(scan.covariances), index)
        self.map.remove_far(pose.translation)
        oldest = self.map.oldest()
        for j in [j for j in self._history if j < oldest]:
            del self._history[j]
