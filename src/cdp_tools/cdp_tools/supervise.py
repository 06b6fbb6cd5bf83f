"""Start a run's nodes and keep them running: what scripts/run.sh runs once the params exist.

    python -m cdp_tools.supervise RUN_DIR NODE [NODE ...] [--max-restarts N] [--window-s S]

Each node runs as `ros2 run <package> <executable> -r __node:=NODE --params-file
RUN_DIR/params/NODE.yaml` would run it (the executable that command finds, started directly:
the wrapper costs half a CPU-second a start), its output appended to RUN_DIR/logs/NODE.log.
A node that exits (crash, kill -9) is restarted, like ROS launch's respawn, after a backoff
of 1, 2, 4 ... s (at most 30 s), while the others go on:
  - an env node with a fresh seed stream (seed + 7919 x restarts), so that it does not repeat
    its episodes; it is a new incarnation to the replay node and the learner;
  - the learner from its latest checkpoint (resume), which rolls the run back to the last
    epoch end; its CSV drops rows logged after that checkpoint;
  - the replay node from its latest saved buffer (resume).
A node that exits more than --max-restarts times within --window-s seconds ends the run (the
reason is printed), as do Ctrl-C / SIGTERM (every node is stopped) and the learner finishing
(exit 0). Exit status: 0 when training finished, 1 when a node kept failing, 130 when
interrupted. RUN_DIR/pids lists every process started, a line per start (the newest wins).

A full disk is no crash: a node that stops for one (exit status 75) is started again once
the run folder has room, without counting as a failure, and the learner that trained to the
end but could not write its results (74) ends the run with the reason. The writes a node
reports failing on /diagnostics (its write_fault: a checkpoint behind, an episode log or a
recording held back) are printed here once each, and again once they succeed: the node's
own log may be on the full disk.

Hangs: every node reports on /diagnostics once a second (cdp_bridge.health). A node that has
sent nothing for --hang-timeout-s (--startup-timeout-s after a start), or whose report says
its main loop has not stepped for that long, is hung (a stopped process, a deadlock): it is
killed with SIGKILL and restarted like a crashed one.
"""
from __future__ import annotations

import argparse
import collections
import os
import signal
import subprocess
import sys
import time

from cdp_core.stack import (EXIT_DISK_FULL, EXIT_UNSAVED, STOP_SIGNALS, WRITE_FAULT_KEY,
                            is_env_node, restarted_seed)
from cdp_core.training import free_space, has_room
from cdp_tools.ros2cli.common import CliError
from cdp_tools.ros2cli.run import find_executable

PACKAGES = {"replay_node": ("cdp_replay_node", "replay_node"),
            "learner_node": ("cdp_learner_node", "learner_node"),
            "env_node": ("cdp_env_node", "env_node")}


def executable_of(node: str) -> tuple[str, str]:
    return PACKAGES["env_node" if is_env_node(node) else node]


def _node_preexec(parent: int):
    """What a node process does before it runs: the default SIGINT/SIGTERM handling back
    (not the ignore this process may have inherited, so that Ctrl-C of the run's group
    reaches it, nor the block of this one's main()), and SIGTERM when the supervisor dies,
    however it dies (Linux's PR_SET_PDEATHSIG): no node outlives its run."""
    def preexec() -> None:
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # 1: PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
        if os.getppid() != parent:  # the supervisor died before the request took hold
            os._exit(1)
    return preexec


def append_line(path: str, text: str) -> None:
    """Append to one of the run's files; a failed write (a full disk) is said on stderr and
    the run goes on: the supervisor's own bookkeeping never ends a run."""
    try:
        with open(path, "a") as f:
            f.write(text)
    except OSError as err:
        say(f"could not write {path}: {err}", err=True)


def exit_text(code: int) -> str:
    """A process's exit status in words: `exit code 1`, `signal 11 (SIGSEGV)`."""
    if code >= 0:
        return f"exit code {code}"
    try:
        return f"signal {-code} ({signal.Signals(-code).name})"
    except ValueError:
        return f"signal {-code}"


def say(text: str, err: bool = False, prefix: str = "[run] ") -> None:
    try:
        print(f"{prefix}{text}", file=sys.stderr if err else sys.stdout, flush=True)
    except OSError:  # a console redirected to a full disk must not end the run
        pass


class HangDetector:
    """Which nodes have shown no progress for too long. A node's progress time is (report
    time - its loop age) of its latest report; until its first report after a (re)start, the
    start time plus the start-up allowance."""

    def __init__(self, timeout_s: float, startup_s: float):
        self.timeout_s = timeout_s
        self.startup_s = startup_s
        self.progress: dict[str, float] = {}
        self.heard: dict[str, bool] = {}

    def started(self, node: str, now: float) -> None:
        self.progress[node] = now + max(0.0, self.startup_s - self.timeout_s)
        self.heard[node] = False

    def report(self, node: str, now: float, loop_age_s: float | None) -> None:
        if node not in self.progress:
            return  # not one of this supervisor's nodes (another host's, a test client)
        if loop_age_s is None or loop_age_s != loop_age_s or loop_age_s < 0:
            loop_age_s = 0.0
        # The first report ends the start-up allowance; later ones can only move progress on.
        first = not self.heard[node]
        self.heard[node] = True
        self.progress[node] = now - loop_age_s if first else max(self.progress[node],
                                                                 now - loop_age_s)

    def hung(self, now: float) -> dict[str, str]:
        """node -> why it counts as hung."""
        out = {}
        for node, t in self.progress.items():
            silent = now - t
            if silent > self.timeout_s:
                out[node] = (f"no progress on /diagnostics for {silent:.0f} s" if self.heard[node]
                             else f"no report on /diagnostics {self.startup_s:.0f} s after its start")
        return out


# Free space a node stopped by a full disk waits for before it is started again.
ROOM_TO_RESTART_BYTES = 8 << 20


class WriteFaults:
    """Prints each node's failing writes (its /diagnostics write_fault: "what: why; ...") on
    the console when they start, then at most every `every_s` while their text changes (how
    far behind a checkpoint is), and once when they are over."""

    def __init__(self, every_s: float = 60.0):
        self.every_s = every_s
        self.kinds: dict[str, tuple[str, ...]] = {}
        self.last: dict[str, str] = {}  # node -> its newest write_fault text
        self.said: dict[str, tuple[str, float]] = {}  # node -> (text, when) last printed

    def report(self, node: str, text: str | None, now: float | None = None) -> None:
        if text is None:
            return
        now = time.monotonic() if now is None else now
        items = [item for item in text.split("; ") if item]
        kinds = tuple(item.split(":")[0] for item in items)
        before = self.kinds.get(node, ())
        self.kinds[node] = kinds
        self.last[node] = text
        new = [item for item, kind in zip(items, kinds) if kind not in before]
        said, when = self.said.get(node, ("", -float("inf")))
        if new:
            say(f"{node}: write failing: {'; '.join(new)}", err=True)
            self.said[node] = (text, now)
        elif items and text != said and now - when >= self.every_s:
            say(f"{node}: still failing: {text}", err=True)
            self.said[node] = (text, now)
        over = [kind for kind in before if kind not in kinds]
        if over:
            say(f"{node}: written again: {', '.join(over)}")


class DiagnosticsWatch:
    """Feeds /diagnostics into a HangDetector and WriteFaults from a background thread (its
    own rclpy context)."""

    def __init__(self, detector: HangDetector, lock, namespace: str,
                 faults: WriteFaults | None = None):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.signals import SignalHandlerOptions

        from cdp_bridge.health import DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, loop_age_of, value_of
        from cdp_bridge.nodeutil import BackgroundSpin

        self.detector, self.lock = detector, lock
        self.context = rclpy.Context()
        # The supervisor's own handlers take its signals (main()).
        rclpy.init(context=self.context, args=["--ros-args", "--disable-rosout-logs",
                                               "--disable-external-lib-logs"],
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f"run_supervisor_{os.getpid()}", context=self.context,
                                      enable_rosout=False)

        def on_diagnostics(msg):
            now = time.monotonic()
            with self.lock:
                for status in msg.status:  # another run's nodes share the topic: not ours
                    home, _, name = status.name.rpartition("/")
                    if home == namespace:
                        self.detector.report(name, now, loop_age_of(status))
                        if faults is not None and name in detector.progress:
                            faults.report(name, value_of(status, WRITE_FAULT_KEY))

        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diagnostics,
                                      DIAGNOSTICS_QOS)
        self.spin = BackgroundSpin(self.node)

    def close(self) -> None:
        import rclpy

        self.spin.stop()
        try:
            self.node.destroy_node()
            rclpy.shutdown(context=self.context)
        except Exception:  # the context shut down already
            pass


class Supervisor:
    def __init__(self, run_dir: str, nodes: list[str], max_restarts: int, window_s: float,
                 hang_timeout_s: float = 0.0, startup_timeout_s: float = 180.0):
        import threading

        from cdp_core.auth import KEY_FILE, load_run_key, namespace_of

        self.run_dir = run_dir
        self.nodes = nodes
        # Found before anything starts: a package missing from the build refuses the run.
        self.executables = {n: find_executable(*executable_of(n)) for n in nodes}
        # The run's nodes, topics and services live in its namespace (cdp_core.auth).
        self.namespace = namespace_of(load_run_key(os.path.join(run_dir, KEY_FILE)))
        self.max_restarts = max_restarts
        self.window_s = window_s
        self.procs: dict[str, subprocess.Popen] = {}
        self.restarts: dict[str, collections.deque] = {n: collections.deque() for n in nodes}
        self.count: dict[str, int] = {n: 0 for n in nodes}
        self.due: dict[str, float] = {}  # node -> when to restart it
        self.stopping = False
        self.lock = threading.Lock()
        self.hangs = HangDetector(hang_timeout_s, startup_timeout_s) if hang_timeout_s > 0 else None
        self.hung_reason: dict[str, str] = {}
        self.waiting_for_room: set[str] = set()  # stopped by a full disk: started on room
        self.log_start: dict[str, int] = {}  # its log's size at the node's start
        self.faults = WriteFaults()
        self.watch = None
        if self.hangs is not None:
            try:
                self.watch = DiagnosticsWatch(self.hangs, self.lock, self.namespace,
                                              self.faults)
            except Exception as err:  # no ROS here: crashes are still seen, hangs are not
                say(f"cannot watch /diagnostics ({err!r}); hung nodes will not be detected",
                    err=True)
                self.hangs = None

    def extra_params(self, node: str) -> list[str]:
        """What a restart changes: resume from saved state; an env node's seed stream."""
        restarts = self.count[node]
        if not restarts:
            return []
        if is_env_node(node):
            from cdp_tools.run_params import read_node_params

            seed = int(read_node_params(self.run_dir, node).get("seed", 0))
            # A fresh seed stream; no second random start (the run has its episodes).
            return ["-p", f"seed:={restarted_seed(seed, restarts)}",
                    "-p", "initial_random_steps:=0"]
        return ["-p", "resume:=true"]

    def start(self, node: str) -> None:
        # --disable-external-lib-logs: logs/NODE.log (the node's output) is its log; the
        # ROS file logger would write every line a second time under ROS_LOG_DIR.
        cmd = [self.executables[node], "--ros-args", "-r", f"__node:={node}",
               "-r", f"__ns:={self.namespace}", "--disable-external-lib-logs",
               "--params-file", os.path.join(self.run_dir, "params", f"{node}.yaml"),
               *self.extra_params(node)]
        log_path = os.path.join(self.run_dir, "logs", f"{node}.log")
        try:
            self.log_start[node] = os.path.getsize(log_path)
        except OSError:
            self.log_start[node] = 0
        if self.count[node]:
            append_line(log_path, f"[run] restart {self.count[node]} of {node}: "
                                  f"{' '.join(cmd[1:])}\n")
        try:
            log = open(log_path, "a")
        except OSError as err:  # the node runs; its output is lost, not the run
            say(f"cannot open {log_path} ({err}); {node}'s output is discarded", err=True)
            log = open(os.devnull, "w")
        try:
            self.procs[node] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                preexec_fn=_node_preexec(os.getpid()))
        finally:
            log.close()
        append_line(os.path.join(self.run_dir, "pids"), f"{node} {self.procs[node].pid}\n")
        if self.hangs is not None:
            with self.lock:
                self.hangs.started(node, time.monotonic())

    def kill_hung(self) -> None:
        if self.hangs is None:
            return
        with self.lock:
            hung = self.hangs.hung(time.monotonic())
        for node, why in hung.items():
            proc = self.procs.get(node)
            if node in self.due or proc is None or proc.poll() is not None:
                continue
            self.hung_reason[node] = why
            say(f"{node} (pid {proc.pid}) is hung: {why}; killing it", err=True)
            proc.kill()  # SIGKILL ends a stopped process too
            proc.wait()
            with self.lock:
                self.hangs.progress.pop(node, None)

    def stop_all(self, grace_s: float = 10.0) -> None:
        """Stop every node, the episode producers (env nodes) first: the replay node is still
        taking episodes while they publish their last ones. A node not gone grace_s after
        its SIGINT is killed, and the run says so (a bag it was writing is then cut)."""
        self.stopping = True
        producers = [n for n in self.procs if is_env_node(n)]
        self.stop_nodes(producers, grace_s)
        self.stop_nodes([n for n in self.procs if n not in producers], grace_s)

    def stop_nodes(self, nodes: list[str], grace_s: float) -> None:
        live = {n: self.procs[n] for n in nodes if self.procs[n].poll() is None}
        for proc in live.values():
            proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace_s
        for node, proc in live.items():
            try:
                code = proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                say(f"{node} (pid {proc.pid}) did not stop within {grace_s:.0f} s of SIGINT; "
                    "killing it", err=True)
                proc.kill()
                proc.wait()
                continue
            if code == EXIT_DISK_FULL:
                say(f"{node} (pid {proc.pid}) stopped without writing all it held: the disk "
                    f"is full ({free_space(self.run_dir)} free; "
                    f"{self.faults.last.get(node) or 'see its log'})", err=True)
            elif code != 0:  # its clean-up was cut short: what it was writing may be cut too
                say(f"{node} (pid {proc.pid}) ended its stop with {exit_text(code)}; "
                    f"see {self.run_dir}/logs/{node}.log", err=True)

    def on_exit(self, node: str, code: int) -> int | None:
        """React to a node's exit; the run's exit status when it ends the run."""
        if node == "learner_node" and code == 0:
            say("training finished")
            return 0
        named = self.faults.last.get(node) or "its last report named no write"
        if node == "learner_node" and code == EXIT_UNSAVED:
            say(f"learner_node: training finished, but a full disk kept its results from "
                f"being written ({named}; {free_space(self.run_dir)} free in "
                f"{self.run_dir}); stopping the run", err=True)
            return EXIT_UNSAVED
        if code == EXIT_DISK_FULL:
            say(f"{node} stopped: the disk is full ({free_space(self.run_dir)} free in "
                f"{self.run_dir}; {named}); it starts again once there is room, which is "
                "not counted as a failure", err=True)
            self.waiting_for_room.add(node)
            self.due[node] = time.monotonic() + 1.0
            return None
        now = time.monotonic()
        recent = self.restarts[node]
        while recent and now - recent[0] > self.window_s:
            recent.popleft()
        tail = self.log_tail(node)
        how = (f"was killed as hung ({self.hung_reason.pop(node)})" if node in self.hung_reason
               else f"exited with code {code}")
        if len(recent) >= self.max_restarts:
            say(f"{node} {how} and has failed {len(recent) + 1} times in "
                f"{self.window_s:.0f} s; giving up. See {self.run_dir}/logs/{node}.log", err=True)
            if tail:
                say(tail, err=True, prefix="")
            return 1
        recent.append(now)
        self.count[node] += 1
        delay = min(30.0, 2.0 ** (len(recent) - 1))
        say(f"{node} {how}; restarting it in {delay:.0f} s "
            f"(restart {self.count[node]}); the other nodes go on", err=True)
        if tail:
            say(tail, err=True, prefix="")
        self.due[node] = now + delay
        return None

    def log_tail(self, node: str, lines: int = 8) -> str:
        """The last lines its log got since the node's start ('' when none: a log on a full
        disk, whose old tail would say nothing of this exit)."""
        try:
            with open(os.path.join(self.run_dir, "logs", f"{node}.log"), "rb") as f:
                f.seek(self.log_start.get(node, 0))
                text = f.read().decode(errors="replace")
        except OSError:
            return ""
        return "".join(text.splitlines(keepends=True)[-lines:]).rstrip()

    def run(self) -> int:
        try:
            with open(os.path.join(self.run_dir, "pids"), "w"):
                pass
        except OSError as err:
            say(f"could not write {self.run_dir}/pids: {err}", err=True)
        wait_for_stop_signal(0)  # one that came while the watch started: nothing started
        for node in self.nodes:
            self.start(node)
        say(f"started {' '.join(self.nodes)}")
        while True:
            self.kill_hung()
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
                    if node in self.waiting_for_room:
                        if not has_room(self.run_dir, ROOM_TO_RESTART_BYTES):
                            continue
                        self.waiting_for_room.discard(node)
                        self.count[node] += 1  # a restart (resume), though no failure
                        say(f"{self.run_dir} has room again ({free_space(self.run_dir)} "
                            f"free): starting {node}")
                    del self.due[node]
                    self.start(node)
            wait_for_stop_signal(0.2)


def wait_for_stop_signal(timeout_s: float) -> None:
    """Sleep timeout_s, or until SIGINT or SIGTERM (blocked in every thread, main()), raising
    KeyboardInterrupt for it."""
    if signal.sigtimedwait(STOP_SIGNALS, timeout_s) is not None:
        raise KeyboardInterrupt


def take_stop_signals() -> None:
    """SIGINT and SIGTERM for the main loop alone: blocked in this thread before any other
    starts (threads inherit the mask), and taken with sigtimedwait. A Python handler runs
    only when the main thread checks for it, and once, in a CI run, a Ctrl-C of the run's
    group stopped every node and never reached the supervisor's handler: the nodes' exits
    read as crashes, the learner's as the run's end, and the run exited 0 instead of 130.
    The handler stays set (a no-op): a signal whose action is to be ignored is discarded
    even while blocked, and run.sh starts this process with SIGINT ignored."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, lambda *_: None)
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("nodes", nargs="+")
    ap.add_argument("--max-restarts", type=int, default=3,
                    help="restarts of one node allowed within --window-s (default 3)")
    ap.add_argument("--window-s", type=float, default=600.0,
                    help="the window of --max-restarts, in seconds (default 600)")
    ap.add_argument("--hang-timeout-s", type=float, default=60.0,
                    help="a node without progress on /diagnostics this long is killed and "
                         "restarted (default 60; 0: off)")
    ap.add_argument("--startup-timeout-s", type=float, default=180.0,
                    help="the allowance for a node's first report after a start (default 180)")
    args = ap.parse_args(argv)
    # Before the diagnostics watch starts its threads. Ctrl-C reaches this process twice
    # (the group's SIGINT and run.sh's SIGTERM): only the first one interrupts, so that the
    # stop of every node is never cut short (the second stays pending and dies with us).
    take_stop_signals()
    try:
        supervisor = Supervisor(os.path.abspath(args.run_dir), args.nodes, args.max_restarts,
                                args.window_s, args.hang_timeout_s, args.startup_timeout_s)
    except CliError as err:
        say(f"cannot start the run: {err}", err=True)
        return 2

    try:
        return supervisor.run()
    except KeyboardInterrupt:
        say("interrupted; stopping all nodes", err=True)
        supervisor.stop_all()
        return 130
    finally:
        if supervisor.watch is not None:
            supervisor.watch.close()


if __name__ == "__main__":
    sys.exit(main())
