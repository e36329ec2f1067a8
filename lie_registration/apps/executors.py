"""
Where batch items run: local worker processes, a Ray cluster, or in-process.

Every executor runs the same function on each item (``batch_tasks
.run_item``: the worker reads the clouds, registers, writes the result)
and yields ``(item, value, failure)`` as items finish, in any order:
``value`` is what the function returned, ``failure`` a one-line reason
when the item produced nothing (its worker died).  Items are taken from
the iterable only as workers free up, so the driver holds just the items
in flight and can stop feeding (``--fail-fast``).  The engines do the
scheduling; this module only chooses their options and turns their
failures into reasons:

* ``LocalProcesses``: ``concurrent.futures.ProcessPoolExecutor`` with the
  spawn context.  Each worker holds one item at a time and is replaced
  after ``max_tasks_per_child`` items (what a long batch leaks or
  fragments goes with it).  A worker that dies (SIGKILL, the kernel's
  out-of-memory killer, a crash in native code) breaks the pool: the pool
  is started again for the rest, and the items that were in flight are
  retried one at a time in a fresh single-worker pool; one that kills its
  worker again is recorded with that reason.  Workers ignore SIGINT (the
  driver decides) and unwind on SIGTERM, so their temporary files go.
* ``RayCluster``: Ray tasks (``ray.remote``) with ``num_cpus`` = threads
  per worker, ``memory`` = the worker's memory limit (Ray schedules no
  more tasks on a node than fit), ``max_calls`` (the worker process is
  replaced after that many items) and ``max_retries=1`` (a task whose
  worker died runs once more, elsewhere if need be).  Without an address
  Ray starts locally, bound to the loopback interface only: the process
  environment gets ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` before Ray is
  imported, which makes Ray take 127.0.0.1 as the node address and every
  Ray server listen there (checked after start: ``listening``), and
  ``RAY_USAGE_STATS_ENABLED=0``.  With an address Ray joins that cluster
  (one on 127.0.0.1 or localhost: with the same loopback setting, so the
  driver's node is the cluster's).
* ``InProcess`` (``--workers 0``): a plain loop in the driver, for
  debugging; no memory bound and no isolation from crashes.
"""

import concurrent.futures as cf
import ipaddress
import multiprocessing
import os
import signal
import socket
import sys
import time
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional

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
                        try:
                            value = future.result()
                        except cf.process.BrokenProcessPool:
                            broken = True
                            suspects.append(item)
                            continue
                        except Exception as err:
                            yield item, None, describe(err)
                            continue
                        yield item, value, None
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
                try:
                    value = pool.submit(fn, item, settings).result()
                except cf.process.BrokenProcessPool:
                    self._stop(pool, terminate=True)
                    pool = None
                    yield item, None, DIED
                    continue
                except Exception as err:
                    yield item, None, describe(err)
                    continue
                yield item, value, None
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


class RayCluster(Executor):
    """Ray tasks on a local instance (loopback only) or a running cluster."""

    kind = "ray"

    def __init__(self, address: Optional[str] = None, *,
                 workers: Optional[int] = None, threads: int = 1,
                 memory_mb: int = 0, max_calls: int = 100,
                 temp_dir: Optional[str] = None):
        """Prepare; Ray starts (or is joined) in ``__enter__``."""
        self.address = address or None
        self.workers = workers
        self.threads = max(1, int(threads))
        self.memory_mb = int(memory_mb or 0)
        self.max_calls = int(max_calls or 0)
        self.temp_dir = temp_dir
        self.init_seconds = None
        self.listening: List[str] = []
        self.cpus = 0
        self._ray = None
        self._started = False
        self._inflight: Dict[Any, Any] = {}

    def __enter__(self):
        """Start a local Ray instance or connect to ``address``."""
        local = self.address is None
        if local or _loopback_address(self.address):
            # A cluster on this machine: the driver's node is 127.0.0.1 too
            # (else Ray waits for a node at the external address).
            if "ray" in sys.modules:
                os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER",
                                      "0")   # too late for this import
            else:
                os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            raise ExecutorError(
                "--ray needs Ray: pip install 'ray>=2.9' (or this package's "
                "'ray' extra)") from None
        import logging

        options = dict(include_dashboard=False, log_to_driver=False,
                       logging_level=logging.WARNING)
        start = time.perf_counter()
        try:
            if local:
                cpus = (self.workers or os.cpu_count() or 1) * self.threads
                ray.init(address="local", num_cpus=cpus,
                         _node_ip_address="127.0.0.1",
                         object_store_memory=100 * 2 ** 20,
                         _temp_dir=self.temp_dir, **options)
            else:
                ray.init(address=self.address, log_to_driver=False,
                         logging_level=logging.WARNING)
        except Exception as err:
            raise ExecutorError(f"Ray did not start"
                                f"{'' if local else ' at ' + self.address}:"
                                f" {describe(err)}") from None
        self._ray, self._started = ray, True
        self.init_seconds = time.perf_counter() - start
        self.cpus = int(ray.cluster_resources().get("CPU", 1))
        if local:
            self.listening = listening_addresses()
            wide = [a for a in self.listening if not _loopback(a)]
            if wide:
                self.close()
                raise ExecutorError(
                    f"the local Ray instance listens beyond loopback "
                    f"({', '.join(wide)}): stopped.  Ray was imported "
                    f"before RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 could be "
                    f"set; start the batch in a fresh process")
        return self

    def info(self):
        """Return the address, CPUs, start-up time and listening sockets."""
        return {"kind": self.kind, "address": self.address or "local",
                "cpus": self.cpus, "threads_per_task": self.threads,
                "memory_mb_per_task": self.memory_mb,
                "max_calls": self.max_calls,
                "init_seconds": self.init_seconds,
                "listening": self.listening,
                "loopback_only": (all(map(_loopback, self.listening))
                                  if self.address is None else None),
                "ray_version": getattr(self._ray, "__version__", None)}

    def run(self, fn, items, settings):
        """Submit as Ray tasks, at most two per CPU in flight."""
        ray = self._ray
        options = dict(num_cpus=self.threads, max_retries=1,
                       max_calls=self.max_calls)
        if self.memory_mb:
            options["memory"] = self.memory_mb * 2 ** 20
        task = ray.remote(**options)(fn)
        window = max(2, 2 * self.cpus // self.threads)
        items = iter(items)
        inflight = self._inflight
        while True:
            while len(inflight) < window:
                item = next(items, None)
                if item is None:
                    break
                inflight[task.remote(item, settings)] = item
            if not inflight:
                return
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                item = inflight.pop(ref)
                try:
                    value = ray.get(ref)
                except ray.exceptions.WorkerCrashedError:
                    yield item, None, DIED.replace(
                        "alone in a fresh process", "by Ray")
                except ray.exceptions.OutOfMemoryError:
                    yield item, None, (
                        "killed by Ray's memory monitor (the node ran short "
                        "of memory), also when retried")
                except ray.exceptions.RayTaskError as err:
                    yield item, None, describe(getattr(err, "cause", err)
                                               or err)
                except ray.exceptions.RayError as err:
                    yield item, None, describe(err).split("\n")[0]
                else:
                    yield item, value, None

    def close(self):
        """Cancel what is in flight; stop (local) or leave the cluster."""
        ray = self._ray
        if ray is None or not self._started:
            return
        for ref in list(self._inflight):
            try:
                ray.cancel(ref, force=True)
            except Exception:
                pass
        self._inflight.clear()
        if self.address is None:            # what the workers opened too
            self.listening = sorted(set(self.listening)
                                    | set(listening_addresses()))
        ray.shutdown()
        self._started = False


def listening_addresses(pid: Optional[int] = None) -> List[str]:
    """
    Return the TCP/UDP addresses that a process and its children listen on.

    ``ip:port`` strings, sorted; for checking what a local Ray instance
    binds (psutil; empty when psutil is missing).
    """
    try:
        import psutil
    except ImportError:
        return []
    root = psutil.Process(pid or os.getpid())
    pids = {root.pid} | {p.pid for p in root.children(recursive=True)}
    found = set()
    for conn in psutil.net_connections(kind="inet"):
        if conn.pid not in pids or not conn.laddr:
            continue
        if conn.type == socket.SOCK_STREAM and \
                conn.status != psutil.CONN_LISTEN:
            continue
        if conn.raddr:                     # a connected socket, not bound
            continue
        found.add(f"{conn.laddr.ip}:{conn.laddr.port}")
    return sorted(found)


def _loopback_address(address: str) -> bool:
    """Whether a Ray address (host:port, ray://host:port) is this machine."""
    host = address.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host == "localhost" or _loopback(host + ":0")


def _loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0].strip("[]")
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    if getattr(ip, "ipv4_mapped", None) is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback
