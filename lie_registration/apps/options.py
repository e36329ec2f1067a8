"""
What every ``lie-registration`` subcommand shares.

Exit statuses, the user error (one line, exit 1), the help format, the
version, the configuration options (``--params-file``, ``--set``),
``--overwrite`` and the reading of a user's CSV file.  The subcommands
import from here; apps/cli.py assembles them.
"""

import argparse
import csv
from typing import Dict, Iterable, List, Optional, Tuple

from lie_registration.errors import LieRegistrationError

EXIT_ERROR = 1
# The registration ran but its verdict is "failed" (argparse uses 2).
EXIT_FAILED = 3
EXIT_BROKEN_PIPE = 141


class CliError(LieRegistrationError):
    """A user error: printed as one line, exit status 1."""


class HelpFormatter(argparse.HelpFormatter):
    """Show an option's default only when it has one (no "default: None")."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or action.default in (None, False,
                                                      argparse.SUPPRESS):
            return text
        if action.option_strings or action.nargs in ("?", "*"):
            text += " (default: %(default)s)"
        return text


def version() -> str:
    """Return the installed package's version number, or "unknown"."""
    from importlib import metadata
    try:
        return metadata.version("lie_registration")
    except Exception:               # not installed: the source tree
        return "unknown"


def add_config_options(group, example: str) -> None:
    """Add ``--params-file`` and ``--set`` (``example``: a --set value)."""
    group.add_argument("--params-file", help="ROS 2 parameter YAML "
                       "(/**: ros__parameters:), e.g. config/registration."
                       "yaml; the options override it")
    group.add_argument("--set", action="append", metavar="NAME=VALUE",
                       help=f"any parameter, e.g. --set {example} "
                       f"(repeatable)")


def add_overwrite(parser, what: str) -> None:
    """Add ``--overwrite`` (``what``: the outputs it may replace)."""
    parser.add_argument("--overwrite", action="store_true",
                        help=f"replace {what} if it exists (never an input, "
                        f"never a directory with other content)")


def read_config(args, options: Optional[Dict[str, object]] = None,
                node: str = ""):
    """
    Return the configuration of ``--params-file``, options, ``--set``.

    A RegistrationConfig, or with ``node="bag"`` the NodeConfig that bags
    are processed with (``node.*`` too), with ``node="batch"`` the
    BatchConfig (the same, falling back to a global start by default:
    rosmsg/node_config.py).  ``options`` maps parameter names to
    values given by dedicated options (None: not given); ``--set`` items
    come last.  Raises CliError.
    """
    from lie_registration.registration.config import (ConfigError,
                                                      RegistrationConfig)
    from lie_registration.rosmsg.node_config import BatchConfig, NodeConfig

    kind = {"": RegistrationConfig, "bag": NodeConfig,
            "batch": BatchConfig}[node]
    try:
        cfg = (kind.from_yaml(args.params_file) if args.params_file
               else kind())
        for name, value in (options or {}).items():
            if value is not None:
                cfg.set(name, value)
        apply_sets(cfg, args.set)
        cfg.validate()
    except ConfigError as err:
        raise CliError(str(err)) from None
    return cfg


def apply_sets(cfg, items: Optional[Iterable[str]]) -> None:
    """Apply ``--set NAME=VALUE`` items (YAML values) to a config."""
    import yaml

    for item in items or []:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise CliError(f"--set expects NAME=VALUE, got {item!r}")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as err:
            problem = str(err).splitlines()[0]
            raise CliError(f"--set {item}: the value is not valid YAML "
                           f"({problem})") from None
        cfg.set(name.strip(), value)


def csv_rows(path, expected: str, error=CliError, comments: bool = False
             ) -> List[Tuple[int, List[str]]]:
    """
    Return (line number, cells) of a CSV file's non-blank rows.

    ``comments``: rows whose first cell starts with ``#`` are skipped too.
    Every failure is ``error`` in one line naming the file (and the line).
    """
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            try:
                return [(reader.line_num, r) for r in reader
                        if any(c.strip() for c in r) and not (
                            comments and r[0].lstrip().startswith("#"))]
            except csv.Error as err:
                raise error(f"{path}, line {reader.line_num}: not CSV: "
                            f"{err}") from None
    except UnicodeDecodeError as err:
        raise error(f"{path}: not a UTF-8 text file (byte {err.start}): "
                    f"{expected}") from None
    except OSError as err:
        raise error(f"{path}: cannot read: {err.strerror}") from None
