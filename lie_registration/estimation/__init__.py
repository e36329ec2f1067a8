"""
The math core: ML similarity on the Lie algebra, closed forms, KCR bound.

ROS-free, numpy only.  Conventions are stated once, in so3.py (left
perturbation) and similarity.py (parameter order, normalized covariances).

* so3.py: hat, vee, exp, log, quaternions.
* checks.py: input checks and EstimationInputError; estimate.py: the
  SimilarityEstimate result type.
* sym3.py: stacked symmetric 3x3 algebra; problem.py: J, gradient, H and
  the statistics at a solution in normalized coordinates.
* similarity.py: the LM estimator (and Method 2); closed_form.py: Method 1
  and the SVD rotation; kcr.py: the KCR lower bound.
* robust.py: robust_similarity, outliers among given pairs: pruning by
  invariants.py (pair lengths, consistency graph, scale votes) and
  cliques.py, then gnc.py (GNC-TLS in the Mahalanobis metric) and ML on
  the inliers; robust_kernels.py: their compiled loops (numba).
"""

from lie_registration._lazy import exports

_PUBLIC = {
    "estimate_similarity": __name__ + ".similarity",
    "decoupled_similarity": __name__ + ".similarity",
    "cost_and_gradient": __name__ + ".similarity",
    "closed_form_similarity": __name__ + ".closed_form",
    "svd_rotation": __name__ + ".closed_form",
    "kcr_bound": __name__ + ".kcr",
    "robust_similarity": __name__ + ".robust",
    "robust_estimate": __name__ + ".robust",
    "TooFewInliersError": __name__ + ".robust",
    "SimilarityEstimate": __name__ + ".estimate",
    "EstimationInputError": __name__ + ".checks",
    "MODELS": __name__ + ".checks",
    "check_covariances": __name__ + ".checks",
    "mahalanobis2": __name__ + ".sym3",
}

__all__ = sorted(_PUBLIC)
__getattr__, __dir__ = exports(__name__, _PUBLIC, globals())
