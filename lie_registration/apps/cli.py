"""
The ``lie-registration`` command: its subcommands, errors and exit status.

``align`` (apps/align.py) registers two cloud files; ``bag``
(apps/bag_command.py) the point clouds of a rosbag2 bag, offline, as the
node would; ``batch`` (apps/batch_command.py) many pairs or bags;
``reconstruct`` (apps/reconstruct.py) two images' matches into a cloud;
``odometry`` (apps/odometry.py) a bag or a directory of clouds into a
trajectory; ``map`` (apps/map.py) many clouds into one map with loop
closures;
``demo`` (apps/demo.py) runs the node on a generated bag.  docs/cli.md
describes each command, its outputs and what it does with an existing one.

Exit status: 0 when the work ran and its verdict is "ok" or "suspect", 3
when a verdict is "failed", 1 for bad files, options or outputs refused
(one line on stderr, before any work where it can be known then), 2 for
usage errors (argparse), 130 on Ctrl-C and 143 on SIGTERM (partial outputs
removed); a closed stdout, as with ``| head``, ends quietly.
"""

import argparse
import os
import sys
from typing import List, Optional

from lie_registration.apps import signals
from lie_registration.apps.options import (CliError, EXIT_BROKEN_PIPE,
                                           EXIT_ERROR, version)
from lie_registration.apps.signals import EXIT_INTERRUPTED, EXIT_TERMINATED


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser (all subcommands)."""
    from lie_registration.apps import (align, bag_command, batch_command,
                                       demo, map as map_command, odometry,
                                       reconstruct)

    parser = argparse.ArgumentParser(
        prog="lie-registration",
        description="Maximum-likelihood similarity registration of point "
        "clouds whose points carry covariances (Kanatani's Lie-algebra "
        "Levenberg-Marquardt, KISS-ICP correspondences).")
    parser.add_argument("--version", action="version",
                        version=f"%(prog)s {version()}")
    sub = parser.add_subparsers(dest="command", required=True,
                                metavar="COMMAND")
    for command in (align, bag_command, demo, reconstruct, batch_command,
                    odometry, map_command):
        command.add_parser(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Run the command line; return the exit status."""
    from lie_registration.clouds.outputs import OutputError
    from lie_registration.errors import MissingExtraError

    try:
        with signals.handlers():
            parser = build_parser()
            args = parser.parse_args(argv)
            return args.func(args)
    except (CliError, OutputError, MissingExtraError) as err:
        print(f"lie-registration: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("lie-registration: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit as err:
        if err.code == EXIT_TERMINATED:
            print("lie-registration: terminated", file=sys.stderr)
        raise
    except BrokenPipeError:
        # The reader went away (| head): no traceback, no second error
        # when Python flushes stdout at exit.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except Exception as err:
        # A signal that C code wrapped: pybind11's "initialization failed"
        # (ImportError) during a lazy import of Open3D, numba's SystemError
        # while it unpickles a kernel (the signal's exception is the
        # cause), numpy's ImportError for datetime (no cause: received).
        cause = signals.signal_cause(err) or signals.received()
        if cause is None:
            raise
        interrupted = isinstance(cause, KeyboardInterrupt)
        print(f"lie-registration: "
              f"{'interrupted' if interrupted else 'terminated'}",
              file=sys.stderr)
        code = EXIT_INTERRUPTED if interrupted else EXIT_TERMINATED
        if not isinstance(err, ImportError):
            return code
        # The outputs are cleaned up by now; the half-loaded extension can
        # fail the interpreter's own shutdown (exit status 1 seen here in
        # test_rough_edges under load), so leave without it.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def console() -> None:
    """Run main() and exit: the console script and ``python -m``."""
    code = main()
    signals.ignore_interrupts()     # outputs complete: see apps/signals.py
    sys.exit(code)


if __name__ == "__main__":
    console()
