"""
Build ROS messages of either flavour (rclpy or rosbags) without importing ROS.

rclpy message classes list their members in ``get_fields_and_field_types``
(e.g. ``std_msgs/Header``), naming the package to import; rosbags classes
are dataclasses whose annotations name classes of their typestore.  Both
accept every member as a keyword.  ``build(cls, values)`` constructs a
message from a nested dict, finding the class of each nested message
member itself, so the same conversion code serves the node (rclpy) and the
bag tools (rosbags).
"""

import dataclasses
import importlib
import sys
import typing
from typing import Any, Mapping


def _annotated_class(annotation):
    """Return the element class (or its name) of a dataclass annotation."""
    if isinstance(annotation, str):
        text = annotation.strip()
        for prefix in ("list[", "List[", "typing.List[", "Sequence["):
            if text.startswith(prefix) and text.endswith("]"):
                return text[len(prefix):-1].strip()
        return text
    if typing.get_origin(annotation) in (list, tuple):
        return typing.get_args(annotation)[0]
    return annotation


def member_class(cls, name: str, typestore=None):
    """
    Return the message class of member ``name`` of message class ``cls``.

    For a sequence member, the element class.  rosbags classes are looked
    up in ``typestore`` when given, else in the module defining ``cls``.
    Raises TypeError when the class cannot be found.
    """
    try:
        if hasattr(cls, "get_fields_and_field_types"):
            text = cls.get_fields_and_field_types()[name]
            if text.startswith("sequence<") and text.endswith(">"):
                text = text[len("sequence<"):-1]
            package, _, type_name = text.partition("/")
            type_name = type_name.rpartition("/")[2]      # pkg/msg/Name
            return getattr(importlib.import_module(package + ".msg"),
                           type_name)
        if dataclasses.is_dataclass(cls):
            target = _annotated_class(
                {f.name: f.type for f in dataclasses.fields(cls)}[name])
            if not isinstance(target, str):
                return target
            if typestore is not None:
                return typestore.types[target.replace("__", "/")]
            return getattr(sys.modules[cls.__module__], target)
    except (KeyError, AttributeError, ImportError) as err:
        raise TypeError(f"cannot find the class of {cls.__name__}.{name} "
                        f"({err!r}); for a rosbags class pass its "
                        f"typestore") from None
    raise TypeError(f"{cls!r} is neither an rclpy message class nor a "
                    f"rosbags message class")


def is_rclpy_class(cls) -> bool:
    """Whether ``cls`` is an rclpy (rosidl-generated) message class."""
    return hasattr(cls, "get_fields_and_field_types")


def build(cls, values: Mapping[str, Any], typestore=None):
    """
    Construct message ``cls`` from a nested dict of member values.

    A dict value becomes the member's message class built the same way; a
    list of dicts, a sequence of such messages.  Other values pass as
    they are (numbers, strings, numpy arrays).
    """
    kwargs = {}
    for name, value in values.items():
        if isinstance(value, Mapping):
            value = build(member_class(cls, name, typestore), value, typestore)
        elif (isinstance(value, list) and value
              and isinstance(value[0], Mapping)):
            sub = member_class(cls, name, typestore)
            value = [build(sub, v, typestore) for v in value]
        kwargs[name] = value
    return cls(**kwargs)


def time_values(stamp_ns: int) -> dict:
    """Return builtin_interfaces/Time members for integer nanoseconds."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": int(sec), "nanosec": int(nanosec)}
