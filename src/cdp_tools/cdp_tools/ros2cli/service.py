"""ros2 service list | call."""
from __future__ import annotations

import time

from .common import CliError
from .messages import import_interface, message_from_yaml
from .graph import _fq, _is_hidden, call_service, ros_node, spin_for, wait_for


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
