"""Across-hosts benchmark: a FetchReach-v4 run split over two network namespaces (the
replay node and the learner on "host" A, an env node on B; cdp_tools.netns), on a clean
link, with 5% frame loss each way, and with 5% loss plus 20 ms delay each way; for the
shipped Fast DDS profile (config/fastdds.xml) and for the profile before it (the same
discovery settings on Fast DDS's built-in transports: 64 KB UDP datagrams, default socket
buffers and heartbeats). Then the same profiles on one host (FetchPush-v4, shared memory),
and many env nodes on one host.

    scripts/bench.sh hosts [--cycles 10] [--epochs 2] [--timeout-s 420] [--many 16]

Reports per run: seconds per training cycle, test success, the episodes the env node
published (its /diagnostics, read on its host) and the replay node holds at the end (read
back the way its restart reads them), and the frames the link dropped. Many env nodes: the
time until every env node has published, episodes per second, published against held.
Writes bench/results/hosts.json. Needs root (`ip netns`, `tc`).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET


from cdp_core.replay import read_held
from cdp_core.training import read_csv
from cdp_tools.netns import TwoHosts, episodes_published
from cdp_tools.processes import stop_group
from cdp_tools.runcmd import run_command

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

REACH = os.path.join(ROOT, "config", "FetchReach-v4.yaml")
PUSH = os.path.join(ROOT, "config", "FetchPush-v4.yaml")
SHIPPED = os.path.join(ROOT, "config", "fastdds.xml")
NS = "{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}"
LINKS = (("clean", 0.0, 0.0), ("5% loss", 0.05, 0.0), ("5% loss, 20 ms delay", 0.05, 0.020))


def profile_before(path: str) -> None:
    """The shipped profile without its transport and writer settings (the one before)."""
    ET.register_namespace("", NS.strip("{}"))
    tree = ET.parse(SHIPPED)
    root = tree.getroot()
    for tag in ("transport_descriptors", "data_writer"):
        for element in root.findall(NS + tag):
            root.remove(element)
    rtps = root.find(f"{NS}participant/{NS}rtps")
    for tag in ("userTransports", "useBuiltinTransports"):
        for element in rtps.findall(NS + tag):
            rtps.remove(element)
    tree.write(path, xml_declaration=True, encoding="UTF-8")


def cycles_done(run_dir: str, n_cycles: int) -> int:
    """Training cycles finished so far, from the learner's log."""
    try:
        text = open(os.path.join(run_dir, "logs", "learner_node.log")).read()
    except FileNotFoundError:
        return 0
    epochs = len(read_csv(os.path.join(run_dir, "progress.csv"))) if os.path.exists(
        os.path.join(run_dir, "progress.csv")) else 0
    last = [int(c) for e, c in re.findall(r"epoch (\d+) cycle (\d+)/", text) if int(e) == epochs]
    return epochs * n_cycles + (max(last) if last else 0)


def published_on(hosts: TwoHosts, host: str, env: dict) -> int | None:
    """episodes_published from the env node's /diagnostics, read on its own host."""
    out = subprocess.run(hosts.exec(host) + ["ros2", "topic", "echo", "/diagnostics", "--once"],
                         capture_output=True, text=True, timeout=120, env=env)
    return episodes_published(out.stdout)


def split_run(tmp: str, name: str, profile: str, loss: float, delay_s: float, args,
              subnet: int) -> dict:
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
           "FASTRTPS_DEFAULT_PROFILES_FILE": profile}
    dir_a, dir_b = os.path.join(tmp, name, "a"), os.path.join(tmp, name, "b")
    sets = {"learner_node.n_epochs": args.epochs, "learner_node.n_cycles": args.cycles}
    with TwoHosts(tag=f"h{subnet}", subnet=subnet, delay_s=delay_s) as hosts:
        hosts.set_loss(loss)
        os.makedirs(os.path.join(tmp, name))
        start = time.monotonic()
        part_a = subprocess.Popen(
            hosts.exec("A") + run_command(ROOT, [REACH], dir_a, sets,
                                          ["--workers", "1", "--nodes", "replay_node,learner_node"]),
            env=env, stdout=open(dir_a + ".out", "w"), stderr=subprocess.STDOUT,
            start_new_session=True)
        part_b = subprocess.Popen(
            hosts.exec("B") + run_command(ROOT, [REACH], dir_b, sets,
                                          ["--workers", "1", "--nodes", "env_node_0"]),
            env=env, stdout=open(dir_b + ".out", "w"), stderr=subprocess.STDOUT,
            start_new_session=True)
        finished = True
        try:
            part_a.wait(timeout=args.timeout_s)
        except subprocess.TimeoutExpired:
            finished = False
        elapsed = time.monotonic() - start
        done = cycles_done(dir_a, args.cycles)
        stop_group(part_a, timeout=30)
        published = published_on(hosts, "B", env)
        stop_group(part_b, timeout=30)
        dropped = hosts.dropped()
    rows = read_csv(os.path.join(dir_a, "progress.csv")) if os.path.exists(
        os.path.join(dir_a, "progress.csv")) else []
    held, _ = read_held(os.path.join(dir_a, "checkpoints", "replay.npz"), "FetchReach-v4")
    # Epoch 0 includes start-up and discovery: later epochs give the steady s/cycle.
    steady = [r["epoch_time_s"] / args.cycles for r in rows[1:]]
    return {"finished": finished and part_a.returncode == 0, "elapsed_s": elapsed,
            "cycles_done": done, "s_per_cycle": (sum(steady) / len(steady) if steady else
                                                 elapsed / max(done, 1)),
            "test_success": [r["test_success_rate"] for r in rows],
            "published": published, "held": held.buffer.stored_total,
            "frames_dropped": dropped}


def one_host(tmp: str, name: str, profile: str, cycles: int) -> dict:
    run_dir = os.path.join(tmp, name)
    env = {**os.environ, "FASTRTPS_DEFAULT_PROFILES_FILE": profile}
    out = subprocess.run(run_command(ROOT, [PUSH], run_dir, {"learner_node.n_epochs": 3,
                                                             "learner_node.n_cycles": cycles}),
                         env=env, capture_output=True, text=True, timeout=3600)
    if out.returncode != 0:
        raise RuntimeError(out.stdout[-3000:] + out.stderr[-3000:])
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    return {"s_per_epoch": sum(r["epoch_time_s"] for r in rows[1:]) / (len(rows) - 1)}


def log_times(path: str, pattern: str) -> list[float]:
    """Seconds since the epoch of the log lines matching pattern."""
    import datetime as dt
    out = []
    for line in open(path):
        if re.search(pattern, line):
            stamp = re.search(r"\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d+)\]", line)
            if stamp:
                out.append(dt.datetime.strptime(stamp.group(1), "%Y-%m-%d %H:%M:%S.%f")
                           .timestamp())
    return out


def many_env_nodes(tmp: str, n: int, cycles: int) -> dict:
    run_dir = os.path.join(tmp, f"many{n}")
    start = time.time()
    out = subprocess.run(run_command(ROOT, [REACH], run_dir,
                                     {"env_node.n_envs": 1, "learner_node.n_epochs": 2,
                                      "learner_node.n_cycles": cycles}, ["--workers", str(n)]),
                         capture_output=True, text=True, timeout=3600)
    if out.returncode != 0:
        raise RuntimeError(out.stdout[-3000:] + out.stderr[-3000:])
    logs = os.path.join(run_dir, "logs")
    first, published = [], 0
    for k in range(n):
        path = os.path.join(logs, f"env_node_{k}.log")
        first.extend(log_times(path, r"published the first")[:1])
        found = re.findall(r"stopping: published (\d+) episodes", open(path).read())
        published += int(found[-1]) if found else 0
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    held, _ = read_held(os.path.join(run_dir, "checkpoints", "replay.npz"), "FetchReach-v4")
    return {"env_nodes": n, "all_publishing_after_s": (max(first) - start
                                                       if len(first) == n else None),
            "env_nodes_publishing": len(first),
            "episodes_per_s": rows[-1]["episodes"] / rows[-1]["wall_time_s"],
            "published": published, "held": held.buffer.stored_total,
            "test_success": [r["test_success_rate"] for r in rows]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=10, help="training cycles an epoch")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--timeout-s", type=float, default=420.0, help="per split run")
    ap.add_argument("--many", type=int, default=16, help="env nodes of the many-node run")
    ap.add_argument("--only", choices=("split", "one-host", "many"), action="append",
                    help="run only these parts (default: all)")
    ap.add_argument("--links", choices=[name for name, _, _ in LINKS], action="append",
                    help="split runs on these links only (default: all)")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "hosts.json"),
                    help="results file")
    args = ap.parse_args()
    parts = args.only or ["split", "one-host", "many"]
    results: dict = {"machine": f"{os.cpu_count()} cores", "date": time.strftime("%Y-%m-%d")}
    out_path = args.out
    os.makedirs(os.path.dirname(out_path), exist_ok=True)

    def save():  # after each part: a later failure keeps what was measured
        with open(out_path, "w") as f:
            json.dump(results, f, indent=2)

    with tempfile.TemporaryDirectory() as tmp:
        before = os.path.join(tmp, "fastdds-before.xml")
        profile_before(before)
        profiles = (("before", before), ("shipped", SHIPPED))
        if "split" in parts:
            results["split"] = []
            for k, (link, loss, delay) in enumerate(LINKS):
                if args.links and link not in args.links:
                    continue
                for j, (label, path) in enumerate(profiles):
                    r = split_run(tmp, f"split{k}{j}", path, loss, delay, args, 240 + 2 * k + j)
                    results["split"].append({"link": link, "profile": label, **r})
                    print(f"{link:<22} {label:<8} {r['s_per_cycle']:6.2f} s/cycle "
                          f"({r['cycles_done']} cycles, finished {r['finished']}), success "
                          f"{r['test_success']}, published {r['published']}, held {r['held']}, "
                          f"frames dropped {r['frames_dropped']}", flush=True)
                    save()
        if "one-host" in parts:
            results["one_host"] = {}
            for label, path in profiles:
                r = one_host(tmp, f"one{label}", path, 4)
                results["one_host"][label] = r
                print(f"one host, FetchPush, {label}: {r['s_per_epoch']:.1f} s/epoch", flush=True)
            results["one_host"]["shipped_over_before"] = (
                results["one_host"]["shipped"]["s_per_epoch"]
                / results["one_host"]["before"]["s_per_epoch"])
            save()
        if "many" in parts:
            r = many_env_nodes(tmp, args.many, args.cycles)
            results["many_env_nodes"] = r
            print(f"{args.many} env nodes: all publishing after {r['all_publishing_after_s']} s, "
                  f"{r['episodes_per_s']:.2f} episodes/s, published {r['published']}, "
                  f"held {r['held']}, success {r['test_success']}", flush=True)
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
