"""
Ctrl-C and SIGTERM for the command line: unwind, say so in one line.

SIGINT raises KeyboardInterrupt and SIGTERM a SystemExit(143), so that the
commands' ``finally`` blocks remove partial outputs either way; cli.main
turns both into one line on stderr and the exit status a shell expects
(130, 143).  Two places would lose a signal and are covered here:

* numba loads and compiles its kernels through llvmlite, which calls back
  into Python from C (ctypes).  An exception raised in such a callback is
  printed ("Exception ignored on calling ctypes callback function", with a
  traceback) and dropped, and the run goes on; a signal that lands there is
  sent again 20 ms later, out of the callback.
* Python's shutdown restores the default SIGINT action and spends ~0.2 s
  unloading Open3D, numba and KISS-ICP: a Ctrl-C then killed a run that
  had succeeded, silently (status -2).  ``ignore_interrupts`` is called
  once a command has returned (cli.console); Python leaves an ignored
  signal ignored at shutdown.
"""

import contextlib
import os
import signal
import threading

EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

_LLVMLITE = os.sep + "llvmlite" + os.sep


def _in_llvmlite(frame) -> bool:
    """Whether llvmlite's code is on the interrupted stack."""
    while frame is not None:
        if _LLVMLITE in frame.f_code.co_filename:
            return True
        frame = frame.f_back
    return False


def _deliver_later(signum: int) -> None:
    """Send the signal again in 20 ms, out of llvmlite's callback."""
    timer = threading.Timer(0.02, os.kill, (os.getpid(), signum))
    timer.daemon = True
    timer.start()


def on_sigint(signum, frame):
    """SIGINT: KeyboardInterrupt, deferred out of llvmlite's callbacks."""
    if _in_llvmlite(frame):
        _deliver_later(signum)
        return
    raise KeyboardInterrupt


def on_sigterm(signum, frame):
    """SIGTERM: unwind like Ctrl-C, so partial outputs are removed."""
    if _in_llvmlite(frame):
        _deliver_later(signum)
        return
    signal.signal(signal.SIGTERM, signal.SIG_IGN)   # once: let cleanup run
    raise SystemExit(EXIT_TERMINATED)


def main_thread() -> bool:
    """Whether this is the main thread (the only one that sets handlers)."""
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def handlers():
    """Install on_sigint and on_sigterm for the block, then restore."""
    if not main_thread():
        yield
        return
    previous = {signal.SIGINT: signal.signal(signal.SIGINT, on_sigint),
                signal.SIGTERM: signal.signal(signal.SIGTERM, on_sigterm)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            if handler is not None:         # None: not set from Python
                signal.signal(signum, handler)


def ignore_interrupts() -> None:
    """Ignore SIGINT from now on (a command has finished: see above)."""
    if main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def signal_cause(err: BaseException):
    """Return the KeyboardInterrupt or SIGTERM exit in a chain, or None."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, KeyboardInterrupt) or (
                isinstance(err, SystemExit) and err.code == EXIT_TERMINATED):
            return err
        err = err.__cause__ or err.__context__
    return None
