"""Chaos benchmark: FetchPush-v4 runs of one seed side by side: a clean one; one that has a
random node killed (SIGKILL) or stopped (SIGSTOP, a hang) every --every-s seconds; and one
with strangers on its domain: every --every-s seconds 20 in-bound extreme episodes from an
"intruder" (unsigned), 100 spoofing env_node_0 (its real incarnation, this run's id, a tag
made without the key), a forged policy, and the run's own messages recorded and sent again
(its first policy, its newest test request, every TestResult and 20 episodes seen so far),
while a second run (FetchReach) trains on the same domain throughout.

    scripts/bench.sh chaos [--epochs 6] [--cycles 10] [--every-s 90] [--fault-seed 0]
                           [--runs clean,chaos,strangers]

Reports for each run: epochs finished, restarts by the supervisor (and why), test success
per epoch, the episodes the env nodes published and the replay node accepted (summed over
each process's last /diagnostics report, so up to a second stale for a killed process), and
the episodes the replay node holds at the end (its last snapshot plus its episode log, read
back the way a restart reads them), and what the run's nodes refused as not the run's
(refused_not_this_run). Writes bench/results/chaos.json.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time


from cdp_core.training import read_csv
from cdp_tools.cpu_split import latest_pids
from cdp_tools.runcmd import run_command

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CONFIG = os.path.join(ROOT, "config", "FetchPush-v4.yaml")


class DiagnosticsRecorder:
    """The latest /diagnostics values of every (node, pid): counts per process."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from cdp_bridge.health import DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC
        from cdp_bridge.nodeutil import BackgroundSpin

        rclpy.init()
        self.node = rclpy.create_node("bench_chaos")
        self.latest: dict[tuple[str, str], dict[str, str]] = {}
        self.lock = threading.Lock()

        def on_message(msg):
            with self.lock:
                for status in msg.status:
                    values = {kv.key: kv.value for kv in status.values}
                    # /cdp_<run id>/<node>: several runs may share the domain
                    self.latest[(status.name, values.get("pid", ""))] = values

        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_message,
                                      DIAGNOSTICS_QOS)
        self.spin = BackgroundSpin(self.node)

    def total(self, prefix: str, key: str) -> int:
        with self.lock:
            return sum(int(v.get(key, 0)) for (name, _), v in self.latest.items()
                       if name.startswith(prefix))

    def clear(self) -> None:
        with self.lock:
            self.latest.clear()

    def close(self) -> None:
        import rclpy

        self.spin.stop()
        self.node.destroy_node()
        rclpy.shutdown()


def episodes_held(run_dir: str) -> int:
    """What a restarted replay node would hold: the last snapshot plus the episode log."""
    from cdp_core.replay import read_held

    memory, _ = read_held(os.path.join(run_dir, "checkpoints", "replay.npz"), "FetchPush-v4")
    return int(memory.buffer.stored_total)


class Strangers:
    """Another process on the run's domain: it copies one of the run's real episodes and
    sends in-bound extremes, spoofs and a forged policy into the run's namespace."""

    def __init__(self, recorder: DiagnosticsRecorder, run_dir: str):
        from cdp_msgs.msg import Episode, PolicyParams, TestResult
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        from cdp_bridge.auth import MessageAuth
        from cdp_bridge.convert import POLICY_QOS, REPORT_QOS
        from cdp_core.auth import ensure_run_key, namespace_of, new_run_key

        os.makedirs(run_dir, exist_ok=True)
        key = ensure_run_key(run_dir)  # made now, so the namespace is known before the start
        ns = namespace_of(key)
        self.run_id = MessageAuth(key).run_id
        self.forger = MessageAuth(new_run_key())
        self.node = recorder.node
        self.real: list = []
        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.Episode, self.PolicyParams = Episode, PolicyParams
        self.sub = self.node.create_subscription(Episode, f"{ns}/episodes", self.real.append, qos)
        self.pub = self.node.create_publisher(Episode, f"{ns}/episodes", qos)
        self.policy_pub = self.node.create_publisher(PolicyParams, f"{ns}/policy", POLICY_QOS)
        self.policies: list = []
        self.results: list = []
        self.subs = [self.node.create_subscription(PolicyParams, f"{ns}/policy",
                                                   self.policies.append, qos),
                     self.node.create_subscription(TestResult, f"{ns}/test_results",
                                                   self.results.append, qos)]
        self.result_pub = self.node.create_publisher(TestResult, f"{ns}/test_results",
                                                     REPORT_QOS)
        self.sent = {"intruder_episodes": 0, "spoofed_episodes": 0, "forged_policies": 0,
                     "recorded_policies": 0, "recorded_test_results": 0,
                     "recorded_episodes": 0}
        self.sequence = 100_000

    def strike(self) -> None:
        if not self.real:
            return
        real = self.real[-1]
        fields = list(real.get_fields_and_field_types())

        def copy(**change):
            msg = self.Episode(**{f: getattr(real, f) for f in fields})
            for name, value in change.items():
                setattr(msg, name, value)
            return msg

        extreme = dict(observations=[99.0] * len(real.observations),
                       achieved_goals=[9.9] * len(real.achieved_goals),
                       desired_goals=[9.9] * len(real.desired_goals),
                       actions=[0.99] * len(real.actions))
        for _ in range(20):
            self.sequence += 1
            self.pub.publish(copy(source="intruder", sequence=self.sequence, run_id="",
                                  auth=[], **extreme))
        for _ in range(100):
            self.sequence += 1
            msg = self.forger.sign(copy(sequence=self.sequence, **extreme))
            msg.run_id = self.run_id
            self.pub.publish(msg)
        policy = self.forger.sign(self.PolicyParams(version=10**6, env_id=real.env_id))
        policy.run_id = self.run_id
        self.policy_pub.publish(policy)
        self.sent["intruder_episodes"] += 20
        self.sent["spoofed_episodes"] += 100
        self.sent["forged_policies"] += 1
        # The run's own messages, recorded and sent again.
        recorded = [p for p in self.policies[:1]]
        recorded += [p for p in self.policies if p.test_epoch >= 0][-1:]
        for msg in recorded:
            self.policy_pub.publish(msg)
        distinct = {(r.source, r.incarnation, r.epoch, r.policy_sequence): r
                    for r in list(self.results)}  # our own copies come back too
        for msg in distinct.values():
            self.result_pub.publish(msg)
        for msg in self.real[:20]:
            self.pub.publish(msg)
        self.sent["recorded_policies"] += len(recorded)
        self.sent["recorded_test_results"] += len(distinct)
        self.sent["recorded_episodes"] += len(self.real[:20])

    def close(self) -> None:
        self.node.destroy_subscription(self.sub)
        for sub in self.subs:
            self.node.destroy_subscription(sub)
        self.node.destroy_publisher(self.result_pub)
        self.node.destroy_publisher(self.pub)
        self.node.destroy_publisher(self.policy_pub)


def one_run(label: str, run_dir: str, args, recorder: DiagnosticsRecorder,
            chaos: bool = False, strangers: bool = False) -> dict:
    from cdp_core.auth import ensure_run_key, namespace_of

    recorder.clear()
    os.makedirs(run_dir, exist_ok=True)
    ns = namespace_of(ensure_run_key(run_dir))  # the run's nodes' names begin with it
    intruder = Strangers(recorder, run_dir) if strangers else None
    neighbour = None
    if strangers:  # a second run on the same domain, all along
        neighbour = subprocess.Popen(
            run_command(ROOT, ["config/FetchReach-v4.yaml"], run_dir + "-neighbour",
                        {"learner_node.n_epochs": 1000}),
            stdout=open(run_dir + "-neighbour.out", "w"), stderr=subprocess.STDOUT,
            start_new_session=True)
    cmd = run_command(ROOT, [CONFIG], run_dir, {"learner_node.n_epochs": args.epochs,
                                                "learner_node.n_cycles": args.cycles},
                      ["--hang-timeout-s", str(args.hang_timeout_s), "--max-restarts", "20"])
    out_path = run_dir + ".out"
    start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=open(out_path, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)
    faults = []
    rng = random.Random(args.fault_seed)
    next_fault = start + args.every_s
    while proc.poll() is None:
        time.sleep(1.0)
        if intruder is not None and time.monotonic() >= next_fault:
            intruder.strike()
            next_fault = time.monotonic() + args.every_s
        if chaos and time.monotonic() >= next_fault:
            pids = latest_pids(run_dir)
            if pids:
                node = rng.choice(sorted(pids))
                how = "SIGSTOP" if node.startswith("env_node") and rng.random() < 0.5 else "SIGKILL"
                try:
                    os.kill(pids[node], getattr(signal, how))
                    faults.append({"t_s": round(time.monotonic() - start), "node": node,
                                   "signal": how})
                    print(f"[{label}] t={faults[-1]['t_s']} s: {how} {node}", flush=True)
                except ProcessLookupError:
                    pass
            next_fault = time.monotonic() + args.every_s
    wall = time.monotonic() - start
    if neighbour is not None:
        os.killpg(neighbour.pid, signal.SIGTERM)
        neighbour.wait(timeout=120)
    text = open(out_path).read()
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    time.sleep(2.0)  # the last reports
    result = {
        "run": label, "exit_code": proc.returncode, "wall_s": round(wall, 1),
        "epochs_finished": len(rows), "faults": faults,
        "restarts": len(re.findall(r"restarting it in", text)),
        "killed_as_hung": len(re.findall(r"is hung:", text)),
        "test_success": [round(float(r["test_success_rate"]), 3) for r in rows],
        "episodes_trained": int(rows[-1]["episodes"]) if rows else 0,
        "episodes_published": recorder.total(f"{ns}/env_node", "episodes_published"),
        "episodes_accepted": recorder.total(f"{ns}/replay_node", "accepted_episodes"),
        "episodes_held_at_end": episodes_held(run_dir),
        "refused_not_this_run": {node: recorder.total(f"{ns}/{node}", "refused_not_this_run")
                                 for node in ("replay_node", "learner_node", "env_node")},
        "refused_of_this_run": {"learner_node": recorder.total(f"{ns}/learner_node",
                                                               "refused_of_this_run"),
                                "replay_node": recorder.total(f"{ns}/replay_node",
                                                              "rejected_episodes"),
                                "env_node_policies_stale": recorder.total(f"{ns}/env_node",
                                                                          "policies_stale")},
        **({"strangers_sent": intruder.sent} if intruder is not None else {}),
    }
    if intruder is not None:
        intruder.close()
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--cycles", type=int, default=10, help="cycles per epoch")
    ap.add_argument("--every-s", type=float, default=90.0, help="seconds between faults")
    ap.add_argument("--hang-timeout-s", type=float, default=20.0)
    ap.add_argument("--fault-seed", type=int, default=0, help="seed of the fault schedule")
    ap.add_argument("--runs", default="clean,chaos,strangers",
                    help="which runs, in order: clean, chaos, strangers")
    args = ap.parse_args()
    recorder = DiagnosticsRecorder()
    results = {"machine": f"{os.cpu_count()} cores", "date": time.strftime("%Y-%m-%d"),
               "config": os.path.relpath(CONFIG, ROOT), "epochs": args.epochs,
               "cycles_per_epoch": args.cycles, "fault_every_s": args.every_s,
               "hang_timeout_s": args.hang_timeout_s, "runs": []}
    try:
        with tempfile.TemporaryDirectory(prefix="chaos_") as tmp:
            for label in args.runs.split(","):
                r = one_run(label, os.path.join(tmp, label), args, recorder,
                            chaos=label == "chaos", strangers=label == "strangers")
                print(json.dumps(r), flush=True)
                results["runs"].append(r)
    finally:
        recorder.close()
    os.makedirs(os.path.join(ROOT, "bench", "results"), exist_ok=True)
    with open(os.path.join(ROOT, "bench", "results", "chaos.json"), "w") as f:
        json.dump(results, f, indent=2)
    for r in results["runs"]:
        print(f"{r['run']:>6}: exit {r['exit_code']}, {r['epochs_finished']} epochs in "
              f"{r['wall_s']:.0f} s, {len(r['faults'])} faults, {r['restarts']} restarts "
              f"({r['killed_as_hung']} hung), published {r['episodes_published']}, accepted "
              f"{r['episodes_accepted']}, held {r['episodes_held_at_end']}, trained on "
              f"{r['episodes_trained']}; refused as not the run's "
              f"{r['refused_not_this_run']}; test success {r['test_success']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
