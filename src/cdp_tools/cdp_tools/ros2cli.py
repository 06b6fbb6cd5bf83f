"""The project's own ``ros2`` command: the parts of ros2cli this stack needs.

ros2cli cannot be installed here (it is not on PyPI), so this module offers the same syntax
and, as far as practical, the same output for::

    ros2 run <package> <executable> [args ...]
    ros2 topic list | echo | hz | info | pub
    ros2 service list | call
    ros2 param list | get | set | dump | describe
    ros2 node list | info
    ros2 interface show

Run it as ``python -m cdp_tools.ros2cli ...`` (the venv's ``ros2`` wrapper does that).

There is no daemon: every command starts its own hidden node (``_ros2cli_<pid>``) and waits
for discovery by polling the ROS graph, a short while (``--spin-time``) for the commands that
print a snapshot of the graph, up to ``--timeout`` for the ones that wait for one topic,
service or node.

The two conversions at the heart of it are plain functions, usable and tested without ROS
running: :func:`message_to_yaml` (message -> ros2cli-style YAML) and
:func:`set_message_fields` (YAML mapping -> message, validated field by field).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import os
import shlex
import statistics
import sys
import time
from collections import deque

import yaml

#: Seconds a graph snapshot (``topic list``, ``node list``...) waits for discovery.
DEFAULT_SPIN_TIME = 1.0
#: Seconds a command waits for the one topic, service or node it is about.
DEFAULT_TIMEOUT = 5.0
POLL_PERIOD = 0.05

INTEGER_RANGES = {
    "int8": (-(2**7), 2**7 - 1),
    "uint8": (0, 2**8 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
    "int64": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1),
    "char": (0, 2**8 - 1),
    "octet": (0, 2**8 - 1),
}
FLOAT_TYPES = ("float", "double", "long double")
STRING_TYPES = ("string", "wstring")


class CliError(Exception):
    """An error reported to the user as one message on stderr (exit status 1)."""


class FieldError(CliError):
    """A YAML value that does not fit the message (unknown field, wrong type or size)."""


# --------------------------------------------------------------------------------------
# Interface types
# --------------------------------------------------------------------------------------


def import_interface(type_name: str, kind: str = "msg"):
    """Return the class for ``pkg/msg/Name`` (or ``pkg/Name``); kind is msg or srv."""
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
    if cls is None or (kind == "srv" and not hasattr(cls, "Request")):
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


# --------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# Graph helpers
# --------------------------------------------------------------------------------------


def _fq(name: str) -> str:
    """Fully qualified topic/service/node name: a leading '/' added when missing."""
    return name if name.startswith("/") else "/" + name


def _is_hidden(name: str) -> bool:
    return any(part.startswith("_") for part in name.split("/") if part)


def _node_fqn(name: str, namespace: str) -> str:
    return namespace.rstrip("/") + "/" + name


@contextlib.contextmanager
def ros_node():
    """rclpy initialised and one hidden node for the command; shut down on the way out."""
    import rclpy

    rclpy.init(args=["ros2cli"])
    node = None
    try:
        node = rclpy.create_node(f"_ros2cli_{os.getpid()}", start_parameter_services=False,
                                 enable_rosout=False)
        yield node
    finally:
        if node is not None:
            with contextlib.suppress(Exception):
                node.destroy_node()
        rclpy.try_shutdown()


def spin_for(node, seconds: float) -> None:
    """Let discovery (and callbacks) run for ``seconds``."""
    import rclpy

    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        rclpy.spin_once(node, timeout_sec=min(left, POLL_PERIOD))


def wait_for(node, predicate, timeout: float | None):
    """Spin until ``predicate()`` returns something truthy; return it (None on timeout)."""
    import rclpy

    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        result = predicate()
        if result:
            return result
        if deadline is not None and time.monotonic() >= deadline:
            return None
        rclpy.spin_once(node, timeout_sec=POLL_PERIOD)


def call_service(node, client, request, timeout: float | None):
    """Call and wait for the response (None on timeout)."""
    import rclpy

    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    if not future.done():
        client.remove_pending_request(future)
        return None
    return future.result()


def node_names(node, include_hidden: bool = False) -> list[str]:
    names = [_node_fqn(n, ns) for n, ns in node.get_node_names_and_namespaces()]
    return sorted(n for n in names if include_hidden or not n.rsplit("/", 1)[-1].startswith("_"))


def topic_types(node, topic: str) -> list[str]:
    return dict(node.get_topic_names_and_types()).get(topic, [])


def _qos_from_args(args, publishers=()):
    """Subscription QoS: reliability/durability matching the publishers unless given."""
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                           qos_profile_sensor_data, qos_profile_system_default)

    base = qos_profile_sensor_data if getattr(args, "qos_profile", None) == "sensor_data" \
        else qos_profile_system_default
    qos = QoSProfile(history=base.history, depth=args.qos_depth,
                     reliability=base.reliability, durability=base.durability)
    if publishers:
        pub_qos = [p.qos_profile for p in publishers]
        qos.reliability = ReliabilityPolicy.RELIABLE if all(
            q.reliability == ReliabilityPolicy.RELIABLE for q in pub_qos) \
            else ReliabilityPolicy.BEST_EFFORT
        qos.durability = DurabilityPolicy.TRANSIENT_LOCAL if all(
            q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in pub_qos) \
            else DurabilityPolicy.VOLATILE
    elif getattr(args, "qos_profile", None) != "sensor_data":
        qos.reliability = ReliabilityPolicy.RELIABLE
        qos.durability = DurabilityPolicy.VOLATILE
    if args.qos_reliability:
        qos.reliability = ReliabilityPolicy[args.qos_reliability.upper()]
    if args.qos_durability:
        qos.durability = DurabilityPolicy[args.qos_durability.upper()]
    if args.qos_history:
        qos.history = HistoryPolicy[args.qos_history.upper()]
    return qos


def _wait_for_node(node, name: str, timeout: float) -> str:
    fqn = _fq(name)
    if not wait_for(node, lambda: fqn in node_names(node, include_hidden=True), timeout):
        raise CliError(f"Node not found: '{fqn}' (waited {timeout:g} s)")
    return fqn


# --------------------------------------------------------------------------------------
# ros2 run
# --------------------------------------------------------------------------------------


def _ament_prefixes() -> list[str]:
    return [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]


def _executables(directory: str) -> list[str]:
    if not os.path.isdir(directory):
        return []
    return sorted(f for f in os.listdir(directory)
                  if os.path.isfile(os.path.join(directory, f))
                  and os.access(os.path.join(directory, f), os.X_OK))


def find_executable(package: str, executable: str) -> str:
    """``<prefix>/lib/<package>/<executable>`` from the first prefix that has it."""
    found_package = False
    available: list[str] = []
    for prefix in _ament_prefixes():
        marker = os.path.join(prefix, "share", "ament_index", "resource_index", "packages",
                              package)
        lib = os.path.join(prefix, "lib", package)
        if os.path.exists(marker) or os.path.isdir(lib):
            found_package = True
        path = os.path.join(lib, executable)
        if os.path.isfile(path) and os.access(path, os.X_OK):
            return path
        available += [e for e in _executables(lib) if e not in available]
    if not found_package:
        raise CliError(f"Package '{package}' not found (searched AMENT_PREFIX_PATH; did you "
                       f"source scripts/env.sh after building?)")
    listing = ", ".join(available) if available else "none"
    raise CliError(f"No executable '{executable}' found in package '{package}'; its "
                   f"executables: {listing}")


def cmd_run(args) -> int:
    path = find_executable(args.package, args.executable)
    command = shlex.split(args.prefix) if args.prefix else []
    command += [path] + list(args.argv)
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        if args.prefix:
            os.execvp(command[0], command)
        os.execv(path, command)
    except OSError as exc:
        if exc.errno == errno.ENOEXEC and not args.prefix:  # a script without a shebang
            os.execv(sys.executable, [sys.executable] + command)
        raise CliError(f"Could not run '{command[0]}': {exc.strerror}") from None
    return 1  # not reached


# --------------------------------------------------------------------------------------
# ros2 topic
# --------------------------------------------------------------------------------------


def cmd_topic_list(args) -> int:
    with ros_node() as node:
        spin_for(node, args.spin_time)
        topics = [(n, t) for n, t in node.get_topic_names_and_types()
                  if args.include_hidden_topics or not _is_hidden(n)]
    topics.sort()
    if args.count_topics:
        print(len(topics))
        return 0
    for name, types in topics:
        print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return 0


def _echo_type_and_publishers(node, args, topic):
    """Wait for the topic's type (and publishers, for the QoS) as ros2cli's echo does."""
    if args.message_type:
        msg_class = import_interface(args.message_type)
        publishers = wait_for(node, lambda: node.get_publishers_info_by_topic(topic),
                              min(args.spin_time, args.timeout)) or []
        return msg_class, publishers
    publishers = wait_for(node, lambda: node.get_publishers_info_by_topic(topic), args.timeout)
    types = sorted({p.topic_type for p in publishers or []}) or topic_types(node, topic)
    if not types:
        raise CliError(f"Could not determine the type for the passed topic '{topic}': it has "
                       f"no publisher (waited {args.timeout:g} s); pass the type to subscribe "
                       f"anyway")
    if len(types) > 1:
        raise CliError(f"Cannot echo topic '{topic}', as it contains more than one type: "
                       f"[{', '.join(types)}]")
    return import_interface(types[0]), publishers or []


def cmd_topic_echo(args) -> int:
    import rclpy

    topic = _fq(args.topic_name)
    with ros_node() as node:
        msg_class, publishers = _echo_type_and_publishers(node, args, topic)
        field_type = resolve_field_path(msg_class, args.field) if args.field else None
        qos = _qos_from_args(args, publishers)
        done = []

        def on_message(msg):
            if args.once and done:
                return
            if args.field:
                value = get_field(msg, args.field)
                data = _plain_value(value, field_type, args.no_arr, args.no_str,
                                    args.truncate_length)
                text = to_yaml(data)
            else:
                text = message_to_yaml(msg, no_arr=args.no_arr, no_str=args.no_str,
                                       truncate_length=args.truncate_length)
            sys.stdout.write(text + "---\n")
            sys.stdout.flush()
            done.append(True)

        node.create_subscription(msg_class, topic, on_message, qos)
        while not (args.once and done):
            rclpy.spin_once(node, timeout_sec=0.1)
    return 0


def cmd_topic_hz(args) -> int:
    import rclpy

    topic = _fq(args.topic_name)
    with ros_node() as node:
        types = wait_for(node, lambda: topic_types(node, topic), args.timeout)
        if not types:
            raise CliError(f"Unknown topic '{topic}' (waited {args.timeout:g} s)")
        msg_class = import_interface(types[0])
        publishers = node.get_publishers_info_by_topic(topic)
        stamps: deque = deque(maxlen=args.window + 1)
        received = [0]

        def on_message(_raw):
            stamps.append(time.monotonic())
            received[0] += 1

        node.create_subscription(msg_class, topic, on_message, _qos_from_args(args, publishers),
                                 raw=True)
        last_count = 0
        next_print = time.monotonic() + 1.0
        while True:
            rclpy.spin_once(node, timeout_sec=max(0.0, min(0.1, next_print - time.monotonic())))
            if time.monotonic() < next_print:
                continue
            next_print += 1.0
            if received[0] == last_count:
                print("no new messages", flush=True)
                continue
            last_count = received[0]
            if len(stamps) < 2:
                continue
            times = list(stamps)
            deltas = [b - a for a, b in zip(times, times[1:])]
            mean = sum(deltas) / len(deltas)
            rate = 1.0 / mean if mean > 0 else 0.0
            print(f"average rate: {rate:.3f}\n\tmin: {min(deltas):.3f}s max: {max(deltas):.3f}s "
                  f"std dev: {statistics.pstdev(deltas):.5f}s window: {len(times)}", flush=True)


def cmd_topic_info(args) -> int:
    topic = _fq(args.topic_name)
    with ros_node() as node:
        spin_for(node, args.spin_time)
        types = wait_for(node, lambda: topic_types(node, topic),
                         max(0.0, args.timeout - args.spin_time))
        if not types:
            raise CliError(f"Unknown topic '{topic}'")
        publishers = node.get_publishers_info_by_topic(topic)
        subscriptions = node.get_subscriptions_info_by_topic(topic)
    sep = "\n" if args.verbose else ""
    print(f"Type: {', '.join(types)}{sep}")
    for label, endpoints in (("Publisher", publishers), ("Subscription", subscriptions)):
        print(f"{label} count: {len(endpoints)}{sep}")
        if args.verbose:
            for endpoint in endpoints:
                print(f"{endpoint}\n")
    return 0


def cmd_topic_pub(args) -> int:
    import rclpy

    topic = _fq(args.topic_name)
    msg_class = import_interface(args.message_type)
    msg = message_from_yaml(msg_class, args.values)
    times = 1 if args.once else args.times
    wait_matching = args.wait_matching_subscriptions
    if wait_matching is None:
        wait_matching = 1 if times else 0
    with ros_node() as node:
        qos = _qos_from_args(args)
        publisher = node.create_publisher(msg_class, topic, qos)
        if wait_matching:
            print(f"Waiting for at least {wait_matching} matching subscription(s)...",
                  flush=True)
            wait_for(node, lambda: publisher.get_subscription_count() >= wait_matching, None)
        print("publisher: beginning loop", flush=True)
        count = 0
        period = 1.0 / args.rate if args.rate > 0 else 0.0
        next_time = time.monotonic()
        while not times or count < times:
            publisher.publish(msg)
            count += 1
            if args.print_nth and count % args.print_nth == 0:
                print(f"publishing #{count}: {msg!r}\n", flush=True)
            next_time += period
            if not times or count < times:
                spin_for(node, max(0.0, next_time - time.monotonic()))
        spin_for(node, args.keep_alive)
    return 0


# --------------------------------------------------------------------------------------
# ros2 service
# --------------------------------------------------------------------------------------


def cmd_service_list(args) -> int:
    with ros_node() as node:
        spin_for(node, args.spin_time)
        services = sorted((n, t) for n, t in node.get_service_names_and_types()
                          if args.include_hidden_services or not _is_hidden(n))
    if args.count_services:
        print(len(services))
        return 0
    for name, types in services:
        print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return 0


def cmd_service_call(args) -> int:
    service = _fq(args.service_name)
    srv_class = import_interface(args.service_type, "srv")
    request = message_from_yaml(srv_class.Request, args.values)
    with ros_node() as node:
        client = node.create_client(srv_class, service)
        quiet = min(1.0, args.timeout)  # like ros2cli: say so when it takes a while
        if not wait_for(node, client.service_is_ready, quiet):
            print("waiting for service to become available...", flush=True)
            if not wait_for(node, client.service_is_ready, args.timeout - quiet):
                raise CliError(f"Service '{service}' not available (waited {args.timeout:g} s)")
        period = 1.0 / args.rate if args.rate else None
        while True:
            started = time.monotonic()
            print(f"requester: making request: {request!r}\n", flush=True)
            response = call_service(node, client, request, args.response_timeout)
            if response is None:
                raise CliError(f"No response from '{service}' within "
                               f"{args.response_timeout:g} s")
            print(f"response:\n{response!r}\n", flush=True)
            if period is None:
                return 0
            spin_for(node, max(0.0, period - (time.monotonic() - started)))


# --------------------------------------------------------------------------------------
# ros2 param
# --------------------------------------------------------------------------------------


def _param_call(node, fqn: str, service: str, srv_name: str, request, timeout: float):
    import rcl_interfaces.srv as srvs

    client = node.create_client(getattr(srvs, srv_name), f"{fqn}/{service}")
    try:
        if not wait_for(node, client.service_is_ready, timeout):
            raise CliError(f"Wait for service timed out waiting for parameter services for "
                           f"node {fqn}")
        response = call_service(node, client, request, timeout)
        if response is None:
            raise CliError(f"Node {fqn} did not answer {service} within {timeout:g} s")
        return response
    finally:
        node.destroy_client(client)


def _list_parameters(node, fqn: str, timeout: float) -> list[str]:
    from rcl_interfaces.srv import ListParameters

    response = _param_call(node, fqn, "list_parameters", "ListParameters",
                           ListParameters.Request(), timeout)
    return sorted(response.result.names)


def _get_parameters(node, fqn: str, names: list[str], timeout: float):
    from rcl_interfaces.srv import GetParameters

    response = _param_call(node, fqn, "get_parameters", "GetParameters",
                           GetParameters.Request(names=names), timeout)
    return list(response.values)


def cmd_param_list(args) -> int:
    with ros_node() as node:
        if args.node_name:
            targets = [_wait_for_node(node, args.node_name, args.timeout)]
        else:
            spin_for(node, args.spin_time)
            services = dict(node.get_service_names_and_types())
            targets = [n for n in node_names(node) if f"{n}/list_parameters" in services]
        for fqn in targets:
            names = _list_parameters(node, fqn, args.timeout)
            if args.param_prefixes:
                names = [n for n in names if n.startswith(tuple(args.param_prefixes))]
            if not args.node_name:
                print(f"{fqn}:")
            if args.param_type:
                values = _get_parameters(node, fqn, names, args.timeout) if names else []
                for name, pv in zip(names, values):
                    kind = PARAMETER_TYPES.get(pv.type, ("not set",))[0]
                    print(f"  {name} (type: {kind})")
            else:
                for name in names:
                    print(f"  {name}")
    return 0


def cmd_param_get(args) -> int:
    with ros_node() as node:
        fqn = _wait_for_node(node, args.node_name, args.timeout)
        values = _get_parameters(node, fqn, [args.parameter_name], args.timeout)
    if not values or values[0].type not in PARAMETER_TYPES:
        raise CliError("Parameter not set.")
    value = values[0]
    print(format_parameter_value(value, args.hide_type))
    return 0


def cmd_param_set(args) -> int:
    from rcl_interfaces.msg import Parameter
    from rcl_interfaces.srv import SetParameters

    with ros_node() as node:
        fqn = _wait_for_node(node, args.node_name, args.timeout)
        current = _get_parameters(node, fqn, [args.parameter_name], args.timeout)
        value = parse_parameter_value(args.value, current[0].type if current else 0)
        request = SetParameters.Request(
            parameters=[Parameter(name=args.parameter_name, value=value)])
        response = _param_call(node, fqn, "set_parameters", "SetParameters", request,
                               args.timeout)
    result = response.results[0]
    if not result.successful:
        raise CliError("Set parameter failed" + (f": {result.reason}" if result.reason else ""))
    print("Set parameter successful")
    return 0


def cmd_param_dump(args) -> int:
    with ros_node() as node:
        fqn = _wait_for_node(node, args.node_name, args.timeout)
        names = _list_parameters(node, fqn, args.timeout)
        values = _get_parameters(node, fqn, names, args.timeout) if names else []
    params = {n: parameter_value_to_python(v) for n, v in zip(names, values)
              if v.type in PARAMETER_TYPES}
    sys.stdout.write(to_yaml(parameters_to_dump_dict(fqn, params)))
    return 0


def cmd_param_describe(args) -> int:
    from rcl_interfaces.srv import DescribeParameters

    with ros_node() as node:
        fqn = _wait_for_node(node, args.node_name, args.timeout)
        response = _param_call(node, fqn, "describe_parameters", "DescribeParameters",
                               DescribeParameters.Request(names=args.parameter_names),
                               args.timeout)
    for d in response.descriptors:
        print(f"Parameter name: {d.name}")
        print(f"  Type: {PARAMETER_TYPES.get(d.type, ('not set',))[0]}")
        if d.description:
            print(f"  Description: {d.description}")
        lines = []
        if d.read_only:
            lines.append("    Read only: true")
        for r in list(d.integer_range) + list(d.floating_point_range):
            lines += [f"    Min value: {r.from_value}", f"    Max value: {r.to_value}"]
            if r.step:
                lines.append(f"    Step: {r.step}")
        if d.additional_constraints:
            lines.append(f"    {d.additional_constraints}")
        if lines:
            print("  Constraints:")
            print("\n".join(lines))
    return 0


# --------------------------------------------------------------------------------------
# ros2 node
# --------------------------------------------------------------------------------------


def cmd_node_list(args) -> int:
    with ros_node() as node:
        spin_for(node, args.spin_time)
        names = node_names(node, include_hidden=args.all)
    if len(set(names)) != len(names):
        print("WARNING: Be aware that there are nodes in the graph that share an exact name, "
              "which can have unintended side effects.", file=sys.stderr)
    if args.count_nodes:
        print(len(names))
        return 0
    for name in names:
        print(name)
    return 0


def cmd_node_info(args) -> int:
    with ros_node() as node:
        fqn = _wait_for_node(node, args.node_name, args.timeout)
        spin_for(node, min(args.spin_time, 0.3))  # let its endpoints arrive too
        namespace, _, name = fqn.rpartition("/")
        namespace = namespace or "/"
        sections = [
            ("Subscribers", node.get_subscriber_names_and_types_by_node(name, namespace)),
            ("Publishers", node.get_publisher_names_and_types_by_node(name, namespace)),
            ("Service Servers", node.get_service_names_and_types_by_node(name, namespace)),
            ("Service Clients", node.get_client_names_and_types_by_node(name, namespace)),
        ]
    print(fqn)
    for title, entries in sections:
        print(f"  {title}:")
        for topic, types in sorted(entries):
            if args.include_hidden or not _is_hidden(topic):
                print(f"    {topic}: {', '.join(types)}")
    return 0


# --------------------------------------------------------------------------------------
# ros2 interface
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


def _add_spin_time(parser):
    parser.add_argument("--spin-time", type=float, default=DEFAULT_SPIN_TIME,
                        help="seconds to wait for discovery (default: %(default)s)")
    parser.add_argument("--no-daemon", action="store_true",
                        help="accepted for ros2cli compatibility (there is no daemon)")


def _add_timeout(parser, default=DEFAULT_TIMEOUT, what="the node"):
    parser.add_argument("--timeout", type=float, default=default,
                        help=f"seconds to wait for {what} (default: %(default)s)")


def _add_qos(parser):
    parser.add_argument("--qos-profile", choices=["system_default", "sensor_data"],
                        help="base QoS profile")
    parser.add_argument("--qos-depth", type=int, default=10, help="queue depth (default: 10)")
    parser.add_argument("--qos-history", choices=["system_default", "keep_last", "keep_all"])
    parser.add_argument("--qos-reliability",
                        choices=["system_default", "reliable", "best_effort"],
                        help="default: match the publishers")
    parser.add_argument("--qos-durability",
                        choices=["system_default", "transient_local", "volatile"],
                        help="default: match the publishers")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ros2", description="ros2 is an extensible command-line tool for ROS 2 "
        "(the CDP stack's own subset of ros2cli).")
    verbs = parser.add_subparsers(title="Commands", metavar="<command>")

    run = verbs.add_parser("run", help="Run a package specific executable")
    run.add_argument("--prefix", help="prefix command, e.g. 'gdb -ex run --args'")
    run.add_argument("package", help="name of the ROS package")
    run.add_argument("executable", help="name of the executable")
    run.add_argument("argv", nargs=argparse.REMAINDER,
                     help="arguments passed on to the executable (e.g. --ros-args ...)")
    run.set_defaults(func=cmd_run)

    topic = verbs.add_parser("topic", help="Various topic related sub-commands")
    topic_cmds = topic.add_subparsers(title="Commands", metavar="<command>")
    p = topic_cmds.add_parser("list", help="Output a list of available topics")
    p.add_argument("-t", "--show-types", action="store_true", help="also show the types")
    p.add_argument("-c", "--count-topics", action="store_true", help="only print the count")
    p.add_argument("--include-hidden-topics", action="store_true")
    _add_spin_time(p)
    p.set_defaults(func=cmd_topic_list)

    p = topic_cmds.add_parser("echo", help="Output messages from a topic")
    p.add_argument("topic_name", help="name of the topic, e.g. /chatter")
    p.add_argument("message_type", nargs="?",
                   help="type, e.g. std_msgs/msg/String (default: from the graph)")
    p.add_argument("--once", action="store_true", help="print the first message and exit")
    p.add_argument("--no-arr", action="store_true", help="don't print array fields")
    p.add_argument("--no-str", action="store_true", help="don't print string fields")
    p.add_argument("--field", help="print only this (dotted) field, e.g. pose.position")
    p.add_argument("-l", "--truncate-length", type=int, default=None,
                   help="cut arrays and strings after this many elements (default: print "
                        "everything)")
    p.add_argument("-f", "--full-length", action="store_true",
                   help="print arrays and strings in full (the default here)")
    _add_qos(p)
    _add_spin_time(p)
    _add_timeout(p, what="a publisher when no type is given")
    p.set_defaults(func=cmd_topic_echo)

    p = topic_cmds.add_parser("hz", help="Print the average publishing rate to screen")
    p.add_argument("topic_name")
    p.add_argument("-w", "--window", type=int, default=10000,
                   help="number of messages the statistics cover (default: %(default)s)")
    _add_qos(p)
    _add_timeout(p, what="the topic")
    p.set_defaults(func=cmd_topic_hz)

    p = topic_cmds.add_parser("info", help="Print information about a topic")
    p.add_argument("topic_name")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="list the nodes and QoS of every endpoint")
    _add_spin_time(p)
    _add_timeout(p, what="the topic")
    p.set_defaults(func=cmd_topic_info)

    p = topic_cmds.add_parser("pub", help="Publish a message to a topic")
    p.add_argument("topic_name")
    p.add_argument("message_type", help="e.g. std_msgs/msg/String")
    p.add_argument("values", nargs="?", default="", help="YAML, e.g. \"{data: hello}\"")
    p.add_argument("-r", "--rate", type=float, default=1.0, help="Hz (default: 1)")
    p.add_argument("-1", "--once", action="store_true", help="publish one message and exit")
    p.add_argument("-t", "--times", type=int, default=0, help="publish this many and exit")
    p.add_argument("-w", "--wait-matching-subscriptions", type=int, default=None,
                   help="wait for this many subscriptions (default: 1 with --once/--times)")
    p.add_argument("-p", "--print", dest="print_nth", type=int, default=1,
                   help="print every N-th message, 0 for none (default: 1)")
    p.add_argument("--keep-alive", type=float, default=0.1,
                   help="seconds to stay up after the last message (default: 0.1)")
    _add_qos(p)
    p.set_defaults(func=cmd_topic_pub)

    service = verbs.add_parser("service", help="Various service related sub-commands")
    service_cmds = service.add_subparsers(title="Commands", metavar="<command>")
    p = service_cmds.add_parser("list", help="Output a list of available services")
    p.add_argument("-t", "--show-types", action="store_true")
    p.add_argument("-c", "--count-services", action="store_true")
    p.add_argument("--include-hidden-services", action="store_true")
    _add_spin_time(p)
    p.set_defaults(func=cmd_service_list)

    p = service_cmds.add_parser("call", help="Call a service")
    p.add_argument("service_name", help="e.g. /replay/sample_batch")
    p.add_argument("service_type", help="e.g. std_srvs/srv/SetBool")
    p.add_argument("values", nargs="?", default="", help="YAML request, e.g. \"{data: true}\"")
    p.add_argument("-r", "--rate", type=float, default=None, help="repeat at this rate (Hz)")
    _add_timeout(p, what="the service")
    p.add_argument("--response-timeout", type=float, default=None,
                   help="seconds to wait for the response (default: forever)")
    p.set_defaults(func=cmd_service_call)

    param = verbs.add_parser("param", help="Various param related sub-commands")
    param_cmds = param.add_subparsers(title="Commands", metavar="<command>")
    p = param_cmds.add_parser("list", help="Output a list of available parameters")
    p.add_argument("node_name", nargs="?", help="node (default: all nodes)")
    p.add_argument("--param-type", action="store_true", help="also print the types")
    p.add_argument("--param-prefixes", nargs="+", default=[], help="only these prefixes")
    _add_spin_time(p)
    _add_timeout(p)
    p.set_defaults(func=cmd_param_list)

    p = param_cmds.add_parser("get", help="Get parameter")
    p.add_argument("node_name")
    p.add_argument("parameter_name")
    p.add_argument("--hide-type", action="store_true", help="print only the value")
    _add_timeout(p)
    p.set_defaults(func=cmd_param_get)

    p = param_cmds.add_parser("set", help="Set parameter")
    p.add_argument("node_name")
    p.add_argument("parameter_name")
    p.add_argument("value", help="parsed as YAML: 5, 0.5, true, text, [1, 2]")
    _add_timeout(p)
    p.set_defaults(func=cmd_param_set)

    p = param_cmds.add_parser("dump", help="Print the parameters of a node as YAML")
    p.add_argument("node_name")
    _add_timeout(p)
    p.set_defaults(func=cmd_param_dump)

    p = param_cmds.add_parser("describe", help="Show descriptive information about params")
    p.add_argument("node_name")
    p.add_argument("parameter_names", nargs="+")
    _add_timeout(p)
    p.set_defaults(func=cmd_param_describe)

    node = verbs.add_parser("node", help="Various node related sub-commands")
    node_cmds = node.add_subparsers(title="Commands", metavar="<command>")
    p = node_cmds.add_parser("list", help="Output a list of available nodes")
    p.add_argument("-a", "--all", action="store_true", help="also hidden nodes")
    p.add_argument("-c", "--count-nodes", action="store_true")
    _add_spin_time(p)
    p.set_defaults(func=cmd_node_list)

    p = node_cmds.add_parser("info", help="Output information about a node")
    p.add_argument("node_name")
    p.add_argument("--include-hidden", action="store_true")
    _add_spin_time(p)
    _add_timeout(p)
    p.set_defaults(func=cmd_node_info)

    interface = verbs.add_parser("interface", help="Show information about ROS interfaces")
    interface_cmds = interface.add_subparsers(title="Commands", metavar="<command>")
    p = interface_cmds.add_parser("show", help="Output the interface definition")
    p.add_argument("type", help="e.g. std_msgs/msg/String or std_srvs/srv/SetBool")
    p.add_argument("--no-comments", action="store_true")
    p.set_defaults(func=cmd_interface_show)

    for sub in (topic, service, param, node, interface):
        sub.set_defaults(func=None, _help=sub.print_help)
    parser.set_defaults(func=None, _help=parser.print_help)
    return parser


#: Commands whose normal end is Ctrl-C: exit status 0 then.
_STREAMING = {cmd_topic_echo, cmd_topic_hz, cmd_topic_pub}


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.func is None:
        args._help(sys.stderr)
        return 2
    try:
        return args.func(args) or 0
    except CliError as exc:
        print(exc, file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0 if args.func in _STREAMING else 130
    except BrokenPipeError:  # e.g. `ros2 topic echo /x | head`: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:  # rclpy is imported lazily: `ros2 run` does not need it
        if type(exc).__name__ != "ExternalShutdownException":  # Ctrl-C / SIGTERM in a spin
            raise
        return 0 if args.func in _STREAMING else 130


if __name__ == "__main__":
    sys.exit(main())
