"""
BLAS threads limited inside the hot paths (threadpoolctl).

The estimator's and the pipeline's BLAS calls are small (7x7 solves,
(N, 3)^T (N, 3) and (N, 9) x (9, 9) products).  OpenBLAS still wakes its
thread pool for them, and on a loaded 2-core machine its threads spin
waiting for a core: a 0.6 ms (6.5k x 9) x (9 x 9) product took 23 ms on two
threads.  ``single_blas_thread()`` runs a block with one BLAS thread and
restores the previous count afterwards::

    with single_blas_thread():
        result = register(source, target)

Entering costs about 25 us: threadpoolctl finds the BLAS libraries once
(its ThreadpoolController, about 1 ms, after numpy has loaded its
OpenBLAS), and each outermost block of a thread calls its ``limit``.
Blocks nest (the depth is counted per thread; inner blocks cost nothing).
OpenBLAS's thread count is process-wide, and threadpoolctl lets only one
thread at a time change it: while one thread is inside a block, another
thread's block changes nothing and restores nothing, so the first keeps
its single thread; the node has one registration worker.
"""

import threading
from contextlib import contextmanager

import numpy  # noqa: F401  (loads the BLAS that the controller must find)

_lock = threading.Lock()
_controller = []                    # [ThreadpoolController of the BLAS]
_local = threading.local()          # .depth, .limiter of this thread


def _blas():
    """Return threadpoolctl's controller of the loaded BLAS libraries."""
    with _lock:
        if not _controller:
            from threadpoolctl import ThreadpoolController
            _controller.append(ThreadpoolController().select(
                user_api="blas"))
        return _controller[0]


@contextmanager
def single_blas_thread():
    """Run the block with one BLAS thread (see the module docstring)."""
    depth = getattr(_local, "depth", 0)
    if depth == 0:
        _local.limiter = _blas().limit(limits=1)
    _local.depth = depth + 1
    try:
        yield
    finally:
        _local.depth -= 1
        if _local.depth == 0:
            _local.limiter.restore_original_limits()
            _local.limiter = None


def blas_limit(threads: int):
    """Return a context that holds every loaded BLAS at ``threads`` threads."""
    return _blas().limit(limits=threads)


def blas_threads() -> list:
    """Return the current thread count of each loaded BLAS library."""
    return [lib.num_threads for lib in _blas().lib_controllers]
