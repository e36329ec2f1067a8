"""
Where batch items run: local worker processes, a Ray cluster, or in-process.

Every executor runs ``batch_tasks.run_item`` on each item and yields
``(item, value, failure)`` as items finish, in any order (``failure``: a
one-line reason when the worker died).  Items are taken from the iterable
only as workers free up, so the driver can stop feeding (``--fail-fast``).
The engines schedule; this module chooses their options and turns their
failures into reasons:

* ``LocalProcesses``: ``ProcessPoolExecutor`` (spawn), a worker replaced
  after ``max_tasks_per_child`` items.  A worker that dies breaks the pool:
  the pool is started again and the items in flight are retried one at a
  time in a fresh single-worker pool.  Workers ignore SIGINT (the driver
  decides) and unwind on SIGTERM, so their temporary files go.
* ``RayCluster`` (apps/ray_executor.py): Ray tasks.
* ``InProcess`` (``--workers 0``): a plain loop, for debugging.
"""

import concurrent.futures as cf
import multiprocessing
import signal
from typing import Any, Callable, Dict, Iterable, Iterator, List

from lie_registration.errors import LieRegistrationError
from lie_registration.apps.batch_tasks import describe, limit_threads

DIED = ("the worker process died while working on this item, also when "
        "retried alone in a fresh process (killed by a signal such as "
        "SIGKILL, e.g. by the out-of-memory killer, or a crash in native "
        "code)")


class ExecutorError(LieRegistrationError, RuntimeError):
    """An executor cannot start (Ray missing, unreachable, not local)."""


class Executor:
    """The interface: a context manager with ``run`` and ``info``."""

    kind = ""

    def __enter__(self) -> "Executor":
        """Start (nothing to do for most)."""
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        """Stop workers; never swallow an exception."""
        self.close()
        return False

    def close(self) -> None:
        """Stop workers (idempotent)."""

    def info(self) -> Dict[str, Any]:
        """Return what the run record says about this executor."""
        return {"kind": self.kind}

    def run(self, fn: Callable, items: Iterable, settings
            ) -> Iterator[tuple]:
        """Yield ``(item, value, failure)`` for every item, as they end."""
        raise NotImplementedError


class InProcess(Executor):
    """Run the items one after another in this process."""

    kind = "in-process"

    def run(self, fn, items, settings):
        """Call ``fn`` on each item here."""
        for item in items:
            try:
                value = fn(item, settings)
            except Exception as err:
                yield item, None, describe(err)
                continue
            yield item, value, None


def _init_worker(threads: int) -> None:
    """
    Worker set-up: Ctrl-C is the driver's; SIGTERM unwinds (once).

    Thread pools are sized before the registration's modules load; they
    are imported here, so an item's time is its own work, not the
    worker's start.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _terminated)
    limit_threads(threads)
    import lie_registration.apps.bag  # noqa: F401
    import lie_registration.clouds.files  # noqa: F401
    import lie_registration.registration.pipeline  # noqa: F401


def _terminated(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_DFL)   # a second one kills
    raise SystemExit(128 + signum)


def _outcome(future: cf.Future) -> tuple:
    """Return (value, failure) of a finished item; DIED if its worker died."""
    try:
        return future.result(), None
    except cf.process.BrokenProcessPool:
        return None, DIED
    except Exception as err:
        return None, describe(err)


class LocalProcesses(Executor):
    """Worker processes on this machine (spawned, recycled, restarted)."""

    kind = "local"

    def __init__(self, workers: int, *, max_tasks_per_child: int = 100,
                 threads: int = 1):
        """Prepare ``workers`` processes (started on first use)."""
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.workers = int(workers)
        self.threads = int(threads)
        self.max_tasks_per_child = max_tasks_per_child or None
        self.restarts = 0
        self.retried = 0
        self._pools: List[cf.ProcessPoolExecutor] = []

    def info(self):
        """Return workers, recycling and how often the pool broke."""
        return {"kind": self.kind, "workers": self.workers,
                "max_tasks_per_child": self.max_tasks_per_child,
                "pool_restarts": self.restarts,
                "retried_alone": self.retried}

    def _pool(self, workers: int) -> cf.ProcessPoolExecutor:
        pool = cf.ProcessPoolExecutor(
            max_workers=workers, initializer=_init_worker,
            initargs=(self.threads,),
            mp_context=multiprocessing.get_context("spawn"),
            max_tasks_per_child=self.max_tasks_per_child)
        self._pools.append(pool)
        return pool

    def run(self, fn, items, settings):
        """Run on ``workers`` processes; retry the victims of a crash."""
        items = iter(items)
        suspects = []
        while True:
            pool = self._pool(self.workers)
            inflight: Dict[cf.Future, Any] = {}
            broken = False
            try:
                while True:
                    while len(inflight) < self.workers and not broken:
                        item = next(items, None)
                        if item is None:
                            break
                        inflight[pool.submit(fn, item, settings)] = item
                    if not inflight:
                        break
                    done, _ = cf.wait(inflight,
                                      return_when=cf.FIRST_COMPLETED)
                    for future in done:
                        item = inflight.pop(future)
                        value, failure = _outcome(future)
                        if failure is DIED:
                            broken = True
                            suspects.append(item)
                        else:
                            yield item, value, failure
                    if broken:                  # the rest died with it
                        suspects.extend(inflight.values())
                        break
            except BaseException:
                self._stop(pool, terminate=True)
                raise
            self._stop(pool, terminate=broken)
            if not broken:
                break
            self.restarts += 1
        yield from self._retry_alone(fn, suspects, settings)

    def _retry_alone(self, fn, suspects, settings):
        """Run each suspect by itself: one that kills its worker is it."""
        pool = None
        try:
            for item in suspects:
                self.retried += 1
                pool = pool or self._pool(1)
                value, failure = _outcome(pool.submit(fn, item, settings))
                if failure is DIED:
                    self._stop(pool, terminate=True)
                    pool = None
                yield item, value, failure
        except BaseException:
            if pool is not None:
                self._stop(pool, terminate=True)
            raise
        if pool is not None:
            self._stop(pool, terminate=False)

    def _stop(self, pool: cf.ProcessPoolExecutor, terminate: bool) -> None:
        """Shut a pool down; with ``terminate`` stop its workers now."""
        if pool in self._pools:
            self._pools.remove(pool)
        if not terminate:
            pool.shutdown(wait=True)
            return
        # Python 3.14 has terminate_workers(); before it the processes are
        # only reachable through the private mapping.
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            if proc.is_alive():
                proc.terminate()            # SIGTERM: the worker unwinds
        for proc in procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=5)

    def close(self):
        """Stop every pool still open."""
        for pool in list(self._pools):
            self._stop(pool, terminate=True)
