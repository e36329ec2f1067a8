"""
The preprocessed pair of a registration: clouds, pair model, one tree each.

``PreparedCloud`` is what the registration needs of one cloud and computes
once: the cloud preprocessed (preprocess.py) in its local frame
(frames.py) with its centroids moved onto the surface (surface.py), its
KD-tree (clouds/neighbours.py), shared by the pair model
and the association, and its covariances with the pair model added
(correspondence.surface_covariances).  In sequential mode the source of
one registration is the target of the next: the stream's KissFrontEnd
keeps the last source prepared, and ``kept_target`` returns it instead of
preparing the same cloud again when the settings that shaped it are
unchanged.

``PairProblem`` holds the two prepared clouds, the association between
them (association.SymmetricAssociator) and the settings; it re-voxelizes
the source at ``voxel / s`` once the scale is known (pipeline.py).
"""

import os
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from lie_registration.clouds.cloud import Cloud
from lie_registration.clouds.neighbours import NeighbourIndex
from lie_registration.registration.association import (Pairs,
                                                       SymmetricAssociator)
from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.correspondence import (
    gate, GATING_PROBABILITY, PAIR_K, PAIR_MODEL, SURFACE_SPREAD,
    surface_covariances)
from lie_registration.registration.errors import RegistrationError
from lie_registration.registration.preprocess import preprocess
from lie_registration.registration.sampling_terms import array_planes
from lie_registration.registration.surface import surface_positions

# The source's voxel stays while the scale is within this of the one it
# was voxelized at: a source voxelized 2 % finer than the target, relative
# to the scene, is denser and biased the scale on the scanned object of
# benchmarks/trust_scans.py (+0.12 % at s = 0.7 and the derived voxel;
# +0.02 % at 1 %); nearer than 0.5 % a new grid moves the estimate more
# than that bias (a LiDAR pair at s = 1.02 by 0.12 %).
REVOXEL_TOLERANCE = 0.01


@dataclass
class PreparedCloud:
    """One cloud as the registration uses it (module doc)."""

    cloud: Cloud                # preprocessed, in its local frame
    index: np.ndarray           # per point: the input point it stands for
    tree: NeighbourIndex
    pair_cov: np.ndarray        # (N, 3, 3) covariances + pair model
    key: tuple = ()             # the settings that shaped it
    # (normals, tilt covariances) of the pair model's planes (None
    # without one): the uncertainty's sampling terms read them.
    planes: Optional[tuple] = None
    counts: Optional[np.ndarray] = None     # points a voxel mean stands for


def settings_key(cfg: RegistrationConfig, voxel: float) -> tuple:
    """Return what a prepared cloud depends on besides the cloud itself."""
    return (voxel, tuple(vars(cfg.preprocess).values()),
            tuple(vars(cfg.covariance).values()), PAIR_MODEL, PAIR_K,
            SURFACE_SPREAD, cfg.outer.threads)


def tree_for(points: np.ndarray, cfg: RegistrationConfig) -> NeighbourIndex:
    """Return a cloud's KD-tree (threads for large batches: outer.threads)."""
    threads = cfg.outer.threads
    return NeighbourIndex(points, threads if threads
                          else (os.cpu_count() or 1))


def prepare(cloud: Cloud, index: np.ndarray, cfg: RegistrationConfig,
            spacing: float, key: tuple = (),
            counts: Optional[np.ndarray] = None) -> PreparedCloud:
    """
    Tree and pair model of a preprocessed cloud (in its local frame).

    The centroids are first moved onto the surface they sample
    (surface.py: the noisy shell that biases nearest neighbours thinned),
    ``spacing`` being the voxel the cloud was sampled at and ``counts``
    the input points of each voxel mean (preprocess).
    """
    tree = tree_for(cloud.points, cfg)
    moved, covs = surface_positions(cloud.points, cloud.covariances,
                                    spacing, tree, counts)
    if moved is not cloud.points:
        cloud = Cloud.trusted(moved, covs, frame_id=cloud.frame_id,
                              stamp=cloud.stamp,
                              covariance_kind=cloud.covariance_kind)
        tree = tree_for(moved, cfg)
    pair_cov, planes = cloud.covariances, None
    if PAIR_MODEL == "surface":
        pair, planes = surface_covariances(
            cloud.points, spacing, SURFACE_SPREAD, PAIR_K, index=tree,
            planes=True)
        pair_cov = pair_cov + pair
    return PreparedCloud(cloud, index, tree, pair_cov, key, planes, counts)


def kept_target(front_end, target: Cloud, key: tuple
                ) -> Optional[PreparedCloud]:
    """
    Return the stream's kept preparation of ``target``, or None.

    In sequential mode the source of one registration is the next one's
    target: ``front_end.kept`` (a KissFrontEnd, the stream's state) holds
    the last source as (input cloud, PreparedCloud); it serves when the
    target is that very cloud, prepared under the same settings ``key``.
    """
    kept = getattr(front_end, "kept", None)
    if kept is not None and kept[0] is target and kept[1].key == key:
        return kept[1]
    return None


class PairProblem:
    """The preprocessed pair: prepared clouds, association, settings."""

    def __init__(self, source_raw: Cloud, src: PreparedCloud,
                 tgt: PreparedCloud, cfg: RegistrationConfig, voxel: float,
                 timing: dict, frame):
        """Pair two prepared clouds (``timing`` collects stage seconds)."""
        t0 = time.perf_counter()
        self.source_raw = source_raw
        self.frame = frame
        self.cfg = cfg
        self.voxel = voxel
        self.timing = timing
        self.absolute = (src.cloud.covariance_kind == "absolute"
                         and tgt.cloud.covariance_kind == "absolute")
        self.target = tgt
        self.tgt, self.tgt_idx = tgt.cloud, tgt.index
        self.tgt_cov = tgt.pair_cov
        self.source_voxel_scale = 1.0
        self._set_source(src)
        timing["association"] = time.perf_counter() - t0
        timing.setdefault("pair_model", 0.0)
        timing["estimation"] = 0.0
        timing["kiss_icp"] = 0.0

    def _set_source(self, src: PreparedCloud) -> None:
        self.src, self.src_idx = src.cloud, src.index
        self.src_cov = src.pair_cov
        # The pair models' planes (sampling_terms.Planes).
        self.planes = (array_planes(src.planes),
                       array_planes(self.target.planes))
        self.assoc = SymmetricAssociator(src.tree, self.target.tree)

    def revoxelize_source(self, scale: float) -> bool:
        """
        Voxelize the source at voxel / scale; False if nothing changed.

        Nothing changes while ``scale`` is within REVOXEL_TOLERANCE of the
        scale the source was voxelized at.
        """
        if abs(scale / self.source_voxel_scale - 1.0) < REVOXEL_TOLERANCE:
            return False
        t0 = time.perf_counter()
        self.source_voxel_scale = scale
        spacing = self.voxel / scale
        src, idx, counts = preprocess(self.source_raw, self.cfg, spacing,
                                      return_counts=True)
        check_size(src, "source")
        self._set_source(prepare(self.frame.cloud(src, "source"), idx,
                                 self.cfg, spacing, counts=counts))
        self.timing["pair_model"] += time.perf_counter() - t0
        return True

    def associate(self, est, max_distance: float, inflation: float,
                  subsets=(None, None)) -> Pairs:
        """
        Symmetric pairs within max_distance, gated (inflation inf: none).

        ``subsets``: (source, target) index arrays that restrict the
        queries of each direction (SymmetricAssociator.pairs).  Gated
        pairs carry the gate's translation sums (Pairs).
        """
        pairs = self.assoc.pairs(est, max_distance, *subsets)
        if np.isfinite(inflation) and len(pairs.source):
            mapped = (self.assoc.mapped if subsets[0] is None
                      else est.apply(self.src.points))
            keep, sums = gate(
                pairs, mapped, self.tgt.points, self.src_cov, self.tgt_cov,
                est, GATING_PROBABILITY, inflation, sums=True)
            pairs = pairs.select(keep)
            pairs.translation_sums = sums
        return pairs


def check_size(cloud: Cloud, name: str) -> None:
    """Raise RegistrationError for a cloud too small to register."""
    if len(cloud) < 3:
        raise RegistrationError(
            f"the {name} cloud has {len(cloud)} points after range filtering "
            "and downsampling; at least 3 are needed")
