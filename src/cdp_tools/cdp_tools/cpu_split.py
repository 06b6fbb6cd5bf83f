"""Where each core's time goes in a stack run: CPU-seconds per node per epoch.

A background thread samples utime + stime of every node's process tree (the `ros2 run`
process and the node it starts) from /proc, and takes a snapshot each time the learner adds
a row to progress.csv. The differences between snapshots are each epoch's CPU-seconds.
Linux only (reads /proc); ROS-free.
"""
from __future__ import annotations

import os
import threading
import time

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def _stat_fields(pid: int) -> list[str] | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            text = f.read()
    except OSError:
        return None
    # The command name may hold spaces; fields after it are space-separated.
    return text[text.rindex(")") + 2:].split()


def process_tree_cpu_s(root: int) -> float:
    """utime + stime of root and all its descendants alive now, in seconds."""
    children: dict[int, list[int]] = {}
    cpu: dict[int, float] = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        fields = _stat_fields(int(name))
        if fields is None:
            continue
        pid, ppid = int(name), int(fields[1])
        children.setdefault(ppid, []).append(pid)
        cpu[pid] = (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # utime, stime
    total, todo = 0.0, [root]
    while todo:
        pid = todo.pop()
        total += cpu.get(pid, 0.0)
        todo.extend(children.get(pid, []))
    return total


def latest_pids(run_dir: str) -> dict[str, int]:
    pids: dict[str, int] = {}
    try:
        with open(os.path.join(run_dir, "pids")) as f:
            for line in f:
                node, pid = line.split()
                pids[node] = int(pid)
    except (OSError, ValueError):
        pass
    return pids


def progress_rows(run_dir: str) -> int:
    try:
        with open(os.path.join(run_dir, "progress.csv")) as f:
            return max(0, sum(1 for _ in f) - 1)
    except OSError:
        return 0


class CpuSplit:
    """Samples a run's nodes while it runs. `snapshots[k]` is (wall time, {node: CPU-s}) when
    progress.csv first had k + 1 rows, i.e. at the end of epoch k."""

    def __init__(self, run_dir: str, period_s: float = 0.25):
        self.run_dir = run_dir
        self.period_s = period_s
        self.snapshots: list[tuple[float, dict[str, float]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self) -> "CpuSplit":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            rows = progress_rows(self.run_dir)
            if rows > len(self.snapshots):
                cpu = {node: process_tree_cpu_s(pid)
                       for node, pid in latest_pids(self.run_dir).items()}
                while len(self.snapshots) < rows:
                    self.snapshots.append((time.monotonic(), cpu))

    def epochs(self) -> list[dict]:
        """Per epoch after the first: wall seconds and each node's CPU-seconds. A snapshot
        taken late (the run ended before the next sample) or a restarted node (its CPU count
        starts again) would make a window wrong, so such windows are left out."""
        out = []
        for (t0, cpu0), (t1, cpu1) in zip(self.snapshots, self.snapshots[1:]):
            if t1 == t0 or set(cpu0) != set(cpu1):
                continue
            split = {node: cpu1[node] - cpu0[node] for node in cpu1}
            if min(split.values()) < 0:
                continue
            out.append({"wall_s": t1 - t0, "cpu_s": split})
        return out


def summarise(epochs: list[dict], cores: int) -> dict:
    """Mean wall and CPU-seconds per epoch, and wall / (all CPU-seconds / cores)."""
    if not epochs:
        raise ValueError("no complete epoch window was sampled")
    nodes = sorted(epochs[0]["cpu_s"])
    mean_cpu = {n: sum(e["cpu_s"][n] for e in epochs) / len(epochs) for n in nodes}
    wall = sum(e["wall_s"] for e in epochs) / len(epochs)
    total = sum(mean_cpu.values())
    return {"epochs_sampled": len(epochs), "epoch_wall_s": wall, "cpu_s_per_epoch": mean_cpu,
            "cpu_s_total": total, "wall_to_cpu_per_core": wall / (total / cores)}
