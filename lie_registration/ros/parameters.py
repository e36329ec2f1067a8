"""
The nodes' parameters: declared from config metadata, refused in one line.

Both nodes declare their parameters from the metadata of their
configuration (rosmsg.node_config.NodeConfig, DisparityConfig): the
description with its unit and choices, the range (so ``ros2 param
describe`` and rqt show them, and rclpy refuses a value outside it), and
read-only for those that shape the node's wiring.  A parameter that may be
``auto`` is declared with dynamic typing, default "auto", so that both
``-p preprocess.voxel_size:=auto`` and ``:=0.3`` work.  ``declare`` turns
what rclpy raises for a start-up value of the wrong type or out of range
into a ``StartupError`` whose one-line message names the parameter, what
it takes and what it got, and ``refuse_retired`` does the same for a
parameter name that is no longer one; ``spin_node`` (ros/spin.py) logs
that line and exits with status 2 instead of a traceback.
"""

from typing import Any, Dict

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange,
                                ParameterDescriptor)
from rclpy.exceptions import (InvalidParameterTypeException,
                              InvalidParameterValueException)

from lie_registration.errors import LieRegistrationError
from lie_registration.registration.parameters import ros_value

# What a value of each type looks like on the command line.
TYPE_TEXT = {float: "a number with a decimal point (e.g. 0.5)",
             int: "an integer", bool: "true or false", str: "a string",
             list: "a list of numbers with decimal points "
                   "(e.g. [0.0, 1.0])"}


class StartupError(LieRegistrationError, ValueError):
    """A node cannot start with its parameters; the message is one line."""


def plain(value):
    """Return a parameter value as the plain Python type configs expect."""
    if isinstance(value, (list, tuple)) or (hasattr(value, "tolist")
                                            and not isinstance(value, str)):
        return list(value)
    return value


def descriptor(name: str, meta: Dict[str, Any],
               read_only: bool = False) -> ParameterDescriptor:
    """Return the ParameterDescriptor of one config field."""
    unit = f" [{meta['unit']}]" if meta.get("unit") else ""
    text = meta["description"] + unit
    if meta.get("choices"):
        text += f" (one of: {', '.join(meta['choices'])})"
    if meta.get("auto"):
        text += " (or auto)"
    desc = ParameterDescriptor(name=name, description=text,
                               read_only=read_only,
                               dynamic_typing=bool(meta.get("auto")))
    lo, hi = meta.get("range", (None, None))
    if lo is not None and meta["type"] is float:
        desc.floating_point_range = [FloatingPointRange(
            from_value=float(lo), to_value=float(hi), step=0.0)]
    elif lo is not None and meta["type"] is int:
        desc.integer_range = [IntegerRange(from_value=int(lo),
                                           to_value=int(hi), step=1)]
    return desc


def _given(node, name: str):
    """Return the value the command line or a params file gave, if any."""
    override = getattr(node, "_parameter_overrides", {}).get(name)
    return "?" if override is None else override.value


def declare(node, name: str, default, meta: Dict[str, Any],
            read_only: bool = False):
    """
    Declare one parameter and return its value (the override, if given).

    Raises StartupError naming the parameter when the given value has the
    wrong type or lies outside the parameter's range.
    """
    try:
        return node.declare_parameter(
            name, ros_value(default), descriptor(name, meta, read_only)).value
    except InvalidParameterTypeException:
        kind = list if isinstance(default, list) else meta["type"]
        raise StartupError(f"parameter {name} must be "
                           f"{TYPE_TEXT.get(kind, kind.__name__)}, got "
                           f"{_given(node, name)!r}") from None
    except InvalidParameterValueException:
        lo, hi = meta.get("range", (None, None))
        unit = f" {meta['unit']}" if meta.get("unit") else ""
        within = f" within {lo:g}..{hi:g}{unit}" if lo is not None else \
            " valid"
        raise StartupError(f"parameter {name} must be{within}, got "
                           f"{_given(node, name)!r}") from None


def refuse_retired(node, retired: Dict[str, str]) -> None:
    """Raise StartupError when the node was given a retired parameter."""
    given = sorted(set(getattr(node, "_parameter_overrides", {}))
                   & set(retired))
    if given:
        raise StartupError(retired[given[0]])
