"""
Run one node until Ctrl-C or an external shutdown: the nodes' mains.

Before rclpy.init, ``check_ros_args`` reads every ``--params-file`` of
the command line's ``--ros-args`` sections and lets rcl parse all the
ROS arguments (``rclpy.utilities.remove_ros_args``, which raises instead
of logging), so that a missing, unreadable, non-UTF-8 or malformed file
ends the start with one line naming the file and what is wrong rather
than rclpy.init's RCLError traceback.  A key given twice in one mapping
is refused too: rcl and PyYAML would both keep the last silently.
"""

import os
import re
import stat
import sys
from typing import Callable, Dict, Iterator, List, Optional

import rclpy
import yaml
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.logging import get_logger
from rclpy.node import Node

from lie_registration.registration.parameter_files import (
    UniqueKeyLoader, yaml_text)
from lie_registration.ros.parameters import StartupError

# Exit status of a node that refused its start-up arguments or parameters.
EXIT_BAD_PARAMETERS = 2
# A parameter file above this size is not one (rcl reads it whole).
MAX_PARAMS_FILE_BYTES = 16 * 1024 * 1024
# rcl's error text ends each cause with ", at /path/file.c:LINE".
RCL_SOURCE = re.compile(r", at \S+\.c:\d+")
PARAMETER_NAMED = re.compile(r"parameter (\S+) ")


def params_files(args: List[str]) -> Iterator[str]:
    """Yield the FILE of each ``--params-file FILE`` in ``--ros-args``."""
    inside = False
    words = iter(args)
    for word in words:
        if word == "--ros-args":
            inside = True
        elif word == "--":
            inside = False
        elif inside and word == "--params-file":
            path = next(words, None)
            if path is not None:        # rcl names a trailing flag itself
                yield path


def read_params_file(path: str) -> Dict[str, str]:
    """
    Read one parameter file; return {parameter name: path} of what it sets.

    Raises StartupError naming the file: missing, not a regular file,
    implausibly large, not UTF-8, not YAML (or a key given twice), or not
    a mapping of node names.
    """
    where = f"--params-file {path}"
    try:
        info = os.stat(path)
        if stat.S_ISDIR(info.st_mode):
            raise StartupError(f"{where}: is a directory, not a file")
        if not stat.S_ISREG(info.st_mode):
            raise StartupError(f"{where}: not a regular file")
        if info.st_size > MAX_PARAMS_FILE_BYTES:
            raise StartupError(f"{where}: {info.st_size} bytes is not a "
                               f"parameter file (at most "
                               f"{MAX_PARAMS_FILE_BYTES} bytes)")
        with open(path, "rb") as f:
            raw = f.read(MAX_PARAMS_FILE_BYTES + 1)
    except OSError as err:
        raise StartupError(f"{where}: cannot read it: "
                           f"{err.strerror or err}") from None
    try:
        doc = yaml.load(raw.decode("utf-8"), Loader=UniqueKeyLoader)
    except UnicodeDecodeError as err:
        raise StartupError(f"{where}: not UTF-8 text (byte {err.start}); a "
                           f"parameter file is YAML (node_name: "
                           f"ros__parameters: ...)") from None
    except yaml.YAMLError as err:
        raise StartupError(f"{where}: not valid YAML{yaml_text(err)}") \
            from None
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise StartupError(f"{where}: the top level must map node names "
                           f"to ros__parameters (e.g. '/**: ros__parameters:"
                           f" ...'), got a {type(doc).__name__}")
    names: Dict[str, str] = {}
    for block in doc.values():
        if isinstance(block, dict) and isinstance(
                block.get("ros__parameters"), dict):
            names.update(dict.fromkeys(_flat(block["ros__parameters"]), path))
    return names


def _flat(values: dict, prefix: str = "") -> Iterator[str]:
    """Yield the dotted names of a nested ros__parameters mapping."""
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from _flat(value, name + ".")
        else:
            yield name


def check_ros_args(args: List[str]) -> Dict[str, str]:
    """
    Check the ROS arguments before rclpy.init; raise StartupError if bad.

    Returns {parameter name: params file} for the parameters the files
    set, so that a value the node refuses can name the file it came from.
    """
    origin: Dict[str, str] = {}
    for path in params_files(args):
        origin.update(read_params_file(path))
    try:
        rclpy.utilities.remove_ros_args(args)   # rcl's parser, no log line
    except rclpy_implementation.RCLError as err:
        raise StartupError(_rcl_text(err)) from None
    return origin


def _rcl_text(err: Exception) -> str:
    """Return an rcl error as one line, without rcl's source locations."""
    text = RCL_SOURCE.sub("", str(err))
    return " ".join(text.replace("Failed to parse ROS arguments: ",
                                 "").split())


def _origin_of(err: StartupError, origin: Dict[str, str],
               args: List[str]) -> str:
    """Return ' (from --params-file F)' if F set the refused parameter."""
    found = PARAMETER_NAMED.match(str(err))
    name = found.group(1) if found else None
    if name not in origin or any(a.startswith(name + ":=") for a in args):
        return ""                       # -p name:=... overrides files
    return f" (from --params-file {origin[name]})"


def spin_node(make_node: Callable[[], Node],
              args: Optional[List[str]] = None, name: str = "node") -> int:
    """
    Initialise rclpy, spin the node ``make_node()`` builds, shut down.

    Ctrl-C and external shutdowns (launch's SIGINT, ``rclpy.shutdown``)
    end it quietly; the node is destroyed and the context shut down
    whatever happens.  Bad ROS arguments (``check_ros_args``), a context
    rclpy cannot create and a start-up parameter the node refuses
    (StartupError) are logged as one line under ``name`` and give exit
    status 2.  Returns the exit status (0 otherwise).
    """
    argv = list(sys.argv if args is None else args)
    try:
        origin = check_ros_args(argv)
        rclpy.init(args=argv)
    except StartupError as err:
        get_logger(name).error(str(err))
        return EXIT_BAD_PARAMETERS
    except rclpy_implementation.RCLError as err:
        get_logger(name).error(f"rclpy.init failed: {_rcl_text(err)}")
        return EXIT_BAD_PARAMETERS
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except StartupError as err:
        get_logger(name).error(str(err) + _origin_of(err, origin, argv))
        return EXIT_BAD_PARAMETERS
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
