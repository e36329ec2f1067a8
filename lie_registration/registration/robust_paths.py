"""
The pipeline's robust paths: index pairs with outliers, a global fallback.

* ``robust_index_estimate``: ``correspondence.method: index`` with
  ``estimation.robust``: robust_similarity on the given pairs (its inliers
  become the result's pairs);
* ``global_fallback``: ``outer.fallback: global``: when a
  registration's verdict is "failed", it did not converge (the loop's
  iteration limit: no fixed point of association, as from a start far
  off), or it raised RegistrationError, register again from a global
  start (features.py) and report that one,
  its stop_reason saying why.  The node and the CLI (``--fallback
  global``) use it through the configuration.
"""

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


def global_fallback(register_from, initial, cfg):
    """
    Register from ``initial``; when that fails, again from a global start.

    A result that did not converge counts as failed here.

    The pipeline's fallback stage: ``register_from(start)`` runs the
    stages of one registration from a start (pipeline.py).  The result
    from the global start is returned unless it failed too, in which case
    the first result comes back with both reasons; a first attempt that
    raised counts as failed.
    """
    first, why = None, ""
    try:
        first = register_from(initial)
        if first.status != "failed" and first.converged:
            return first
        why = "; ".join(first.reasons) if first.status == "failed" else \
            f"not converged: {first.stop_reason}"
    except RegistrationError as err:
        why = str(err)
    if initial_kind(initial, cfg) == "global":
        if first is None:
            raise RegistrationError(why)
        return first
    try:
        again = register_from("global")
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
    again.stop_reason = (f"after a local registration that failed ({why}), from "
                         f"a global start: {again.stop_reason}")
    return again
