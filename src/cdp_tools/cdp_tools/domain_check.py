"""Which runs are live on this ROS domain? What scripts/run.sh asks before it starts.

    python -m cdp_tools.domain_check RUN_DIR [--part NODE,NODE] [--listen-s S]

Every node of the stack reports on /diagnostics once a second (cdp_bridge.health) under its
full name, /cdp_<run id>/<node>, so this listens there for a few seconds: a live node is
heard, while a killed one that the DDS graph may still list for its lease is not.
Another run's nodes are reported and cost this run nothing but bandwidth and CPU: each run
has its own namespace and key (cdp_core.auth), so their messages never meet. This run's own
nodes already live (the same run folder started twice) refuse the start, since two copies of
one node would both feed the run: for a whole run (the default) any of its nodes, for part of
a run (--part: one host of a multi-host run, scripts/run.sh --nodes) only the nodes it starts.
A run folder without a key yet is a new run: nothing of it can be live. Run before anything
is written to the folder, so that a refused start changes nothing.
Exit status 0: the start may go on; 3: this run's nodes are live already.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import time

from cdp_core.auth import KEY_FILE, load_run_key, namespace_of

STACK_NODE = re.compile(r"^(/cdp_[0-9a-f]+)/(replay_node|learner_node|env_node_\d+)$")


def heard_nodes(listen_s: float) -> dict[tuple[str, str], tuple[str, str]]:
    """{(namespace, node name): (host, pid)} of the stack's nodes heard on /diagnostics."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    from cdp_bridge.health import DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, value_of

    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "--disable-external-lib-logs"])
    heard: dict[tuple[str, str], tuple[str, str]] = {}
    try:
        node = rclpy.create_node("cdp_domain_check", context=context,
                                 start_parameter_services=False)

        def on_report(msg):
            for status in msg.status:
                match = STACK_NODE.match(status.name)
                if match:
                    heard[match.groups()] = (status.hardware_id, value_of(status, "pid") or "?")

        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_report, DIAGNOSTICS_QOS)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + listen_s
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    return heard


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", help="the run's folder (its run.key names its namespace)")
    ap.add_argument("--part", default="",
                    help="part of a multi-host run: the comma-separated nodes it starts, the "
                         "only names that conflict")
    ap.add_argument("--listen-s", type=float, default=2.5,
                    help="how long to listen (nodes report once a second; default 2.5)")
    args = ap.parse_args(argv)
    key_path = os.path.join(args.run_dir, KEY_FILE)
    own = namespace_of(load_run_key(key_path)) if os.path.exists(key_path) else None
    part = [n for n in args.part.split(",") if n]
    heard = heard_nodes(args.listen_s)
    domain = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    others = sorted({ns for ns, _ in heard if ns != own})
    if others:
        print(f"[run] other runs are live on ROS_DOMAIN_ID={domain} (namespaces "
              f"{', '.join(others)}): this run is isolated from them by its own namespace "
              "and key; they share bandwidth and CPU only", file=sys.stderr)
    conflicts = sorted(name for ns, name in heard
                       if ns == own and (not part or name in part))
    if not conflicts:
        return 0
    names = ", ".join(f"{n} (host {heard[own, n][0]}, pid {heard[own, n][1]})"
                      for n in conflicts)
    print(f"this run ({args.run_dir}, namespace {own}) is already live on "
          f"ROS_DOMAIN_ID={domain}: {names} reported on /diagnostics. A second copy of a node "
          "would feed the run twice: stop the running one first, or start a new run in "
          "another --run-dir.", file=sys.stderr)
    return 3


if __name__ == "__main__":
    sys.exit(main())
