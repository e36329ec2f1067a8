"""
Typed parameters named ``section.field``: pydantic models, one-line errors.

A configuration (``RegistrationConfig``, the node's ``NodeConfig``, the
disparity node's ``DisparityConfig``) is a ``Parameters`` model whose
fields are ``Section`` models (or, without sections, the parameters
themselves).  Each field is declared once with pydantic's ``Field``: its
default, range (``ge``/``gt``/``le``), choices (a ``Literal``), unit
(``unit("m")``) and description; ``parameters()`` yields that metadata,
which ``--help``, the nodes' ParameterDescriptors, the launch arguments
and the YAML writer (parameter_files.py) read.

A value derived from the data is ``None``, written ``auto`` in YAML and
ROS parameters (``Auto``).  Values are checked as they are set (pydantic's
``validate_assignment``); ``validate()`` checks them again and the
relations between them.  Every refusal is a ``ConfigError`` (a
ValueError) of one line that names the parameter.  A name that was a
parameter once and is not any more (``RETIRED``) is refused with a line
saying what replaced it.
"""

from typing import (Any, ClassVar, Dict, Iterator, List, Literal, Optional,
                    Tuple, Union, get_args, get_origin)

from pydantic import (BaseModel, BeforeValidator, ConfigDict, Field,
                      StrictBool, ValidationError)
from pydantic.fields import FieldInfo
from typing_extensions import Annotated

from lie_registration.registration import parameter_files
from lie_registration.registration.errors import ConfigError

AUTO = "auto"


def _auto(value):
    """Read the text ``auto`` as None (a value derived from the data)."""
    if isinstance(value, str) and value.strip().lower() == AUTO:
        return None
    return value


def _number(value):
    """Refuse true/false where a number is expected (pydantic takes 1/0)."""
    if isinstance(value, bool):
        raise ValueError("not a number")
    return value


def auto(kind):
    """Build the type of a parameter that may also be derived (None)."""
    return Annotated[Optional[kind], BeforeValidator(_auto)]


# Field types: a number, a count, a flag, and the same that may be "auto".
Number = Annotated[float, BeforeValidator(_number)]
Count = Annotated[int, BeforeValidator(_number)]
Flag = StrictBool
AutoNumber = auto(Number)
AutoCount = auto(Count)


def vector(length: int, lo: float, hi: float):
    """Return the type of a list of ``length`` numbers within [lo, hi]."""
    return Annotated[List[Annotated[Number, Field(ge=lo, le=hi)]],
                     Field(min_length=length, max_length=length)]


def unit(text: str) -> Dict[str, str]:
    """Return the ``json_schema_extra`` of a field in ``text`` (e.g. "m")."""
    return {"unit": text}


def ros_value(value):
    """Return a value as a ROS parameter holds it (None: "auto")."""
    return AUTO if value is None else value


class Section(BaseModel):
    """A group of parameters, checked as they are set."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True,
                              allow_inf_nan=False)


def _strip(annotation):
    """
    Return (core type, may be None, element of a list, constraints).

    The constraints are those of the Annotated layers around the type
    (a list's length inside Optional, for instance).
    """
    nullable, found = False, []
    while True:
        origin = get_origin(annotation)
        if origin is Annotated:
            annotation, *extra = get_args(annotation)
            for m in extra:
                found += m.metadata if isinstance(m, FieldInfo) else [m]
        elif origin is Union:
            args = [a for a in get_args(annotation) if a is not type(None)]
            nullable = nullable or len(args) < len(get_args(annotation))
            annotation = args[0]
        else:
            break
    if origin in (list, List):
        return list, nullable, get_args(annotation)[0], found
    if origin is Literal:
        return str, nullable, None, found
    return annotation, nullable, None, found


def _bounds(metadata) -> Tuple[Optional[float], Optional[float], bool]:
    """Return (lo, hi, lo exclusive) of a field's constraints."""
    lo = hi = None
    open_lo = False
    for m in metadata:
        for attr, side in (("ge", "lo"), ("gt", "lo"), ("le", "hi"),
                           ("lt", "hi")):
            if getattr(m, attr, None) is not None:
                if side == "lo":
                    lo, open_lo = getattr(m, attr), attr == "gt"
                else:
                    hi = getattr(m, attr)
    return lo, hi, open_lo


def _meta(info) -> Dict[str, Any]:
    """Return the metadata of one field (description, unit, range...)."""
    kind, nullable, element, found = _strip(info.annotation)
    constraints = list(info.metadata) + found
    lo, hi, open_lo = _bounds(constraints)
    length = None
    if element is not None:
        lo, hi, open_lo = _bounds(_strip(element)[3])
        length = next((m.min_length for m in constraints
                       if getattr(m, "min_length", None)), None)
    choices = None
    literal = _literal(info.annotation)
    if literal is not None:
        choices = get_args(literal)
    extra = info.json_schema_extra or {}
    return {"description": info.description or "", "type": kind,
            "unit": extra.get("unit", ""), "range": (lo, hi),
            "open_low": open_lo, "choices": choices, "length": length,
            "auto": nullable}


def _literal(annotation):
    """Return the Literal inside an annotation, or None."""
    if get_origin(annotation) is Literal:
        return annotation
    for arg in get_args(annotation):
        found = _literal(arg)
        if found is not None:
            return found
    return None


def _section_type(info):
    kind = info.annotation
    return kind if isinstance(kind, type) and issubclass(kind, BaseModel) \
        else None


class Parameters(Section):
    """A configuration: sections of parameters, addressed ``section.field``."""

    # Former parameter names -> what replaced them (one line each).
    RETIRED: ClassVar[Dict[str, str]] = {}

    def __eq__(self, other) -> bool:
        """Equal when of one kind with equal parameters (not private state)."""
        return type(self) is type(other) and \
            self.model_dump() == other.model_dump()

    __hash__ = None

    # -- introspection -------------------------------------------------
    def parameters(self) -> Iterator[Tuple[str, Any, dict]]:
        """Yield (name, value, metadata) for every parameter, in order."""
        yield from _walk(self, "")

    def flat(self) -> Dict[str, Any]:
        """Return {"section.field": value} (the node's parameter table)."""
        return {name: value for name, value, _ in self.parameters()}

    def to_dict(self) -> Dict[str, Any]:
        """Return the nested {section: {field: value}} form."""
        return self.model_dump()

    @classmethod
    def sections(cls) -> Tuple[str, ...]:
        """Return the section names (empty for a configuration without)."""
        return tuple(k for k, info in cls.model_fields.items()
                     if _section_type(info) is not None)

    @classmethod
    def metadata(cls, name: str) -> Dict[str, Any]:
        """Return one parameter's metadata; ConfigError if not one."""
        return cls._locate(name)[2]

    @classmethod
    def _locate(cls, name: str):
        """Return (section path, field, metadata) of a parameter name."""
        if name in cls.RETIRED:
            raise ConfigError(cls.RETIRED[name])
        model, path = cls, []
        parts = name.split(".")
        for depth, part in enumerate(parts):
            info = model.model_fields.get(part)
            if info is None:
                known = ", ".join(model.model_fields)
                where = ("" if depth == 0 else
                         f"; {'.'.join(parts[:depth])} has ")
                raise ConfigError(
                    f"unknown parameter {name!r}" + (where + known if depth
                                                     else f" ({known})"))
            sub = _section_type(info)
            if sub is None:
                if depth != len(parts) - 1:
                    break
                return path, part, _meta(info)
            model = sub
            path.append(part)
        raise ConfigError(f"unknown parameter {name!r}")

    # -- single values -------------------------------------------------
    def get(self, name: str) -> Any:
        """Return the value of ``section.field``."""
        path, key, _ = self._locate(name)
        return getattr(self._part(path), key)

    def set(self, name: str, value: Any) -> None:
        """Set ``section.field`` after checking its type and range."""
        path, key, meta = self._locate(name)
        try:
            setattr(self._part(path), key, value)
        except ValidationError as err:
            raise ConfigError(explain(name, value, err, meta)) from None

    def _part(self, path: List[str]):
        part = self
        for sec in path:
            part = getattr(part, sec)
        return part

    # -- construction and checks --------------------------------------
    @classmethod
    def from_dict(cls, values: Dict[str, Any]) -> "Parameters":
        """
        Build from nested sections or flat "section.field" names.

        Unknown and retired names, and invalid values, raise ConfigError.
        """
        cfg = cls()
        for name, value in parameter_files.flatten(values).items():
            cfg.set(name, value)
        cfg.validate()
        return cfg

    @classmethod
    def from_yaml(cls, path, node_name: Optional[str] = None
                  ) -> "Parameters":
        """
        Read a ROS 2 parameter file (``/**: ros__parameters:``).

        Parameters of other sections (the node's ROS parameters, other
        nodes') are left out; a retired name is refused.
        """
        values = parameter_files.read(path, node_name)
        for name in values:
            if name in cls.RETIRED:
                raise ConfigError(f"{path}: {cls.RETIRED[name]}")
        own = cls.sections()
        return cls.from_dict({k: v for k, v in values.items()
                              if not own or k.split(".", 1)[0] in own})

    def to_yaml(self, path=None, node_name: str = "/**",
                comments: bool = True) -> str:
        """
        Return (and write, when path is given) the parameter file.

        With ``comments`` every parameter is preceded by its description
        and unit, as in config/registration.yaml.
        """
        out = parameter_files.text(self.parameters(), node_name, comments)
        if path is not None:
            with open(path, "w") as f:
                f.write(out)
        return out

    def validate(self) -> None:
        """Check every value again, then the relations between them."""
        try:
            type(self).model_validate(self.model_dump())
        except ValidationError as err:
            first = err.errors()[0]
            name = ".".join(str(p) for p in first["loc"]
                            if not isinstance(p, int))
            raise ConfigError(explain(name, first.get("input"), err,
                                      self.metadata(name))) from None
        self.relations()

    def relations(self) -> None:
        """Raise ConfigError when values contradict each other."""


def _walk(model: BaseModel, prefix: str):
    for key, info in type(model).model_fields.items():
        value = getattr(model, key)
        if _section_type(info) is not None:
            yield from _walk(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", (list(value) if isinstance(value, list)
                                     else value), _meta(info)


def _range_text(meta: dict) -> str:
    lo, hi = meta["range"]
    unit_ = f" {meta['unit']}" if meta.get("unit") else ""
    return (f"{'(' if meta.get('open_low') else '['}{lo}, {hi}]{unit_}"
            + (" or auto" if meta.get("auto") else ""))


def explain(name: str, value: Any, err: ValidationError, meta: dict) -> str:
    """Return the one-line reason pydantic refused ``name = value``."""
    first = err.errors()[0]
    kind = first["type"]
    index = [p for p in first["loc"] if isinstance(p, int)]
    where = name + "".join(f"[{k}]" for k in index)
    got = first.get("input", value)
    auto = " or auto" if meta.get("auto") else ""
    if kind in ("greater_than", "greater_than_equal", "less_than",
                "less_than_equal"):
        hint = "; auto (formerly 0) derives it" if meta.get("auto") and \
            got == 0 else ""
        return (f"{where} = {got!r} is out of range {_range_text(meta)}"
                + hint)
    if kind == "literal_error":
        return (f"{name} must be one of {', '.join(meta['choices'])}; got "
                f"{got!r}")
    if kind in ("too_short", "too_long"):
        n = len(got) if isinstance(got, (list, tuple)) else got
        return f"{name} must have {meta['length']} values, got {n}"
    if kind == "finite_number":
        return f"{where} must be finite, got {got!r}"
    kinds = {int: f"an integer{auto}", bool: "true or false",
             str: "a string", list: "a list of numbers"}
    text = kinds.get(meta["type"], f"a number{auto}")
    if meta["type"] is list and index:
        text = "a number"
    return f"{where} must be {text}, got {got!r}"


def retired_fixed(name: str, constant: str, value: Any, module: str) -> str:
    """Return the refusal of a parameter that became a module constant."""
    return (f"{name} is no longer a parameter (fixed: {constant} = "
            f"{value!r} in lie_registration/{module})")


def retired(name: str, why: str) -> str:
    """Return the refusal of a parameter replaced as ``why`` says."""
    return f"{name} is no longer a parameter: {why}"
