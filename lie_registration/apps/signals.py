"""
Ctrl-C and SIGTERM for the command line: unwind, say so in one line.

SIGINT raises KeyboardInterrupt and SIGTERM a SystemExit(143), so that the
commands' ``finally`` blocks remove partial outputs either way; cli.main
turns both into one line on stderr and the exit status a shell expects
(130, 143).  Python's handler runs wherever the main thread is, and three
places there would lose the signal or show a traceback (each seen with
test_rough_edges' Ctrl-C under load):

* Code that Python calls where it cannot raise: llvmlite's ctypes
  callbacks while numba loads its kernels, importlib's weak-reference
  callbacks, ``__del__``.  Python prints the exception ("Exception ignored
  in ...", a traceback) and drops it, and the run went on.  The
  ``sys.unraisablehook`` installed here keeps quiet about a signal's
  exception and sends the signal again 20 ms later, out of that place.
* C code that turns it into another exception (numba's unpickling of a
  kernel: SystemError, the KeyboardInterrupt as its cause; numpy's import
  of datetime: an ImportError with no cause at all): cli.main looks for a
  signal in the cause chain (``signal_cause``), or else takes the signal
  that arrived during the block (``received``).
* Python's shutdown restores the default SIGINT action and spends ~0.2 s
  unloading Open3D, numba and KISS-ICP: a Ctrl-C then killed a run that
  had succeeded, silently (status -2).  ``ignore_interrupts`` is called
  once a command has returned (cli.console); Python leaves an ignored
  signal ignored at shutdown.
"""

import contextlib
import os
import signal
import sys
import threading

EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143


# The exceptions the handlers raised inside the current handlers() block.
_RECEIVED: list = []


def on_sigint(signum, frame):
    """SIGINT: KeyboardInterrupt."""
    _RECEIVED.append(KeyboardInterrupt())
    raise _RECEIVED[-1]


def on_sigterm(signum, frame):
    """SIGTERM: unwind like Ctrl-C, so partial outputs are removed."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)   # once: let cleanup run
    _RECEIVED.append(SystemExit(EXIT_TERMINATED))
    raise _RECEIVED[-1]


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


def received():
    """
    Return the last signal's exception of the current handlers() block.

    For an exception whose chain has none: C code that swallowed the
    signal's exception and raised one of its own.
    """
    return _RECEIVED[-1] if _RECEIVED else None


def _deliver_later(signum: int) -> None:
    """Send the signal to this process again in 20 ms."""
    timer = threading.Timer(0.02, os.kill, (os.getpid(), signum))
    timer.daemon = True
    timer.start()


def _make_unraisable_hook(previous):
    def hook(unraisable):
        cause = signal_cause(unraisable.exc_value)
        if cause is None:
            previous(unraisable)
        elif isinstance(cause, KeyboardInterrupt):
            _deliver_later(signal.SIGINT)
        else:
            if main_thread():
                signal.signal(signal.SIGTERM, on_sigterm)   # re-armed
            _deliver_later(signal.SIGTERM)
    return hook


def main_thread() -> bool:
    """Whether this is the main thread (the only one that sets handlers)."""
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def handlers():
    """Install the handlers and the unraisable hook for the block."""
    if not main_thread():
        yield
        return
    _RECEIVED.clear()
    previous = {signal.SIGINT: signal.signal(signal.SIGINT, on_sigint),
                signal.SIGTERM: signal.signal(signal.SIGTERM, on_sigterm)}
    previous_hook = sys.unraisablehook
    sys.unraisablehook = _make_unraisable_hook(previous_hook)
    try:
        yield
    finally:
        sys.unraisablehook = previous_hook
        for signum, handler in previous.items():
            if handler is not None:         # None: not set from Python
                signal.signal(signum, handler)


def ignore_interrupts() -> None:
    """Ignore SIGINT from now on (a command has finished: see above)."""
    if main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
