"""Start a run's nodes and keep them running: what scripts/run.sh runs once the params exist.

    python -m cdp_tools.supervise RUN_DIR NODE [NODE ...] [--max-restarts N] [--window-s S]

Each node runs as `ros2 run <package> <executable> -r __node:=NODE --params-file
RUN_DIR/params/NODE.yaml`, its output appended to RUN_DIR/logs/NODE.log. A node that exits
(crash, kill -9) is restarted, like ROS launch's respawn, after a backoff of 1, 2, 4 ... s (at
most 30 s), while the others go on:
  - an env node with a fresh seed stream (seed + 7919 x restarts), so that it does not repeat
    its episodes; it is a new incarnation to the replay node and the learner;
  - the learner from its latest checkpoint (resume), which rolls the run back to the last
    epoch end; its CSV drops rows logged after that checkpoint;
  - the replay node from its latest saved buffer (resume).
A node that exits more than --max-restarts times within --window-s seconds ends the run (the
reason is printed), as do Ctrl-C / SIGTERM (every node is stopped) and the learner finishing
(exit 0). Exit status: 0 when training finished, 1 when a node kept failing, 130 when
interrupted. RUN_DIR/pids lists every process started, a line per start (the newest wins).
"""
from __future__ import annotations

import argparse
import collections
import os
import signal
import subprocess
import sys
import time

PACKAGES = {"replay_node": ("cdp_replay_node", "replay_node"),
            "learner_node": ("cdp_learner_node", "learner_node"),
            "env_node": ("cdp_env_node", "env_node")}
ENV_SEED_STRIDE = 7919  # a prime: restarted env nodes' seeds never meet another node's


def executable_of(node: str) -> tuple[str, str]:
    return PACKAGES["env_node" if node.startswith("env_node_") else node]


def _default_signals() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def say(text: str, err: bool = False) -> None:
    print(f"[run] {text}", file=sys.stderr if err else sys.stdout, flush=True)


class Supervisor:
    def __init__(self, run_dir: str, nodes: list[str], max_restarts: int, window_s: float):
        self.run_dir = run_dir
        self.nodes = nodes
        self.max_restarts = max_restarts
        self.window_s = window_s
        self.procs: dict[str, subprocess.Popen] = {}
        self.restarts: dict[str, collections.deque] = {n: collections.deque() for n in nodes}
        self.count: dict[str, int] = {n: 0 for n in nodes}
        self.due: dict[str, float] = {}  # node -> when to restart it
        self.stopping = False

    def extra_params(self, node: str) -> list[str]:
        """What a restart changes: resume from saved state; an env node's seed stream."""
        restarts = self.count[node]
        if not restarts:
            return []
        if node.startswith("env_node_"):
            import yaml

            with open(os.path.join(self.run_dir, "params", f"{node}.yaml")) as f:
                seed = int(yaml.safe_load(f)[node]["ros__parameters"].get("seed", 0))
            return ["-p", f"seed:={seed + ENV_SEED_STRIDE * restarts}"]
        return ["-p", "resume:=true"]

    def start(self, node: str) -> None:
        package, executable = executable_of(node)
        cmd = ["ros2", "run", package, executable, "--ros-args", "-r", f"__node:={node}",
               "--params-file", os.path.join(self.run_dir, "params", f"{node}.yaml"),
               *self.extra_params(node)]
        log = open(os.path.join(self.run_dir, "logs", f"{node}.log"), "a")
        if self.count[node]:
            log.write(f"[run] restart {self.count[node]} of {node}: {' '.join(cmd[4:])}\n")
            log.flush()
        # Nodes get the default SIGINT handling back (not the ignore this process may have
        # inherited), so that Ctrl-C of the run's group reaches them.
        self.procs[node] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                            preexec_fn=_default_signals)
        log.close()
        with open(os.path.join(self.run_dir, "pids"), "a") as f:
            f.write(f"{node} {self.procs[node].pid}\n")

    def stop_all(self, grace_s: float = 5.0) -> None:
        self.stopping = True
        live = [p for p in self.procs.values() if p.poll() is None]
        for proc in live:
            proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace_s
        for proc in live:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def on_exit(self, node: str, code: int) -> int | None:
        """React to a node's exit; the run's exit status when it ends the run."""
        if node == "learner_node" and code == 0:
            say("training finished")
            return 0
        now = time.monotonic()
        recent = self.restarts[node]
        while recent and now - recent[0] > self.window_s:
            recent.popleft()
        tail = self.log_tail(node)
        if len(recent) >= self.max_restarts:
            say(f"{node} exited with code {code} and has failed {len(recent) + 1} times in "
                f"{self.window_s:.0f} s; giving up. See {self.run_dir}/logs/{node}.log", err=True)
            print(tail, file=sys.stderr, flush=True)
            return 1
        recent.append(now)
        self.count[node] += 1
        delay = min(30.0, 2.0 ** (len(recent) - 1))
        say(f"{node} exited with code {code}; restarting it in {delay:.0f} s "
            f"(restart {self.count[node]}); the other nodes go on", err=True)
        print(tail, file=sys.stderr, flush=True)
        self.due[node] = now + delay
        return None

    def log_tail(self, node: str, lines: int = 8) -> str:
        try:
            with open(os.path.join(self.run_dir, "logs", f"{node}.log")) as f:
                return "".join(f.readlines()[-lines:]).rstrip()
        except OSError:
            return ""

    def run(self) -> int:
        with open(os.path.join(self.run_dir, "pids"), "w"):
            pass
        for node in self.nodes:
            self.start(node)
        say(f"started {' '.join(self.nodes)}")
        while True:
            for node, proc in list(self.procs.items()):
                if node in self.due:
                    continue
                code = proc.poll()
                if code is not None:
                    status = self.on_exit(node, code)
                    if status is not None:
                        self.stop_all()
                        return status
            now = time.monotonic()
            for node, when in list(self.due.items()):
                if now >= when:
                    del self.due[node]
                    self.start(node)
            time.sleep(0.2)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("nodes", nargs="+")
    ap.add_argument("--max-restarts", type=int, default=3,
                    help="restarts of one node allowed within --window-s (default 3)")
    ap.add_argument("--window-s", type=float, default=600.0,
                    help="the window of --max-restarts, in seconds (default 600)")
    args = ap.parse_args(argv)
    supervisor = Supervisor(os.path.abspath(args.run_dir), args.nodes, args.max_restarts,
                            args.window_s)

    signals = []

    def interrupted(signum, _frame):
        # Ctrl-C reaches this process twice (the group's SIGINT and run.sh's SIGTERM): only
        # the first one interrupts, so that the stop of every node is never cut short.
        signals.append(signum)
        if len(signals) == 1:
            raise KeyboardInterrupt

    # Set explicitly: run.sh starts this in the background, where SIGINT comes ignored.
    signal.signal(signal.SIGINT, interrupted)
    signal.signal(signal.SIGTERM, interrupted)
    try:
        return supervisor.run()
    except KeyboardInterrupt:
        say("interrupted; stopping all nodes", err=True)
        supervisor.stop_all()
        return 130


if __name__ == "__main__":
    sys.exit(main())
