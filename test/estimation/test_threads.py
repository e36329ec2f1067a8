"""
BLAS threads are held at one inside the hot paths, and restored after.

estimation/threads.py: ``single_blas_thread`` limits every loaded BLAS
library to one thread for the block, nests, and restores the count that
was set before, also when the block raises.  register(),
estimate_similarity() and the node's session run inside it.
"""

import threading

import pytest

from lie_registration.estimation import similarity
from lie_registration.estimation.threads import (blas_threads,
                                                 single_blas_thread)
from lie_registration.registration import pipeline


def _many_threads():
    """Give BLAS two threads for the test (the machine may have one)."""
    from threadpoolctl import threadpool_limits
    return threadpool_limits(2, user_api="blas")


def test_limits_nests_and_restores():
    """One thread inside, nested blocks too; the old count afterwards."""
    if not blas_threads():
        pytest.skip("no BLAS library with a thread pool is loaded")
    with _many_threads():
        before = blas_threads()
        with single_blas_thread():
            assert set(blas_threads()) == {1}
            with single_blas_thread():
                assert set(blas_threads()) == {1}
            assert set(blas_threads()) == {1}
        assert blas_threads() == before
        with pytest.raises(RuntimeError):
            with single_blas_thread():
                raise RuntimeError("inside")
        assert blas_threads() == before


def test_concurrent_blocks_restore_once_all_have_left():
    """A second thread's block does not lift the first one's limit."""
    if not blas_threads() or min(blas_threads()) < 2:
        pytest.skip("BLAS runs one thread already (a 1-core machine)")
    inside, release, seen = threading.Event(), threading.Event(), []

    def worker():
        with single_blas_thread():
            inside.set()
            release.wait(10)
            seen.append(blas_threads())

    before = blas_threads()
    t = threading.Thread(target=worker)     # as the node's worker
    t.start()
    assert inside.wait(10)
    with single_blas_thread():
        pass                        # enters and leaves while worker is in
    release.set()
    t.join(10)
    assert set(seen[0]) == {1}
    assert blas_threads() == before


def test_register_and_estimate_run_with_one_blas_thread(monkeypatch, rng):
    """The hot paths see one BLAS thread; the caller's count comes back."""
    if not blas_threads():
        pytest.skip("no BLAS library with a thread pool is loaded")
    from lie_registration.clouds import simulate
    counts = []
    real_preprocess = pipeline.preprocess
    real_lm = similarity._levenberg_marquardt

    def spy_preprocess(*args, **kw):
        counts.append(("preprocess", blas_threads()))
        return real_preprocess(*args, **kw)

    def spy_lm(*args, **kw):
        counts.append(("lm", blas_threads()))
        return real_lm(*args, **kw)

    monkeypatch.setattr(pipeline, "preprocess", spy_preprocess)
    monkeypatch.setattr(similarity, "_levenberg_marquardt", spy_lm)
    src, tgt, _ = simulate.lidar_pair(0, beams=8, azimuth_steps=180,
                                      outlier_fraction=0.0)
    with _many_threads():
        before = blas_threads()
        pipeline.register(src, tgt)
        a = rng.normal(size=(20, 3))
        similarity.estimate_similarity(a, a + 1.0)
        assert blas_threads() == before
    assert {name for name, _ in counts} == {"preprocess", "lm"}
    assert all(set(c) == {1} for _, c in counts)
