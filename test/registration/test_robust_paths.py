"""The pipeline's fallback to a global start (robust_paths.global_fallback)."""

from types import SimpleNamespace

import pytest

from lie_registration.registration.config import RegistrationConfig
from lie_registration.registration.errors import RegistrationError
from lie_registration.registration.robust_paths import global_fallback


def _result(status, converged=True, why="a reason"):
    return SimpleNamespace(status=status, converged=converged,
                           reasons=[why], stop_reason="stopped")


def _runner(first, again):
    """Return register_from and the starts it was called with."""
    starts = []

    def register_from(start):
        starts.append(start)
        out = first if len(starts) == 1 else again
        if isinstance(out, Exception):
            raise out
        return out
    return register_from, starts


@pytest.mark.parametrize("status", ["ok", "suspect"])
def test_a_converged_result_is_kept(status):
    first = _result(status)
    run, starts = _runner(first, _result("ok"))
    assert global_fallback(run, "identity", RegistrationConfig()) is first
    assert starts == ["identity"]


@pytest.mark.parametrize("first", [_result("failed"),
                                   _result("suspect", converged=False),
                                   RegistrationError("no pairs")])
def test_failed_unconverged_or_raised_falls_back(first):
    again = _result("ok")
    run, starts = _runner(first, again)
    out = global_fallback(run, "identity", RegistrationConfig())
    assert out is again and starts == ["identity", "global"]
    assert out.stop_reason.startswith("after a local registration that "
                                      "failed")
    if getattr(first, "converged", True) is False:
        assert "not converged" in out.stop_reason


def test_a_global_start_that_fails_too_keeps_the_first_with_both_reasons():
    first = _result("suspect", converged=False)
    run, _ = _runner(first, _result("failed", why="no basin"))
    out = global_fallback(run, "identity", RegistrationConfig())
    assert out is first and "global fallback failed too" in out.reasons[-1]


def test_a_global_start_does_not_fall_back_to_itself():
    first = _result("failed")
    run, starts = _runner(first, _result("ok"))
    assert global_fallback(run, "global", RegistrationConfig()) is first
    assert starts == ["global"]
