"""Chaos benchmark: a FetchPush-v4 run that has a random node killed (SIGKILL) or stopped
(SIGSTOP, a hang) every --every-s seconds, side by side with a clean run of the same seed.

    scripts/bench.sh chaos [--epochs 6] [--cycles 10] [--every-s 90] [--fault-seed 0]

Reports for each run: epochs finished, restarts by the supervisor (and why), test success
per epoch, the episodes the env nodes published and the replay node accepted (summed over
each process's last /diagnostics report, so up to a second stale for a killed process), and
the episodes the replay node holds at the end (its last snapshot plus its episode log, read
back the way a restart reads them). Writes bench/results/chaos.json.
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
                    self.latest[(status.name.lstrip("/"), values.get("pid", ""))] = values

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


def one_run(label: str, run_dir: str, args, recorder: DiagnosticsRecorder,
            chaos: bool) -> dict:
    recorder.clear()
    cmd = [os.path.join(ROOT, "scripts", "run.sh"), CONFIG, "--run-dir", run_dir,
           "--set", f"learner_node.n_epochs={args.epochs}",
           "--set", f"learner_node.n_cycles={args.cycles}",
           "--hang-timeout-s", str(args.hang_timeout_s), "--max-restarts", "20"]
    out_path = run_dir + ".out"
    start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=open(out_path, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)
    faults = []
    rng = random.Random(args.fault_seed)
    next_fault = start + args.every_s
    while proc.poll() is None:
        time.sleep(1.0)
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
    text = open(out_path).read()
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    time.sleep(2.0)  # the last reports
    return {
        "run": label, "exit_code": proc.returncode, "wall_s": round(wall, 1),
        "epochs_finished": len(rows), "faults": faults,
        "restarts": len(re.findall(r"restarting it in", text)),
        "killed_as_hung": len(re.findall(r"is hung:", text)),
        "test_success": [round(float(r["test_success_rate"]), 3) for r in rows],
        "episodes_trained": int(rows[-1]["episodes"]) if rows else 0,
        "episodes_published": recorder.total("env_node", "episodes_published"),
        "episodes_accepted": recorder.total("replay_node", "accepted_episodes"),
        "episodes_held_at_end": episodes_held(run_dir),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--cycles", type=int, default=10, help="cycles per epoch")
    ap.add_argument("--every-s", type=float, default=90.0, help="seconds between faults")
    ap.add_argument("--hang-timeout-s", type=float, default=20.0)
    ap.add_argument("--fault-seed", type=int, default=0, help="seed of the fault schedule")
    args = ap.parse_args()
    recorder = DiagnosticsRecorder()
    results = {"machine": f"{os.cpu_count()} cores", "date": time.strftime("%Y-%m-%d"),
               "config": os.path.relpath(CONFIG, ROOT), "epochs": args.epochs,
               "cycles_per_epoch": args.cycles, "fault_every_s": args.every_s,
               "hang_timeout_s": args.hang_timeout_s, "runs": []}
    try:
        with tempfile.TemporaryDirectory(prefix="chaos_") as tmp:
            for label, chaos in (("clean", False), ("chaos", True)):
                r = one_run(label, os.path.join(tmp, label), args, recorder, chaos)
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
              f"{r['episodes_trained']}; test success {r['test_success']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
