"""ros2 node list | info."""
from __future__ import annotations

import sys

from .graph import _is_hidden, _wait_for_node, node_names, ros_node, spin_for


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
