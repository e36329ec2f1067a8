"""
Every compiled kernel of the package, compiled into numba's disk cache.

Twelve modules hold numba kernels: estimation/kernels.py,
estimation/pair_kernels.py, estimation/check_kernels.py,
estimation/robust_kernels.py, clouds/kernels.py, clouds/shape_kernels.py,
registration/kernels.py, registration/surface_kernels.py,
registration/map_kernels.py and map_nearest.py (the odometry's map) and
bundle adjustment's
vision/kernels.py and vision/schur_kernels.py.  Each compiles with
``cache=True``, so numba keeps the machine code in the ``__pycache__``
folder beside the source file (or, where that folder is not writable, in
numba's per-user cache) and loads it in milliseconds the next time, as
long as the source file is unchanged.  An installed copy of the package
(``colcon build``, ``pip install``) is a new source path with an empty
cache: the first process to run the kernels there compiles them, 15-25 s
on two cores.  ``warm_up()`` compiles or loads them all; setup.py runs it
on the installed copy at install time, ``make venv`` on the checkout, and
the nodes call it before their first cloud, so the first start of an
installed node only loads.

``python -m lie_registration.registration.kernel_cache`` is the install
step; it prints how many kernel signatures came from the cache and how many
were compiled now (``cache_counts``).
"""

import importlib
import os
import time
from typing import Dict, Tuple

from lie_registration.clouds import kernels as cloud_kernels
from lie_registration.clouds import shape_kernels
from lie_registration.estimation import check_kernels, pair_kernels
from lie_registration.estimation import kernels as estimation_kernels
from lie_registration.estimation import robust_kernels
from lie_registration.registration import kernels as registration_kernels
from lie_registration.registration import (map_kernels, map_nearest,
                                           surface_kernels)

MODULES = (estimation_kernels, pair_kernels, check_kernels, robust_kernels,
           cloud_kernels, shape_kernels, registration_kernels,
           surface_kernels, map_kernels, map_nearest)
# vision/ is registration's peer room, which registration code does not
# use: its kernel modules are named here and loaded only to be warmed.
PEER_MODULES = ("lie_registration.vision.kernels",
                "lie_registration.vision.schur_kernels")


def _modules():
    return MODULES + tuple(importlib.import_module(name)
                           for name in PEER_MODULES)


def warm_up() -> float:
    """Compile (or load from the disk cache) every kernel; return seconds."""
    t0 = time.perf_counter()
    for module in _modules():
        module.warm_up()
    return time.perf_counter() - t0


def dispatchers() -> Dict[str, object]:
    """Return the numba dispatchers of the kernel modules by qualified name."""
    try:
        from numba.core.registry import CPUDispatcher
    except ImportError:             # pragma: no cover - numba is required
        return {}
    return {f"{m.__name__}.{name}": obj for m in _modules()
            for name, obj in vars(m).items() if isinstance(obj, CPUDispatcher)}


def cache_counts() -> Tuple[int, int]:
    """
    Return (signatures loaded from the disk cache, signatures compiled).

    Counts over this process so far: after ``warm_up()`` on an installed
    copy whose cache was filled at install time, the second number is 0.
    """
    hits = misses = 0
    for dispatcher in dispatchers().values():
        stats = dispatcher.stats
        hits += sum(stats.cache_hits.values())
        misses += sum(stats.cache_misses.values())
    return hits, misses


def main() -> int:
    """Fill the cache of this copy of the package; print what it did."""
    seconds = warm_up()
    hits, misses = cache_counts()
    package = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    print(f"lie_registration kernels: {hits} loaded from the disk cache, "
          f"{misses} compiled, in {seconds:.1f} s ({package})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
