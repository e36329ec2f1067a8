"""Python API quick start: the README's, run as written by test/project/test_quickstart.py."""

import numpy as np
from lie_registration import (estimate_similarity, closed_form_similarity,
                              Cloud, register, RegistrationConfig)
from lie_registration.clouds import simulate
from lie_registration.estimation import so3

# Known correspondences: source, target (N, 3); covariances (N, 3, 3)
# (normalized: known up to one common factor; None means identity).
rng = np.random.default_rng(0)
source = rng.uniform(-10.0, 10.0, size=(200, 3))
source_cov = np.tile(np.diag([1e-4, 1e-4, 4e-3]), (200, 1, 1))  # elongated
target_cov = source_cov.copy()
R, t, s = so3.exp([0.1, -0.2, 0.3]), np.array([1.0, 2.0, 0.5]), 1.05
target = s * source @ R.T + t
target += np.einsum("nij,nj->ni", np.linalg.cholesky(target_cov),
                    rng.normal(size=(200, 3)))
est = estimate_similarity(source, target, source_cov, target_cov,
                          model="similarity")   # or "rigid", "rotation"
est.rotation, est.translation, est.scale        # target ~ s R source + t
est.covariance        # 7x7 of (w, t, s): sigma_hat^2 H^-1
est.noise_level       # sigma_hat = sqrt(2 J / (3N - p))
est.matrix(), est.apply(source), est.inverse(), est @ est.inverse()
iso = closed_form_similarity(source, target)    # Method 1 (isotropic noise)
print(f"known pairs: scale {est.scale:.5f} +- "
      f"{est.standard_deviations[6]:.1e} (true {s})")

# Two scans, no correspondences: KISS-ICP start, nearest-neighbour pairs,
# chi-square gating, ML estimate; clouds without covariances get them from
# config.covariance (range-bearing LiDAR model by default).
scan_a, scan_b, truth = simulate.lidar_pair(0, scale=1.1)
cfg = RegistrationConfig()
cfg.set("preprocess.voxel_size", 0.5)
result = register(Cloud(scan_a.points), Cloud(scan_b.points), cfg,
                  initial="identity")
result.estimate, result.pairs, result.num_inliers, result.converged
result.status, result.reasons   # "ok" | "suspect" | "failed", and why
result.timing         # seconds per stage
print(f"two scans: scale {result.estimate.scale:.4f} (true {truth.scale}), "
      f"{result.status}, {1e3 * result.timing['total']:.0f} ms")
