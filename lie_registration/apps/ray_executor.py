"""
Batch items as Ray tasks, on a local instance (loopback only) or a cluster.

Ray tasks (``ray.remote``) with ``num_cpus`` = threads per worker,
``memory`` = the worker's memory limit (Ray schedules no more tasks on a
node than fit), ``max_calls`` (the worker process is replaced after that
many items) and ``max_retries=1`` (a task whose worker died runs once more,
elsewhere if need be). Without an address Ray starts locally, bound to the
loopback interface only: the process environment gets
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` before Ray is imported, which makes
Ray take 127.0.0.1 as the node address and every Ray server listen there
(checked after start: ``listening``), and ``RAY_USAGE_STATS_ENABLED=0``.
With an address Ray joins that cluster (one on 127.0.0.1 or localhost: with
the same loopback setting, so the driver's node is the cluster's).

The interface and the failure reasons are those of apps/executors.py.
"""

import ipaddress
import os
import socket
import sys
import time
from typing import Any, Dict, List, Optional

from lie_registration.errors import MissingExtraError, require
from lie_registration.apps.batch_tasks import describe
from lie_registration.apps.executors import DIED, Executor, ExecutorError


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
            ray = require("ray", "batch", "--ray")
        except MissingExtraError as err:
            raise ExecutorError(str(err)) from None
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
