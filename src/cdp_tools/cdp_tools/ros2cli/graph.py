"""The command's own hidden node and polling the ROS graph."""
from __future__ import annotations

import contextlib
import os
import time

from .common import CliError, POLL_PERIOD


def _fq(name: str) -> str:
    """Fully qualified topic/service/node name: a leading '/' added when missing."""
    return name if name.startswith("/") else "/" + name


def _is_hidden(name: str) -> bool:
    return any(part.startswith("_") for part in name.split("/") if part)


def _node_fqn(name: str, namespace: str) -> str:
    return namespace.rstrip("/") + "/" + name


@contextlib.contextmanager
def ros_node(signal_handlers: bool = True):
    """rclpy initialised and one hidden node for the command; shut down on the way out.
    signal_handlers false: Ctrl-C is Python's KeyboardInterrupt and the context stays valid,
    so the command can still talk (cancel a goal) before it ends."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=["ros2cli"], signal_handler_options=SignalHandlerOptions.ALL
               if signal_handlers else SignalHandlerOptions.NO)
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
