#!/usr/bin/env python3
"""
A two-view reconstruction registered to a metric cloud by similarity.

Two images of a curved surface (f = 600 px, 1 px noise) give a cloud in
the paper's gauge: camera 1's frame, baseline = 1, unknown metric scale.
A LiDAR in a map frame measured the same points (independent range and
bearing noise).  The ML similarity between the two (known
correspondences, each side with its own covariances) gives the map pose
of camera 1 and the scale, i.e. the baseline in metres.  Printed: the
scale and its error beside the reported standard deviation, for the
two-view covariances with and without the relative pose's share, and for
the isotropic closed form.
"""

import argparse
import math

import numpy as np

from lie_registration import closed_form_similarity, estimate_similarity
from lie_registration.estimation import so3
from lie_registration.vision import reconstruct_two_view
from lie_registration.vision.simulate import measured_in_map, two_view_scene


def main() -> None:
    """Reconstruct, register, print the scale error."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--points", type=int, default=150)
    parser.add_argument("--sigma-px", type=float, default=1.0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    scene = two_view_scene(rng, n=args.points, angle_deg=20.0, depth=6.0)
    y1, y2 = scene.noisy(rng, args.sigma_px)
    target, target_cov, rot_map, t_map = measured_in_map(scene, rng)
    true_scale = float(np.linalg.norm(scene.translation))
    print(f"{args.points} matches, f = 600 px, sigma = {args.sigma_px} px; "
          f"true baseline {true_scale:.4f} m")
    for label, pose in (("two-view covariances (with pose error)", True),
                        ("Appendix A alone (cameras taken as known)",
                         False)):
        rec = reconstruct_two_view(y1, y2, scene.intrinsics,
                                   pose_uncertainty=pose)
        rows = rec.cloud.attributes["match_index"]
        est = estimate_similarity(rec.cloud.points, target[rows],
                                  rec.cloud.covariances, target_cov[rows],
                                  absolute_covariance=True)
        sd = math.sqrt(est.covariance_absolute[6, 6])
        full = rec.registration_covariance(est, rec.cloud.covariances,
                                           target_cov[rows])
        sd_full = math.sqrt(full[6, 6])
        err = est.scale - true_scale
        rot_err = math.degrees(so3.angle(est.rotation @ rot_map.T))
        print(f"{label}:\n  scale {est.scale:.4f}, error {err:+.4f}; "
              f"estimator's sd {sd:.4f} ({err / sd:+.1f} sd), sd with the "
              f"common pose error {sd_full:.4f} ({err / sd_full:+.1f} sd); "
              f"rotation error {rot_err:.3f} deg, status {rec.status}")
    iso = closed_form_similarity(rec.cloud.points, target[rows])
    print(f"isotropic closed form:\n  scale {iso.scale:.4f}  error "
          f"{iso.scale - true_scale:+.4f}, rotation error "
          f"{math.degrees(so3.angle(iso.rotation @ rot_map.T)):.3f} deg")


if __name__ == "__main__":
    main()
