"""ros2 action list | info | send_goal."""
from __future__ import annotations

import time

from .common import CliError
from .graph import _fq, _is_hidden, node_names, ros_node, spin_for, wait_for
from .messages import import_interface, message_from_yaml, message_to_yaml

#: action_msgs/msg/GoalStatus values, as ros2cli names them.
STATUS_NAMES = {0: "UNKNOWN", 1: "ACCEPTED", 2: "EXECUTING", 3: "CANCELING", 4: "SUCCEEDED",
                5: "CANCELED", 6: "ABORTED"}


def _actions(node) -> list[tuple[str, list[str]]]:
    from rclpy.action.graph import get_action_names_and_types

    return sorted((name, types) for name, types in get_action_names_and_types(node)
                  if not _is_hidden(name))


def _indent(text: str, spaces: int) -> str:
    return "\n".join(" " * spaces + line if line else line for line in text.splitlines())


def cmd_action_list(args) -> int:
    with ros_node() as node:
        spin_for(node, args.spin_time)
        actions = _actions(node)
    if args.count_actions:
        print(len(actions))
        return 0
    for name, types in actions:
        print(f"{name} [{', '.join(types)}]" if args.show_types else name)
    return 0


def _endpoints(node, action: str):
    """({server node: types}, {client node: types}) of one action."""
    from rclpy.action.graph import (get_action_client_names_and_types_by_node,
                                    get_action_server_names_and_types_by_node)

    servers, clients = {}, {}
    for fqn in node_names(node, include_hidden=False):
        namespace, _, name = fqn.rpartition("/")
        namespace = namespace or "/"
        for found, lookup in ((servers, get_action_server_names_and_types_by_node),
                              (clients, get_action_client_names_and_types_by_node)):
            for action_name, types in lookup(node, name, namespace):
                if action_name == action:
                    found[fqn] = types
    return servers, clients


def cmd_action_info(args) -> int:
    action = _fq(args.action_name)
    with ros_node() as node:
        if not wait_for(node, lambda: any(n == action for n, _ in _actions(node)), args.timeout):
            raise CliError(f"Action not found: '{action}' (waited {args.timeout:g} s)")
        spin_for(node, min(args.spin_time, 0.3))  # the endpoints of every node arrive too
        servers, clients = _endpoints(node, action)
    print(f"Action: {action}")
    for title, found in (("Action clients", clients), ("Action servers", servers)):
        print(f"{title}: {len(found)}")
        if args.count:
            continue
        for name, types in sorted(found.items()):
            print(f"    {name}" + (f" [{', '.join(types)}]" if args.show_types else ""))
    return 0


def _wait_future(node, future, timeout: float | None = None) -> bool:
    return bool(wait_for(node, future.done, timeout))


def cmd_action_send_goal(args) -> int:
    """Send one goal, print its feedback (-f) and result; Ctrl-C cancels the goal first."""
    from rclpy.action import ActionClient

    action = _fq(args.action_name)
    action_class = import_interface(args.action_type, "action")
    goal = message_from_yaml(action_class.Goal, args.goal)
    with ros_node(signal_handlers=False) as node:
        client = ActionClient(node, action_class, action)
        print("Waiting for an action server to become available...", flush=True)
        if not wait_for(node, client.server_is_ready, args.timeout):
            raise CliError(f"Action server '{action}' not available (waited {args.timeout:g} s)")
        print(f"Sending goal:\n{_indent(message_to_yaml(goal), 5)}\n", flush=True)

        def feedback(message):
            if args.feedback:
                print(f"Feedback:\n{_indent(message_to_yaml(message.feedback), 4)}\n",
                      flush=True)

        sent = client.send_goal_async(goal, feedback_callback=feedback)
        handle = None
        try:
            _wait_future(node, sent)
            handle = sent.result()
            if not handle.accepted:
                raise CliError("Goal was rejected.")
            print(f"Goal accepted with ID: {bytes(handle.goal_id.uuid).hex()}\n", flush=True)
            result = handle.get_result_async()
            _wait_future(node, result)
        except KeyboardInterrupt:
            if handle is None or not handle.accepted:
                raise
            print("Canceling goal...", flush=True)
            canceling = handle.cancel_goal_async()
            deadline = time.monotonic() + args.timeout
            _wait_future(node, canceling, args.timeout)
            result = handle.get_result_async()
            if not _wait_future(node, result, max(0.0, deadline - time.monotonic())):
                raise CliError("Goal canceled, but no result came within "
                               f"{args.timeout:g} s") from None
        answer = result.result()
    status = STATUS_NAMES.get(answer.status, str(answer.status))
    print(f"Result:\n{_indent(message_to_yaml(answer.result), 4)}\n")
    print(f"Goal finished with status: {status}")
    return 0 if status in ("SUCCEEDED", "CANCELED") else 1
