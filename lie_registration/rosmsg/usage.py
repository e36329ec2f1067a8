"""
``--help`` for the nodes, without rclpy (so without joining DDS).

``wants_help(argv)`` looks at the node's own arguments (those before
``--ros-args``; ROS arguments after it, up to ``--``, are rclpy's), and
``node_usage`` lists every parameter with its default, unit, range or
choices and description, from the configuration's metadata the node
declares its parameters with (registration/parameters.py).
"""

from typing import Iterable, List

from lie_registration.registration.parameter_files import value_text


def wants_help(argv: Iterable[str]) -> bool:
    """Whether ``-h`` or ``--help`` is among the node's own arguments."""
    own: List[str] = []
    in_ros = False
    for arg in argv:
        if arg == "--ros-args":
            in_ros = True
        elif arg == "--" and in_ros:
            in_ros = False
        elif not in_ros:
            own.append(arg)
    return "-h" in own or "--help" in own


def parameter_lines(config, read_only=()) -> List[str]:
    """Return one help entry per parameter of ``config``."""
    lines = []
    for name, value, meta in config.parameters():
        extra = []
        if meta.get("unit"):
            extra.append(meta["unit"])
        lo, hi = meta.get("range", (None, None))
        if lo is not None:
            extra.append(f"{lo:g}..{hi:g}" + (" or auto" if meta.get("auto")
                                              else ""))
        if meta.get("choices"):
            extra.append("|".join(meta["choices"]))
        if name in read_only:
            extra.append("read-only after start")
        lines.append(f"  {name} (default {value_text(value)}"
                     + "".join(f"; {e}" for e in extra) + ")")
        lines.append(f"      {meta['description']}")
    return lines


def node_usage(executable: str, description: str, config,
               read_only=(), topics: str = "") -> str:
    """Return the ``--help`` text of a node."""
    head = [f"usage: ros2 run lie_registration {executable} [--ros-args "
            f"-p NAME:=VALUE | --params-file FILE | -r FROM:=TO ...]", "",
            description, ""]
    if topics:
        head += [topics, ""]
    head.append("parameters:")
    return "\n".join(head + parameter_lines(config, read_only))
