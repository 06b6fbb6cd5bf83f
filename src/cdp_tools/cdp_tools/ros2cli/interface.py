"""ros2 interface show."""
from __future__ import annotations

import os

from .common import CliError, FLOAT_TYPES, INTEGER_RANGES, STRING_TYPES
from .messages import import_interface
from .run import _ament_prefixes


_PRIMITIVES = set(INTEGER_RANGES) | set(FLOAT_TYPES) | set(STRING_TYPES) | {
    "bool", "byte", "float32", "float64", "boolean"}


def _interface_file(package: str, kind: str, name: str) -> str | None:
    for prefix in _ament_prefixes():
        path = os.path.join(prefix, "share", package, kind, f"{name}.{kind}")
        if os.path.isfile(path):
            return path
    return None


def _definition_lines(package: str, kind: str, name: str, indent: str, comments: bool,
                      depth: int = 0) -> list[str]:
    """Lines of a .msg/.srv definition, with nested message types expanded below a tab."""
    path = _interface_file(package, kind, name)
    if path is None:
        cls = import_interface(f"{package}/{kind}/{name}", kind)
        if kind == "srv":
            return ([f"{indent}{t} {n}" for n, t in
                     cls.Request.get_fields_and_field_types().items()] + [f"{indent}---"] +
                    [f"{indent}{t} {n}" for n, t in
                     cls.Response.get_fields_and_field_types().items()])
        return [f"{indent}{t} {n}" for n, t in cls.get_fields_and_field_types().items()]
    lines = []
    with open(path, encoding="utf-8") as f:
        for raw in f.read().splitlines():
            code = raw.split("#", 1)[0].strip()
            if not code and not comments:
                continue
            lines.append(f"{indent}{raw if comments else code}")
            tokens = code.split()
            if len(tokens) < 2 or "=" in tokens[1] or depth > 10:
                continue
            base = tokens[0].split("[", 1)[0].split("<", 1)[0]
            if base in _PRIMITIVES:
                continue
            nested_pkg, _, nested_name = base.rpartition("/")
            lines += _definition_lines(nested_pkg or package, "msg", nested_name,
                                       indent + "\t", False, depth + 1)
    return lines


def cmd_interface_show(args) -> int:
    parts = args.type.strip("/").split("/")
    if len(parts) != 3 or parts[1] not in ("msg", "srv"):
        raise CliError(f"Invalid interface type '{args.type}' (expected pkg/msg/Name or "
                       f"pkg/srv/Name)")
    package, kind, name = parts
    import_interface(args.type, kind)  # a clear error for an unknown type
    print("\n".join(_definition_lines(package, kind, name, "", not args.no_comments)))
    return 0
