"""Interface types and the two conversions at the heart of the command: message ->
ros2cli-style YAML (topic echo) and YAML -> message (service call, topic pub)."""
from __future__ import annotations

import contextlib
import importlib

import yaml

from .common import CliError, FLOAT_TYPES, FieldError, INTEGER_RANGES, STRING_TYPES


def import_interface(type_name: str, kind: str = "msg"):
    """Return the class for ``pkg/msg/Name`` (or ``pkg/Name``); kind is msg, srv or action."""
    parts = type_name.strip("/").split("/")
    if len(parts) == 2:
        parts.insert(1, kind)
    if len(parts) != 3 or not all(parts) or parts[1] != kind:
        raise CliError(f"The passed {kind} type '{type_name}' is invalid (expected pkg/{kind}/Name)")
    package, _, name = parts
    try:
        module = importlib.import_module(f"{package}.{kind}")
    except ImportError:
        raise CliError(f"The passed {kind} type '{type_name}' is invalid: no package '{package}' "
                       f"with {kind} interfaces") from None
    cls = getattr(module, name, None)
    if cls is None or (kind == "srv" and not hasattr(cls, "Request")) or (
            kind == "action" and not hasattr(cls, "Goal")):
        raise CliError(f"The passed {kind} type '{type_name}' is invalid: '{package}' has no "
                       f"{kind} '{name}'")
    return cls


def type_name_of(msg_or_class) -> str:
    """``std_msgs/msg/String`` for a message (class or instance)."""
    cls = msg_or_class if isinstance(msg_or_class, type) else type(msg_or_class)
    package, kind = cls.__module__.split(".")[:2]
    return f"{package}/{kind}/{cls.__name__}"


def element_type(type_str: str) -> str | None:
    """The element type of an array/sequence field type string, None for a single value.

    ``sequence<float>`` -> ``float``; ``sequence<pkg/T, 3>`` -> ``pkg/T``; ``double[36]`` ->
    ``double``.
    """
    if type_str.startswith("sequence<") and type_str.endswith(">"):
        inner = type_str[len("sequence<"):-1]
        head, _, bound = inner.rpartition(",")
        return head.strip() if head and bound.strip().isdigit() else inner.strip()
    if type_str.endswith("]") and "[" in type_str:
        return type_str[:type_str.rindex("[")]
    return None


def _size_limit(type_str: str) -> tuple[str, int] | None:
    """('fixed', N) for ``T[N]``, ('max', N) for ``sequence<T, N>``, None if unbounded."""
    if type_str.endswith("]") and "[" in type_str:
        return "fixed", int(type_str[type_str.rindex("[") + 1:-1])
    if type_str.startswith("sequence<"):
        inner = type_str[len("sequence<"):-1]
        head, _, tail = inner.rpartition(",")
        if head and tail.strip().isdigit():
            return "max", int(tail)
    return None


def _base_type(type_str: str) -> str:
    """``string<=5`` / ``string<5>`` -> ``string``; other types unchanged."""
    return type_str.split("<", 1)[0] if type_str.startswith(STRING_TYPES) else type_str


def _is_message_type(type_str: str) -> bool:
    return "/" in type_str


# --------------------------------------------------------------------------------------
# Message -> YAML (topic echo)
# --------------------------------------------------------------------------------------


class _Dumper(yaml.SafeDumper):
    def ignore_aliases(self, data):  # never write &anchors / *aliases
        return True


def _plain_array(value, type_str: str, elem: str, no_arr: bool, no_str: bool,
                 truncate: int | None):
    """An array/sequence field as a list (or ros2cli's ``--no-arr`` placeholder)."""
    if no_arr:
        if type_str.startswith("sequence<"):
            return f"<sequence type: {elem}, length: {len(value)}>"
        return f"<array type: {type_str}>"
    items = value.tolist() if hasattr(value, "tolist") else list(value)  # numpy / array.array
    tail = []
    if truncate is not None and len(items) > truncate:
        items, tail = items[:truncate], ["..."]
    if elem == "octet":
        items = [v[0] if isinstance(v, bytes) else v for v in items]
    elif _is_message_type(elem) or _base_type(elem) in STRING_TYPES:
        items = [_plain_value(v, elem, no_arr, no_str, truncate) for v in items]
    return items + tail


def _plain_value(value, type_str: str, no_arr: bool, no_str: bool, truncate: int | None):
    """Turn one field value into plain Python data (dict/list/scalars) for YAML."""
    if hasattr(value, "get_fields_and_field_types"):
        return message_to_dict(value, no_arr=no_arr, no_str=no_str, truncate_length=truncate)
    elem = element_type(type_str)
    if elem is not None:
        return _plain_array(value, type_str, elem, no_arr, no_str, truncate)
    if isinstance(value, bytes):  # octet
        return value[0] if len(value) == 1 else list(value)
    if isinstance(value, str):
        if no_str:
            return f"<string length: <{len(value)}>>"
        if truncate is not None and len(value) > truncate:
            return value[:truncate] + "..."
        return value
    if hasattr(value, "item"):  # numpy scalar
        return value.item()
    return value


def message_to_dict(msg, *, no_arr: bool = False, no_str: bool = False,
                    truncate_length: int | None = None) -> dict:
    """Walk ``get_fields_and_field_types()`` and return the message as plain nested data."""
    return {
        name: _plain_value(getattr(msg, name), type_str, no_arr, no_str, truncate_length)
        for name, type_str in msg.get_fields_and_field_types().items()
    }


def to_yaml(data) -> str:
    """YAML text of plain data the way ros2cli prints it (block style, keys in field order)."""
    text = yaml.dump(data, Dumper=_Dumper, default_flow_style=False, sort_keys=False,
                     allow_unicode=True, width=1 << 30)
    if text.endswith("\n...\n"):  # PyYAML ends a bare scalar document with '...'
        text = text[:-len("...\n")]
    return text


def message_to_yaml(msg, *, no_arr: bool = False, no_str: bool = False,
                    truncate_length: int | None = None) -> str:
    """A message as ros2cli's ``topic echo`` prints it (without the ``---`` separator).

    Arrays are printed in full; ``no_arr`` prints ``'<sequence type: float, length: N>'``
    instead, ``no_str`` likewise for strings, ``truncate_length`` cuts long arrays and strings.
    """
    if not hasattr(msg, "get_fields_and_field_types"):
        return to_yaml(msg)
    return to_yaml(message_to_dict(msg, no_arr=no_arr, no_str=no_str,
                                   truncate_length=truncate_length))


def resolve_field_path(msg_class, path: str) -> str:
    """Check a dotted ``--field`` path against a message class; return the last field's type.

    Raises CliError for an unknown field or a path that goes through a non-message field.
    """
    cls = msg_class
    type_str = ""
    parts = path.split(".")
    for i, part in enumerate(parts):
        if cls is None:
            raise CliError(f"Invalid field '{path}': '{'.'.join(parts[:i])}' is of type "
                           f"'{type_str}', which has no fields")
        fields = cls.get_fields_and_field_types()
        if part not in fields:
            raise CliError(f"Invalid field '{path}': '{type_name_of(cls)}' has no field "
                           f"'{part}' (fields: {', '.join(fields) or 'none'})")
        type_str = fields[part]
        cls = import_interface(type_str) if _is_message_type(type_str) else None
    return type_str


def get_field(msg, path: str):
    for part in path.split("."):
        msg = getattr(msg, part)
    return msg


# --------------------------------------------------------------------------------------
# YAML -> message (service call, topic pub)
# --------------------------------------------------------------------------------------


def parse_yaml_mapping(text: str | None) -> dict:
    """Parse the YAML of a request/message; '' or None give {}."""
    if text is None or not text.strip():
        return {}
    try:
        values = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        raise CliError(f"The passed value needs to be a dictionary in YAML format: "
                       f"{getattr(exc, 'problem', None) or exc}{where}") from None
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise CliError(f"The passed value needs to be a dictionary in YAML format, got "
                       f"{text!r}")
    return values


def _convert_scalar(value, type_str: str, where: str):
    """Validate/convert one YAML scalar for a primitive field type."""
    base = _base_type(type_str)
    if base == "boolean":
        if isinstance(value, bool):
            return value
        raise FieldError(f"Field '{where}' expects a boolean (true/false), got {value!r}")
    if base in INTEGER_RANGES:
        if isinstance(value, bytes) and len(value) == 1:
            value = value[0]
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise FieldError(f"Field '{where}' expects an integer ({base}), got {value!r}")
        low, high = INTEGER_RANGES[base]
        if not low <= value <= high:
            raise FieldError(f"Field '{where}' ({base}) must be in [{low}, {high}], got {value}")
        return bytes([value]) if base == "octet" else value
    if base in FLOAT_TYPES:
        if isinstance(value, str):  # YAML 1.1 reads '1e-3' (no dot) as a string
            with contextlib.suppress(ValueError):
                return float(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise FieldError(f"Field '{where}' expects a number ({base}), got {value!r}")
        return float(value)
    if base in STRING_TYPES:
        if isinstance(value, (dict, list)) or value is None:
            raise FieldError(f"Field '{where}' expects a string, got {value!r}")
        value = value if isinstance(value, str) else str(value)
        bound = type_str[len(base):].strip("<=>")
        if bound.isdigit() and len(value) > int(bound):
            raise FieldError(f"Field '{where}' is a string of at most {bound} characters")
        return value
    raise FieldError(f"Field '{where}' has unsupported type '{type_str}'")


def _convert_value(value, type_str: str, where: str):
    """Convert a YAML value for a field of type ``type_str`` (recursing into messages)."""
    elem = element_type(type_str)
    if elem is not None:
        if not isinstance(value, (list, tuple)):
            raise FieldError(f"Field '{where}' expects a list ({type_str}), got {value!r}")
        limit = _size_limit(type_str)
        if limit and limit[0] == "fixed" and len(value) != limit[1]:
            raise FieldError(f"Field '{where}' expects exactly {limit[1]} values, got "
                             f"{len(value)}")
        if limit and limit[0] == "max" and len(value) > limit[1]:
            raise FieldError(f"Field '{where}' takes at most {limit[1]} values, got "
                             f"{len(value)}")
        return [_convert_value(v, elem, f"{where}[{i}]") for i, v in enumerate(value)]
    if _is_message_type(type_str):
        nested = import_interface(type_str)()
        if value is None:
            return nested
        set_message_fields(nested, value, where)
        return nested
    return _convert_scalar(value, type_str, where)


def set_message_fields(msg, values: dict, path: str = "") -> None:
    """Set the fields of ``msg`` from a YAML mapping, recursively; unset fields keep defaults.

    Arrays of numbers are assigned as lists, nested messages are filled recursively, and
    every value is checked against its field type (the generated setters do not check by
    default). Raises FieldError naming the offending field.
    """
    if not isinstance(values, dict):
        raise FieldError(f"Field '{path or type_name_of(msg)}' is a message "
                         f"({type_name_of(msg)}) and needs a mapping, got {values!r}")
    fields = msg.get_fields_and_field_types()
    for name, value in values.items():
        where = f"{path}.{name}" if path else str(name)
        if name not in fields:
            raise FieldError(f"'{type_name_of(msg)}' has no field '{where}' "
                             f"(fields: {', '.join(fields) or 'none'})")
        setattr(msg, name, _convert_value(value, fields[name], where))


def message_from_yaml(msg_class, text: str | None):
    """A new ``msg_class`` instance filled from YAML text (a mapping)."""
    msg = msg_class()
    set_message_fields(msg, parse_yaml_mapping(text))
    return msg
