"""A flood of refused messages into a run's namespace, from one keyless process (no ROS
import at module level): what the flood bench and the flood test send.

    python -m cdp_tools.flood NAMESPACE RUN_ID KINDS [--seconds S]

It records one of the run's episodes (then a few more as it goes), then publishes Episode messages as fast as it can,
the kinds in turn: `unsigned` (no run id), `forged` (this run's id, a tag made without the
key), `varied_names` (unsigned, a new sender name each message) and `recorded` (the run's own
episodes, authentic, sent again). On SIGINT or after S seconds it prints one JSON line:
{"sent": N, "seconds": T, "per_s": R}.
"""
from __future__ import annotations

import argparse
import json
import signal
import threading
import time

KINDS = ("unsigned", "forged", "varied_names", "recorded")


def flood(ns: str, run_id: str, kinds: list[str], duration_s: float) -> None:
    """Record a few of the run's episodes, then send as fast as one process can until
    SIGINT or duration_s; print the count."""
    import rclpy
    from cdp_msgs.msg import Episode
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from rclpy.signals import SignalHandlerOptions

    from cdp_bridge.auth import MessageAuth
    from cdp_core.auth import new_run_key

    # SIGINT and SIGTERM only set a flag: rclpy's own handler would shut the context down
    # under a publish, which then raises instead of ending the loop with the count printed.
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("flooder")
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    recorded: list = []
    forged_sequence = 10**6

    def record(msg):  # the run's own episodes, not this process's flood coming back
        if msg.run_id == run_id and msg.sequence != forged_sequence:
            recorded.append(msg)

    node.create_subscription(Episode, f"{ns}/episodes", record, qos)
    pub = node.create_publisher(Episode, f"{ns}/episodes", qos)
    while not recorded and not stop.is_set():  # a template; more are taken as it goes
        rclpy.spin_once(node, timeout_sec=0.5)
    if not recorded:
        print(json.dumps({"sent": 0, "seconds": 0.0, "per_s": 0}), flush=True)
        return
    forger = MessageAuth(new_run_key())
    fields = list(recorded[0].get_fields_and_field_types())

    def copy(real, **change):
        msg = Episode(**{f: getattr(real, f) for f in fields})
        for name, value in change.items():
            setattr(msg, name, value)
        return msg

    real = recorded[0]
    made = {"unsigned": copy(real, source="intruder", run_id="", auth=[]),
            "forged": forger.sign(copy(real, sequence=forged_sequence))}
    made["forged"].run_id = run_id
    sent, start, k = 0, time.monotonic(), 0
    deadline = start + duration_s
    while not stop.is_set() and time.monotonic() < deadline:
        kind = kinds[k % len(kinds)]
        k += 1
        if kind == "varied_names":
            msg = made["unsigned"]
            msg.source = f"intruder_{k}"
        elif kind == "recorded":
            msg = recorded[k % len(recorded)]
        else:
            msg = made[kind]
        pub.publish(msg)
        sent += 1
        if sent % 1000 == 0 and len(recorded) < 64:
            rclpy.spin_once(node, timeout_sec=0.0)  # record a few more
    elapsed = time.monotonic() - start
    print(json.dumps({"sent": sent, "seconds": round(elapsed, 1),
                      "per_s": round(sent / max(elapsed, 1e-9))}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("namespace")
    ap.add_argument("run_id")
    ap.add_argument("kinds", help=f"comma-separated, of {', '.join(KINDS)}")
    ap.add_argument("--seconds", type=float, default=3600.0)
    args = ap.parse_args()
    kinds = args.kinds.split(",")
    unknown = set(kinds) - set(KINDS)
    if unknown:
        ap.error(f"unknown kinds {sorted(unknown)}; the kinds are {', '.join(KINDS)}")
    flood(args.namespace, args.run_id, kinds, args.seconds)


if __name__ == "__main__":
    main()
