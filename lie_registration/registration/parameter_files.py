"""
ROS 2 parameter files: the one YAML form every configuration reads and writes.

::

    /**:
      ros__parameters:
        preprocess:
          voxel_size: auto
        ...

``read`` returns the flat ``{"section.field": value}`` of such a file: the
``/**`` block, then the node's own (``node_name`` or ``/node_name``), or
the only block there is; a bare mapping of sections works too.  ``text``
writes that form from ``Parameters.parameters()``, each parameter under
its description and unit when ``comments``, ``None`` as ``auto``, so the
configuration actually used can be written next to results and fed back
to the node (``--params-file``).
"""

from typing import Any, Dict, Iterable, Optional, Tuple

import yaml

from lie_registration.registration.errors import ConfigError


def flatten(values: Dict[str, Any], prefix: str = "") -> Dict[str, Any]:
    """Return {"a.b": value} of a nested mapping of sections."""
    if not isinstance(values, dict):
        raise ConfigError(f"expected a mapping of parameters, got "
                          f"{type(values).__name__}")
    out = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


class UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping."""

    def construct_mapping(self, node, deep=False):
        """Build a mapping; raise ConstructorError at a repeated key."""
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"the key {key!r} is given twice in one "
                    f"mapping", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def yaml_text(err: yaml.YAMLError) -> str:
    """Return PyYAML's multi-line error as one line: where, what, context."""
    def at(mark) -> str:
        return f"line {mark.line + 1}, column {mark.column + 1}"
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None)
    if mark is None or problem is None:
        return f": {str(err).splitlines()[0]}"
    text = f" at {at(mark)}: {problem}"
    context, start = getattr(err, "context", None), getattr(
        err, "context_mark", None)
    if context and start is not None:
        text += f" ({context} from {at(start)})"
    return text


def load(path) -> Any:
    """Return the YAML document of ``path``; ConfigError in one line."""
    try:
        with open(path, encoding="utf-8") as f:
            return yaml.load(f, Loader=UniqueKeyLoader)
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte "
                          f"{err.start}): a parameter file is YAML "
                          f"(/**: ros__parameters: ...)") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML{yaml_text(err)}") \
            from None


def read(path, node_name: Optional[str] = None) -> Dict[str, Any]:
    """Return the flat parameters of this node in a parameter file."""
    doc = load(path) or {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    blocks = {k: v for k, v in doc.items()
              if isinstance(v, dict) and "ros__parameters" in v}
    if not blocks:
        return flatten(doc)            # a bare mapping of sections
    merged: Dict[str, Any] = {}
    for key in ("/**", node_name, f"/{node_name}" if node_name else None):
        if key in blocks:
            merged.update(flatten(blocks[key]["ros__parameters"] or {}))
    if not merged and len(blocks) == 1:
        only = next(iter(blocks.values()))["ros__parameters"]
        merged = flatten(only or {})
    return merged


def value_text(value) -> str:
    """Return a value as a parameter file writes it (None: auto)."""
    text = yaml.safe_dump("auto" if value is None else value,
                          default_flow_style=True)
    return text.replace("\n...\n", "").strip()


def text(parameters: Iterable[Tuple[str, Any, dict]],
         node_name: str = "/**", comments: bool = True) -> str:
    """Return the parameter file of (name, value, metadata) triples."""
    lines = [f"{node_name}:", "  ros__parameters:"]
    section = None
    for name, value, meta in parameters:
        path, _, key = name.rpartition(".")
        indent = "    " + "  " * (path.count(".") + 1 if path else 0)
        if path != section:
            section = path
            lines.append(f"    {path}:")
        if comments:
            unit = f" [{meta['unit']}]" if meta.get("unit") else ""
            lines.append(f"{indent}# {meta['description']}{unit}")
        lines.append(f"{indent}{key}: {value_text(value)}")
    return "\n".join(lines) + "\n"
