"""
The pipeline's robust paths: index pairs with outliers, a global fallback.

* ``robust_index_estimate``: ``correspondence.method: index`` with
  ``estimation.robust``: robust_similarity on the given pairs (its inliers
  become the result's pairs);
* ``with_global_fallback``: ``outer.fallback: global``: when a
  registration's verdict is "failed" (or it raised RegistrationError),
  register again from a global start (features.py) and report that one,
  its stop_reason saying why.  The node and the CLI (``--fallback
  global``) use it through the configuration.
"""

import copy

from lie_registration.estimation.checks import EstimationInputError
from lie_registration.estimation.estimate import SimilarityEstimate
from lie_registration.registration.errors import RegistrationError
from lie_registration.registration.initial import initial_kind


def robust_index_estimate(src, tgt, cfg, absolute) -> SimilarityEstimate:
    """Index pairs with outliers: robust_similarity (estimation.robust)."""
    # numba loads with robust.py: not at pipeline import (start-up time)
    from lie_registration.estimation.robust import robust_similarity
    if not absolute:
        raise RegistrationError(
            "estimation.robust bounds inliers by chi-square on absolute "
            "covariances; with normalized ones (their scale unknown) call "
            "robust_similarity(..., noise_bound=...)")
    try:
        return robust_similarity(src.points, tgt.points, src.covariances,
                                 tgt.covariances, model=cfg.estimation.model)
    except EstimationInputError as err:
        raise RegistrationError(f"robust estimation failed: {err}") from None


def with_global_fallback(register, source, target, cfg, initial, front_end):
    """
    Register; when the verdict is failed, again from a global start.

    ``register`` is pipeline.register (passed in: this module sits below
    it).  The result from the global start is returned unless it failed
    too, in which case the first result comes back with both reasons; a
    first attempt that raised counts as failed.
    """
    once = copy.deepcopy(cfg)
    once.outer.fallback = "none"
    first, why = None, ""
    try:
        first = register(source, target, once, initial, front_end=front_end)
        if first.status != "failed":
            return first
        why = "; ".join(first.reasons)
    except RegistrationError as err:
        why = str(err)
    if initial_kind(initial, once) == "global":
        if first is None:
            raise RegistrationError(why)
        return first
    try:
        again = register(source, target, once, "global", front_end=front_end)
    except RegistrationError as err:
        if first is None:
            raise RegistrationError(f"{why}; global fallback: {err}") \
                from None
        first.reasons.append(f"global fallback failed: {err}")
        return first
    if first is not None and again.status == "failed":
        first.reasons.append("global fallback failed too: "
                             + "; ".join(again.reasons))
        return first
    again.stop_reason = (f"after a failed local registration ({why}), from "
                         f"a global start: {again.stop_reason}")
    return again
