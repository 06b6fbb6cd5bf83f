"""ros2 bag record | play | info | reindex, for rosbag2 folders with MCAP storage
(cdp_core.bag): any topic, recorded and played as the CDR bytes on the wire."""
from __future__ import annotations

import os
import sys
import time

from cdp_core.bag import (BagError, BagWriter, parse_qos, read_messages, read_metadata,
                          readable_counts, reindex)

from .common import CliError
from .graph import _fq, _is_hidden, _qos_from_args, ros_node, wait_for
from .messages import import_interface


def _size(path: str) -> str:
    total = sum(os.path.getsize(os.path.join(path, n)) for n in os.listdir(path))
    for unit in ("B", "KiB", "MiB", "GiB"):
        if total < 1024 or unit == "GiB":
            return f"{total:.1f} {unit}" if unit != "B" else f"{total} B"
        total /= 1024
    return ""


def _stamp(ns: int) -> str:
    seconds = ns / 1e9
    return (time.strftime("%b %e %Y %H:%M:%S", time.gmtime(seconds))
            + f".{int(ns % 1_000_000_000) // 1_000_000:03d} ({seconds:.9f})")


def cmd_bag_info(args) -> int:
    try:
        info = read_metadata(args.bag)
        readable, cut = readable_counts(args.bag)
    except BagError as err:
        raise CliError(str(err)) from None
    if cut is not None:  # metadata.yaml has its last flush's counts: say what can be read
        for name, topic in info.topics.items():
            topic.count = readable.get(name, 0)
    lines = [
        "Files:             " + ("\n                   ".join(f.path for f in info.files)),
        f"Bag size:          {_size(args.bag)}",
        "Storage id:        mcap",
        "ROS Distro:        jazzy",
        f"Duration:          {(info.end_ns - info.start_ns) / 1e9:.9f}s",
        f"Start:             {_stamp(info.start_ns)}",
        f"End:               {_stamp(info.end_ns)}",
        f"Messages:          {info.message_count}",
    ]
    topics = list(info.topics.values())
    for i, t in enumerate(topics):
        head = "Topic information: " if i == 0 else "                   "
        lines.append(f"{head}Topic: {t.name} | Type: {t.type} | Count: {t.count} | "
                     "Serialization Format: cdr")
    if not topics:
        lines.append("Topic information: ")
    if cut is not None:
        lines.append(f"Damaged:           {cut.describe(args.bag)}; the counts above are the "
                     "messages that can be read")
    print("\n".join(lines))
    return 0


def cmd_bag_reindex(args) -> int:
    try:
        info = reindex(args.bag)
    except BagError as err:
        raise CliError(str(err)) from None
    print(f"reindexed {args.bag}: {len(info.files)} file(s), {info.message_count} messages")
    return 0


def _matching_qos(publishers, depth: int = 1000):
    """A QoS that matches every publisher (topic echo's rule: reliable only if all are,
    transient-local only if all are), with a deep history."""
    from types import SimpleNamespace

    return _qos_from_args(SimpleNamespace(qos_profile=None, qos_depth=depth,
                                          qos_reliability=None, qos_durability=None,
                                          qos_history=None), publishers)


def cmd_bag_record(args) -> int:
    """Subscribe (raw CDR) to the topics as they appear and write what arrives, stamped
    with its arrival time, until Ctrl-C or SIGTERM; the bag is then closed complete."""
    import rclpy

    from cdp_bridge.bag import message_definition, qos_of

    if not args.topics and not args.all:
        raise CliError("name the topics to record, or -a/--all")
    wanted = {_fq(t) for t in args.topics}
    out = args.output or time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")
    try:
        bag = BagWriter(out, split_bytes=args.max_bag_size or (1 << 62))
    except BagError as err:
        raise CliError(str(err)) from None
    counts: dict[str, int] = {}
    try:
        with ros_node() as node:
            subscribed: set[str] = set()

            def subscribe_new() -> None:
                for topic, types in node.get_topic_names_and_types():
                    if topic in subscribed or not (args.all or topic in wanted):
                        continue
                    if args.all and _is_hidden(topic) and not args.include_hidden_topics:
                        continue
                    publishers = node.get_publishers_info_by_topic(topic)
                    if not publishers or len(types) != 1:
                        continue  # not yet published, or ambiguous (ros2 bag skips it too)
                    type_name = types[0]
                    try:
                        msg_class = import_interface(type_name)
                        definition = message_definition(type_name)
                    except (CliError, OSError, LookupError) as err:
                        print(f"[record] skipping {topic}: {err}", file=sys.stderr)
                        subscribed.add(topic)
                        continue
                    qos = _matching_qos(publishers)
                    bag.add_topic(topic, type_name, definition, qos_of(qos))
                    counts[topic] = 0

                    def on_message(data, topic=topic):
                        bag.write(topic, data)
                        counts[topic] += 1
                    node.create_subscription(msg_class, topic, on_message, qos, raw=True)
                    subscribed.add(topic)
                    print(f"[record] subscribed to {topic} ({type_name})", file=sys.stderr)

            print(f"[record] recording to {out}", file=sys.stderr)
            deadline = time.monotonic() + args.max_duration if args.max_duration else None
            next_look = 0.0
            while deadline is None or time.monotonic() < deadline:
                if time.monotonic() >= next_look:
                    subscribe_new()
                    next_look = time.monotonic() + args.polling_interval
                rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        bag.close()
        print(f"[record] {out}: " + (", ".join(f"{t} {n}" for t, n in counts.items())
                                     or "nothing recorded"), file=sys.stderr)
    return 0


def _remaps(pairs) -> dict[str, str]:
    out = {}
    for pair in pairs or ():
        old, sep, new = pair.partition(":=")
        if not sep or not old or not new:
            raise CliError(f"--remap takes FROM:=TO, not {pair!r}")
        out[_fq(old)] = _fq(new)
    return out


def _ack_window(node, publishers, window: int) -> int:
    """How many messages --no-loss may leave unacknowledged: `window`, or half the smallest
    history of the matched subscriptions where DDS reports it (Fast DDS reports 0, unknown,
    for other processes' endpoints), so that a reliable KEEP_LAST reader whose node takes
    what arrives within an acknowledgement round never overwrites an unread one. Waiting
    for each message alone would cost a DDS heartbeat (0.1-3 s) per message."""
    from rclpy.qos import HistoryPolicy

    depths = [s.qos_profile.depth for p in publishers.values()
              for s in node.get_subscriptions_info_by_topic(p.topic_name)
              if s.qos_profile.history == HistoryPolicy.KEEP_LAST and s.qos_profile.depth > 0]
    return max(1, min([window] + [d // 2 for d in depths]))


def _play_qos(topic):
    """The QoS the bag says the topic's publishers offered (a latched TaskSpec is published
    latched again, so that a transient-local subscriber matches it), else reliable and
    volatile with a deep history."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    recorded = parse_qos(topic.qos) or {}
    latched = recorded.get("durability") == "transient_local"
    return QoSProfile(history=HistoryPolicy.KEEP_LAST,
                      depth=max(1, recorded.get("depth") or 1) if latched else 1000,
                      reliability=(ReliabilityPolicy.BEST_EFFORT
                                   if recorded.get("reliability") == "best_effort"
                                   else ReliabilityPolicy.RELIABLE),
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


def cmd_bag_play(args) -> int:
    """Publish a bag's messages (raw CDR, in recorded order) at --rate times the recorded
    pace, or with --no-loss as fast as every subscriber acknowledges them."""
    import rclpy
    from rclpy.duration import Duration

    if not args.rate > 0:
        raise CliError(f"--rate must be > 0, not {args.rate}")
    if args.ack_window < 1:
        raise CliError(f"--ack-window must be >= 1, not {args.ack_window}")
    remap = _remaps(args.remap)
    try:
        info = read_metadata(args.bag)
    except BagError as err:
        raise CliError(str(err)) from None
    topics = [t for t in info.topics.values()
              if not args.topics or t.name in {_fq(x) for x in args.topics}]
    if not topics:
        raise CliError(f"{args.bag} holds none of the topics {args.topics}")
    played = 0
    latched = {t.name for t in topics if (parse_qos(t.qos) or {}).get("durability")
               == "transient_local"}
    with ros_node() as node:
        publishers = {t.name: node.create_publisher(import_interface(t.type),
                                                    remap.get(t.name, t.name), _play_qos(t))
                      for t in topics}
        need = args.wait_for_subscriptions
        waited: set[str] = set()
        started = first = None
        window, unacked = _ack_window(node, publishers, args.ack_window), 0
        try:
            for topic, _type, data, log_time in read_messages(args.bag, list(publishers)):
                publisher = publishers[topic]
                # A latched topic (a TaskSpec) is kept for late subscribers: published at
                # once, it lets them start and subscribe to the rest, which is waited for.
                if need and topic not in latched and topic not in waited:
                    if not wait_for(node, lambda: publisher.get_subscription_count() >= need,
                                    args.timeout):
                        raise CliError(f"fewer than {need} subscription(s) to {topic} matched "
                                       f"within {args.timeout:g} s")
                    waited.add(topic)
                if args.no_loss:
                    if unacked >= window:
                        for p in publishers.values():
                            while not p.wait_for_all_acked(Duration(seconds=1)):
                                rclpy.spin_once(node, timeout_sec=0)
                        unacked = 0
                    publisher.publish(data)
                    unacked += 1
                else:
                    if first is None:
                        started, first = time.monotonic(), log_time
                    due = started + (log_time - first) / 1e9 / args.rate
                    while (left := due - time.monotonic()) > 0:
                        rclpy.spin_once(node, timeout_sec=min(left, 0.05))
                    publisher.publish(data)
                played += 1
        except BagError as err:
            raise CliError(f"{err} (after {played} messages)") from None
        for publisher in publishers.values():  # what is in flight reaches the subscribers
            publisher.wait_for_all_acked(Duration(seconds=5))
    print(f"[play] {played} messages from {args.bag}", file=sys.stderr)
    return 0
