"""Parameter values: ParameterValue <-> Python, ros2cli's formats, param dump files."""
from __future__ import annotations

import yaml

from .common import CliError


# ParameterType value -> (name in ros2cli's describe output, ParameterValue field)
PARAMETER_TYPES = {
    1: ("boolean", "bool_value"),
    2: ("integer", "integer_value"),
    3: ("double", "double_value"),
    4: ("string", "string_value"),
    5: ("byte array", "byte_array_value"),
    6: ("boolean array", "bool_array_value"),
    7: ("integer array", "integer_array_value"),
    8: ("double array", "double_array_value"),
    9: ("string array", "string_array_value"),
}
_GET_LABELS = {
    1: "Boolean value is:", 2: "Integer value is:", 3: "Double value is:",
    4: "String value is:", 5: "Byte values are:", 6: "Boolean values are:",
    7: "Integer values are:", 8: "Double values are:", 9: "String values are:",
}


def parameter_value_to_python(pv):
    """A rcl_interfaces/ParameterValue as a Python value (lists for arrays; None if unset)."""
    if pv.type not in PARAMETER_TYPES:
        return None
    value = getattr(pv, PARAMETER_TYPES[pv.type][1])
    if pv.type == 5:
        return [b[0] if isinstance(b, bytes) else b for b in value]
    if pv.type >= 6:
        return value.tolist() if hasattr(value, "tolist") else list(value)
    return value


def format_parameter_value(pv, hide_type: bool = False) -> str:
    """``Integer value is: 5`` etc., as ``ros2 param get`` prints it."""
    value = parameter_value_to_python(pv)
    text = str(value)
    return text if hide_type else f"{_GET_LABELS[pv.type]} {text}"


def python_to_parameter_value(value, current_type: int = 0):
    """A Python value (e.g. from YAML) as a ParameterValue.

    ``current_type`` is the parameter's current ParameterType (0 = not set): an integer given
    for a double parameter becomes a double, an empty list takes the current array type.
    """
    from rcl_interfaces.msg import ParameterValue

    def is_int(v):
        return isinstance(v, int) and not isinstance(v, bool)

    pv = ParameterValue()
    if isinstance(value, bool):
        pv.type, pv.bool_value = 1, value
    elif is_int(value) and current_type == 3:
        pv.type, pv.double_value = 3, float(value)
    elif is_int(value):
        if not -(2**63) <= value < 2**63:
            raise CliError(f"Integer value {value} does not fit a 64-bit parameter")
        pv.type, pv.integer_value = 2, value
    elif isinstance(value, float):
        pv.type, pv.double_value = 3, value
    elif isinstance(value, str):
        pv.type, pv.string_value = 4, value
    elif isinstance(value, (list, tuple)):
        if not value:
            pv.type = current_type if current_type in (5, 6, 7, 8, 9) else 9
        elif all(isinstance(v, bool) for v in value):
            pv.type, pv.bool_array_value = 6, list(value)
        elif all(is_int(v) for v in value) and current_type != 8:
            pv.type, pv.integer_array_value = 7, list(value)
        elif all(is_int(v) or isinstance(v, float) for v in value):
            pv.type, pv.double_array_value = 8, [float(v) for v in value]
        elif all(isinstance(v, str) for v in value):
            pv.type, pv.string_array_value = 9, list(value)
        else:
            raise CliError(f"A parameter array holds values of one type (bool, int, float or "
                           f"str), got {value!r}")
    else:
        raise CliError(f"Unsupported parameter value {value!r}")
    return pv


def parse_parameter_value(text: str, current_type: int = 0):
    """Parse the command-line value of ``param set`` as YAML (falling back to a string)."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        value = text
    if value is None or isinstance(value, dict):
        value = text
    return python_to_parameter_value(value, current_type)


def parameters_to_dump_dict(node_name: str, params: dict) -> dict:
    """``{'/node': {'ros__parameters': {...}}}`` with dotted names nested, keys sorted."""
    tree: dict = {}
    for name in sorted(params):
        parts = name.split(".")
        branch = tree
        ok = True
        for part in parts[:-1]:
            nxt = branch.setdefault(part, {})
            if not isinstance(nxt, dict):
                ok = False
                break
            branch = nxt
        if ok and not isinstance(branch.get(parts[-1]), dict):
            branch[parts[-1]] = params[name]
        else:  # 'a' and 'a.b' both exist: keep the dotted name flat
            tree[name] = params[name]
    return {node_name: {"ros__parameters": tree}}
