"""
A loop with no overlap in sight: stop it instead of spending its budget.

A registration still this far from any overlap after HOPELESS_AFTER
associations will not get there (KISS-ICP's start was in another basin):
the outer loop stops and the verdict says "failed", so that the global
fallback runs at once instead of after the whole iteration budget.  Right
registrations of the KITTI pair from perturbed starts had 23-90 % of a
cloud within 2 voxels of the other by then, wrong ones 6-10 %.
"""

from typing import Optional

import numpy as np

HOPELESS_AFTER = 10
HOPELESS_VOXELS = 2.0
HOPELESS_OVERLAP = 0.1


def overlap(close: np.ndarray, si: np.ndarray, ti: np.ndarray,
            n_src: int, n_tgt: int) -> float:
    """Return the larger fraction of either cloud with a close pair."""
    src = len(np.unique(si[close])) / max(n_src, 1)
    tgt = len(np.unique(ti[close])) / max(n_tgt, 1)
    return max(src, tgt)


def no_overlap_in_sight(prob, iteration: int, est, si: np.ndarray,
                        ti: np.ndarray) -> Optional[str]:
    """Return the loop's stop reason when it is hopeless, else None."""
    if iteration < HOPELESS_AFTER:
        return None
    mapped = est.apply(prob.src.points[si])
    residual = np.linalg.norm(prob.tgt.points[ti] - mapped, axis=1)
    close = residual <= HOPELESS_VOXELS * prob.voxel
    if overlap(close, si, ti, len(prob.src.points),
               len(prob.tgt.points)) >= HOPELESS_OVERLAP:
        return None
    return (f"no overlap in sight: after {iteration} iterations under "
            f"{100 * HOPELESS_OVERLAP:.0f} % of either cloud within "
            f"{HOPELESS_VOXELS:g} voxels of the other")
