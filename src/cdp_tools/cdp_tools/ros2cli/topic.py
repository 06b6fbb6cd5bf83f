"""ros2 topic list | echo | hz | info | pub."""
from __future__ import annotations

import statistics
import sys
import time
from collections import deque

from .common import CliError
from .messages import (_plain_value, get_field, import_interface, message_from_yaml,
                       message_to_yaml, resolve_field_path, to_yaml)
from .graph import _fq, _is_hidden, _qos_from_args, ros_node, spin_for, topic_types, wait_for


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
