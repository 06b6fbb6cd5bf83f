"""The project's own ``ros2`` command: the parts of ros2cli this stack needs.

ros2cli cannot be installed here (it is not on PyPI), so this module offers the same syntax
and, as far as practical, the same output for::

    ros2 run <package> <executable> [args ...]
    ros2 topic list | echo | hz | info | pub
    ros2 service list | call
    ros2 param list | get | set | dump | describe
    ros2 node list | info
    ros2 interface show
    ros2 lifecycle nodes | get | set | list
    ros2 action list | info | send_goal

Run it as ``python -m cdp_tools.ros2cli ...`` (the venv's ``ros2`` wrapper does that). One
module per verb (run, topic, service, param, node, interface, lifecycle, action) on shared
helpers (messages, values, graph); cli builds the parser.

There is no daemon: every command starts its own hidden node (``_ros2cli_<pid>``) and waits
for discovery by polling the ROS graph, a short while (``--spin-time``) for the commands that
print a snapshot of the graph, up to ``--timeout`` for the ones that wait for one topic,
service or node.

The two conversions at the heart of it are plain functions, usable and tested without ROS
running: :func:`message_to_yaml` (message -> ros2cli-style YAML) and
:func:`set_message_fields` (YAML mapping -> message, validated field by field).
"""
from __future__ import annotations

from .cli import build_parser, main
from .common import CliError, FieldError
from .messages import (element_type, get_field, import_interface, message_from_yaml,
                       message_to_dict, message_to_yaml, parse_yaml_mapping, resolve_field_path,
                       set_message_fields, to_yaml, type_name_of)
from .values import (format_parameter_value, parameter_value_to_python, parameters_to_dump_dict,
                     parse_parameter_value, python_to_parameter_value)

__all__ = ["CliError", "FieldError", "build_parser", "element_type", "format_parameter_value",
           "get_field", "import_interface", "main", "message_from_yaml", "message_to_dict",
           "message_to_yaml", "parameter_value_to_python", "parameters_to_dump_dict",
           "parse_parameter_value", "parse_yaml_mapping", "python_to_parameter_value",
           "resolve_field_path", "set_message_fields", "to_yaml", "type_name_of"]
