"""ros2 lifecycle nodes | get | set | list: a managed node's state and transitions, over its
lifecycle_msgs services (<node>/get_state, change_state, get_available_transitions,
get_transition_graph)."""
from __future__ import annotations

from .common import CliError
from .graph import _fq, call_service, node_names, ros_node, spin_for, wait_for

GET_STATE_TYPE = "lifecycle_msgs/srv/GetState"


def lifecycle_nodes(node, include_hidden: bool = False) -> list[str]:
    """The nodes that serve <node>/get_state of lifecycle_msgs' type."""
    services = dict(node.get_service_names_and_types())
    return [name for name in node_names(node, include_hidden)
            if GET_STATE_TYPE in services.get(f"{name}/get_state", [])]


def _call(node, srv_class, service: str, request, timeout: float):
    client = node.create_client(srv_class, service)
    try:
        if not wait_for(node, client.service_is_ready, timeout):
            raise CliError(f"Node not found or not a lifecycle node: '{service.rsplit('/', 1)[0]}'"
                           f" ({service} not available, waited {timeout:g} s)")
        response = call_service(node, client, request, timeout)
        if response is None:
            raise CliError(f"No response from '{service}' within {timeout:g} s")
        return response
    finally:
        node.destroy_client(client)


def _state(node, name: str, timeout: float):
    from lifecycle_msgs.srv import GetState

    return _call(node, GetState, f"{name}/get_state", GetState.Request(), timeout).current_state


def _transitions(node, name: str, timeout: float, whole_graph: bool = False):
    from lifecycle_msgs.srv import GetAvailableTransitions

    service = f"{name}/get_transition_graph" if whole_graph else \
        f"{name}/get_available_transitions"
    return _call(node, GetAvailableTransitions, service, GetAvailableTransitions.Request(),
                 timeout).available_transitions


def cmd_lifecycle_nodes(args) -> int:
    with ros_node() as node:
        spin_for(node, args.spin_time)
        names = lifecycle_nodes(node, args.include_hidden_nodes)
    if args.count_nodes:
        print(len(names))
        return 0
    for name in names:
        print(name)
    return 0


def cmd_lifecycle_get(args) -> int:
    with ros_node() as node:
        if args.node_name:
            state = _state(node, _fq(args.node_name), args.timeout)
            print(f"{state.label} [{state.id}]")
            return 0
        spin_for(node, args.spin_time)
        for name in lifecycle_nodes(node, args.include_hidden_nodes):
            state = _state(node, name, args.timeout)
            print(f"{name}: {state.label} [{state.id}]")
    return 0


def cmd_lifecycle_set(args) -> int:
    """The transition by label or id, as the node offers it from its current state; the
    node's own answer decides success."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    name = _fq(args.node_name)
    with ros_node() as node:
        available = _transitions(node, name, args.timeout)
        wanted = [t.transition for t in available
                  if t.transition.label == args.transition or str(t.transition.id) ==
                  args.transition]
        if not wanted:
            offered = ", ".join(f"{t.transition.label} [{t.transition.id}]" for t in available)
            raise CliError(f"Unknown transition requested, available ones are: {offered or 'none'}")
        request = ChangeState.Request(transition=Transition(id=wanted[0].id))
        response = _call(node, ChangeState, f"{name}/change_state", request, args.timeout)
    if not response.success:
        raise CliError("Transitioning failed")
    print("Transitioning successful")
    return 0


def cmd_lifecycle_list(args) -> int:
    name = _fq(args.node_name)
    with ros_node() as node:
        transitions = _transitions(node, name, args.timeout, whole_graph=args.all)
    for t in transitions:
        print(f"- {t.transition.label} [{t.transition.id}]\n\tStart: {t.start_state.label}\n"
              f"\tGoal: {t.goal_state.label}")
    return 0
