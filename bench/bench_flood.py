"""Flood benchmark: what a flood of refused messages costs a run, side by side with a clean
run of the same config and seed. One keyless process (a child of this script) sends Episode
messages into the run's namespace as fast as it can: unsigned, with a tag made without the
key (this run's id), under sender names that change with every message, and copies of the
run's own recorded episodes (authentic duplicates), in turn.

    scripts/bench.sh flood [--config config/FetchReach-v4.yaml] [--epochs 3] [--kinds ...]

Reports, for each run: wall time per epoch (and the flood run's over the clean run's), the
flood's send rate, the episodes each env node published against those the replay node holds
(its snapshot plus episode log), log lines and bytes each node wrote, and each node's
resident memory at the end. Writes bench/results/flood.json.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from cdp_tools.flood import KINDS  # noqa: E402
from cdp_tools.runcmd import run_command


def rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def one_run(label: str, run_dir: str, args, kinds: list[str] | None) -> dict:
    from cdp_bridge.auth import MessageAuth
    from cdp_core.auth import ensure_run_key, namespace_of
    from cdp_core.replay import read_held
    from cdp_core.training import read_csv

    os.makedirs(run_dir, exist_ok=True)
    key = ensure_run_key(run_dir)
    ns = namespace_of(key)
    cmd = run_command(ROOT, [args.config], run_dir, {"learner_node.n_epochs": args.epochs})
    start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=open(run_dir + ".out", "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)
    flooder = None
    if kinds:
        flooder = subprocess.Popen(
            [sys.executable, "-m", "cdp_tools.flood", ns, MessageAuth(key).run_id,
             ",".join(kinds)],
            stdout=subprocess.PIPE, text=True, start_new_session=True)
    pids_file = os.path.join(run_dir, "pids")
    rss: dict[str, float] = {}
    while proc.poll() is None:
        time.sleep(1.0)
        if os.path.exists(pids_file):  # the latest RSS of each node, as it runs
            for line in open(pids_file):
                name, pid = line.split()
                value = rss_mb(int(pid))
                if value == value:
                    rss[name] = value
    wall = time.monotonic() - start
    flood_report = {}
    if flooder is not None:
        flooder.send_signal(signal.SIGINT)
        out, _ = flooder.communicate(timeout=60)
        flood_report = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    logs = {}
    for name in sorted(os.listdir(os.path.join(run_dir, "logs"))):
        path = os.path.join(run_dir, "logs", name)
        if os.path.isfile(path):
            text = open(path, errors="replace").read()
            logs[name] = {"lines": text.count("\n"), "bytes": len(text.encode())}
    ros_logs = os.path.join(run_dir, "logs", "ros")
    ros_bytes = sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(ros_logs)
                    for f in fs) if os.path.isdir(ros_logs) else 0
    _, admission = read_held(os.path.join(run_dir, "checkpoints", "replay.npz"),
                             args.env_id)
    held = {f"{src}@{inc}": seen.prefix + len(seen.above)
            for (src, inc), seen in admission.seen.items()}
    published = {}
    for name in logs:
        if name.startswith("env_node_"):
            text = open(os.path.join(run_dir, "logs", name)).read()
            for n, inc in re.findall(r"stopping: published (\d+) episodes \(incarnation (\d+)\)",
                                     text):
                published[f"{name[:-4]}@{inc}"] = int(n)
    return {"run": label, "exit_code": proc.returncode, "wall_s": round(wall, 1),
            "epochs": len(rows),
            "epoch_time_s": [round(float(r["epoch_time_s"]), 1) for r in rows],
            "test_success": [round(float(r["test_success_rate"]), 3) for r in rows],
            "flood": flood_report, "episodes_published": published, "episodes_held": held,
            "not_held": {k: published[k] - held.get(k, 0) for k in published},
            "logs": logs, "ros_log_bytes": ros_bytes,
            "rss_mb_at_end": {k: round(v, 1) for k, v in rss.items()}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=os.path.join(ROOT, "config", "FetchReach-v4.yaml"))
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--kinds", default=",".join(KINDS),
                    help=f"what the flood sends, in turn: {', '.join(KINDS)}")
    args = ap.parse_args()
    import yaml

    with open(args.config) as f:
        args.env_id = yaml.safe_load(f)["/**"]["ros__parameters"]["env_id"]
    kinds = args.kinds.split(",")
    results = {"machine": f"{os.cpu_count()} cores", "date": time.strftime("%Y-%m-%d"),
               "config": os.path.relpath(args.config, ROOT), "epochs": args.epochs,
               "kinds": kinds, "runs": []}
    with tempfile.TemporaryDirectory(prefix="flood_") as tmp:
        for label, flood_kinds in (("clean", None), ("flood", kinds)):
            r = one_run(label, os.path.join(tmp, label), args, flood_kinds)
            print(json.dumps(r), flush=True)
            results["runs"].append(r)
    clean, flooded = results["runs"]
    ratio = (sum(flooded["epoch_time_s"]) / max(1, flooded["epochs"])) / max(
        1e-9, sum(clean["epoch_time_s"]) / max(1, clean["epochs"]))
    results["epoch_time_ratio"] = round(ratio, 2)
    os.makedirs(os.path.join(ROOT, "bench", "results"), exist_ok=True)
    with open(os.path.join(ROOT, "bench", "results", "flood.json"), "w") as f:
        json.dump(results, f, indent=2)
    for r in results["runs"]:
        print(f"{r['run']:>5}: {r['epochs']} epochs, {r['epoch_time_s']} s an epoch, "
              f"success {r['test_success']}, not held {r['not_held']}, "
              f"flood {r['flood'].get('per_s', 0)}/s, log lines "
              f"{ {k: v['lines'] for k, v in r['logs'].items()} }, ros logs "
              f"{r['ros_log_bytes']} B, RSS {r['rss_mb_at_end']} MB")
    print(f"flood epoch time / clean epoch time: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
