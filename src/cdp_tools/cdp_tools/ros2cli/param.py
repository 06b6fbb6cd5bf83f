"""ros2 param list | get | set | dump | describe."""
from __future__ import annotations

import sys

from .common import CliError
from .messages import to_yaml
from .values import (PARAMETER_TYPES, format_parameter_value, parameter_value_to_python,
                     parameters_to_dump_dict, parse_parameter_value)
from .graph import _wait_for_node, call_service, node_names, ros_node, spin_for, wait_for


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
