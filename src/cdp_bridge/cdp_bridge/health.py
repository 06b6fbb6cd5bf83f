"""Node health on /diagnostics (diagnostic_msgs/DiagnosticArray, the ROS convention).

Each node publishes one DiagnosticStatus a period: name = the node's full name, hardware_id
= the host, message = what the node is doing or waiting for, values = its counters plus
`loop_age_s` (seconds since its main loop last made a step) and `pid`. The supervisor reads
loop_age_s and the time since the last message to tell a hung node (see cdp_tools.supervise).
`ros2 topic echo /diagnostics` shows them live. A node that finds another node of its own full
name on the domain (a copy started by hand, a stale process) says so loudly, at level error:
both would feed the run.
"""
from __future__ import annotations

import os
import socket
import threading
import time
from typing import Callable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

DIAGNOSTICS_TOPIC = "/diagnostics"
DIAGNOSTICS_QOS = QoSProfile(depth=20, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE)
LEVELS = {"ok": DiagnosticStatus.OK, "warn": DiagnosticStatus.WARN,
          "error": DiagnosticStatus.ERROR}
LOOP_AGE_KEY = "loop_age_s"
WAITING_FOR_POLICY_KEY = "waiting_for_policy"  # env nodes: "true" while blocked on the lead

# A node's report: (level "ok" / "warn" / "error", message, counters).
Report = tuple[str, str, dict[str, object]]


class Health:
    """Publishes `report()` on /diagnostics every period_s; `beat()` marks a main-loop step.

    The timer runs in the node's executor, so a node whose executor is stuck (or a stopped
    process) goes silent, and a node whose main loop is stuck reports a growing loop_age_s.
    """

    def __init__(self, node, report: Callable[[], Report], period_s: float = 1.0,
                 callback_group=None):
        self.node = node
        self.report = report
        self.last_beat = time.monotonic()
        self.started = self.last_beat
        self.hostname = socket.gethostname()
        self._lock = threading.Lock()
        self.namesakes = 0  # other nodes with this node's full name, at the last look
        self._next_look = 0.0
        self.publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        node.create_timer(period_s, self.publish, callback_group=callback_group)

    def beat(self) -> None:
        self.last_beat = time.monotonic()

    def status(self) -> DiagnosticStatus:
        try:
            level, message, values = self.report()
        except Exception as err:  # a report must never take the node down
            level, message, values = "error", f"health report failed: {err!r}", {}
        now = time.monotonic()
        if self.namesakes:
            level = "error"
            message = (f"{self.namesakes + 1} nodes named {self.node.get_fully_qualified_name()} "
                       f"on this domain; {message}")
        values = {**values, LOOP_AGE_KEY: f"{now - self.last_beat:.1f}",
                  "uptime_s": f"{now - self.started:.0f}", "pid": os.getpid()}
        return DiagnosticStatus(
            level=LEVELS[level], name=self.node.get_fully_qualified_name(), message=message,
            hardware_id=self.hostname,
            values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()])

    def look_for_namesakes(self) -> None:
        """Every 10 s: count the other nodes on the domain with this node's full name."""
        now = time.monotonic()
        if now < self._next_look:
            return
        self._next_look = now + 10.0
        me = (self.node.get_name(), self.node.get_namespace())
        try:
            found = sum(1 for entry in self.node.get_node_names_and_namespaces() if entry == me)
        except Exception:  # the graph is not available while shutting down
            return
        namesakes = max(0, found - 1)
        if namesakes and not self.namesakes:
            self.node.get_logger().error(
                f"{namesakes} other node(s) named {self.node.get_fully_qualified_name()} are on "
                "this ROS domain: a copy of this node (started twice, or a stale process) feeds "
                "the same run; stop it")
        self.namesakes = namesakes

    def publish(self) -> None:
        self.look_for_namesakes()
        msg = DiagnosticArray(status=[self.status()])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        with self._lock:
            self.publisher.publish(msg)


def value_of(status: DiagnosticStatus, key: str) -> str | None:
    for kv in status.values:
        if kv.key == key:
            return kv.value
    return None


def loop_age_of(status: DiagnosticStatus) -> float | None:
    try:
        return float(value_of(status, LOOP_AGE_KEY))
    except (TypeError, ValueError):
        return None
