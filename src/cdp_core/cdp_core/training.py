"""Learner bookkeeping without ROS (nor torch at import): the training loop's config, the
update-to-data rate limiter, epoch records, CSV, checkpoints."""
from __future__ import annotations

import collections
import contextlib
import csv
import errno
import io
import math
import os
import time
from dataclasses import asdict, dataclass, fields

import numpy as np

from .episode_log import write_whole



class CycleGate:
    """Fixed update-to-data ratio, whatever the machine's speed (cf. Reverb's SampleToInsertRatio).

    Training cycle c (counted from 0 in this process) may start only once
    (c + 1) * episodes_per_cycle episodes have arrived since the learner started.
    """

    def __init__(self, episodes_per_cycle: int):
        if episodes_per_cycle < 1:
            raise ValueError("episodes_per_cycle must be >= 1")
        self.episodes_per_cycle = episodes_per_cycle

    def episodes_due(self, cycles_done: int) -> int:
        return (cycles_done + 1) * self.episodes_per_cycle

    def ready(self, cycles_done: int, episodes_received: int) -> bool:
        return episodes_received >= self.episodes_due(cycles_done)


def updates_due(env_steps: int, updates_per_step: float) -> int:
    """Updates a learner paced at `updates_per_step` owes after `env_steps` environment steps:
    floor(ratio x steps), the small tolerance absorbing float rounding of exact products
    (0.3 x 1000 is 300, not 299)."""
    return int(math.floor(updates_per_step * env_steps + 1e-9))


class LostEpisodeStall:
    """Tells a wait on episodes lost in transit (which no node sends again) from a slow cycle.

    The learner waits for a cycle's episodes; each env node may run only max_policy_lag
    batches ahead of the newest policy. If episodes are lost on the way, both sides wait for
    ever. A stall is: no episode has arrived for `after_s`, and every env node that reported
    in the last `report_max_age_s` holds the newest policy and waits for a newer one. The
    learner then writes the missing episodes off and trains on (see LearnerNodeConfig).
    """

    def __init__(self, after_s: float, report_max_age_s: float = 5.0):
        self.after_s = after_s
        self.report_max_age_s = report_max_age_s
        self.last_arrival = -math.inf
        self.reports: dict[str, tuple[float, bool, int]] = {}

    def arrived(self, now: float) -> None:
        self.last_arrival = now

    def env_report(self, node: str, now: float, waiting_for_policy: bool, version: int) -> None:
        self.reports[node] = (now, waiting_for_policy, version)

    def stalled(self, now: float, newest_version: int, waiting_since: float) -> bool:
        if self.after_s <= 0 or now - max(self.last_arrival, waiting_since) < self.after_s:
            return False
        recent = [(waiting, version) for t, waiting, version in self.reports.values()
                  if now - t <= self.report_max_age_s]
        return bool(recent) and all(waiting and version >= newest_version
                                    for waiting, version in recent)


@dataclass
class EpochRecord:
    """One row of the learner's CSV and one EpochStats message."""

    epoch: int
    test_success_rate: float
    test_episodes: int
    critic_loss: float
    actor_loss: float
    mean_q: float
    episodes: int
    env_steps: int
    updates: int
    epoch_time_s: float
    wall_time_s: float
    buffer_episodes: int
    policy_version: int
    wait_episodes_s: float = 0.0  # time the rate limiter waited for env nodes this epoch
    wait_batches_s: float = 0.0   # time spent waiting for SampleBatch answers this epoch
    train_s: float = 0.0          # time in DDPG updates this epoch
    test_s: float = 0.0           # time from the test policy's publication to its results
    density_td_correlation: float = float("nan")  # CDP: Pearson r of complementary density
    refit_time_s: float = 0.0                     # and mean |TD| per trajectory; last refit
    mean_importance_weight: float = 1.0  # PER: mean weight in the critic loss (1 otherwise)
    sample_gradients_per_step: float = float("nan")  # updates x batch size / env steps
    learner_cpu_s_per_step: float = float("nan")  # CPU-seconds of the learner process in
    learner_gpu_s_per_step: float = float("nan")  # its updates, and GPU-seconds (0 on a CPU),
    #                                                per env step taken in this epoch

    @classmethod
    def columns(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    def progress_line(self) -> str:
        success = "n/a" if math.isnan(self.test_success_rate) else f"{self.test_success_rate:.3f}"
        return (f"epoch {self.epoch:4d} | test success {success} ({self.test_episodes} eps) | "
                f"critic {self.critic_loss:.4f} actor {self.actor_loss:.4f} Q {self.mean_q:.2f} | "
                f"episodes {self.episodes} steps {self.env_steps} updates {self.updates} | "
                f"{self.epoch_time_s:.1f} s/epoch (train {self.train_s:.1f}, wait episodes "
                f"{self.wait_episodes_s:.1f}, wait batches {self.wait_batches_s:.1f}, test "
                f"{self.test_s:.1f}), "
                f"{self.wall_time_s:.0f} s total | {self.sample_gradients_per_step:.0f} "
                f"sample-gradients and {1000 * self.learner_cpu_s_per_step:.2f} CPU-ms per "
                f"env step" + (f", {1000 * self.learner_gpu_s_per_step:.2f} GPU-ms"
                               if self.learner_gpu_s_per_step > 0 else ""))


class RunClock:
    """How long the epoch and the run have left, from measured rates: the mean of the last
    `window` cycles' durations (episodes waited for and updates made) and the last epoch's
    testing time; NaN before a cycle has been timed."""

    def __init__(self, n_epochs: int, n_cycles: int, window: int = 10) -> None:
        self.n_epochs, self.n_cycles = n_epochs, n_cycles
        self.recent: collections.deque = collections.deque(maxlen=window)
        self.test_s = 0.0

    def cycle_done(self, seconds: float) -> None:
        self.recent.append(seconds)

    def test_done(self, seconds: float) -> None:
        self.test_s = seconds

    def left(self, epoch: int, cycles_done: int) -> tuple[float, float]:
        """(seconds to the end of this epoch, test included; to the end of the run) after
        cycles_done cycles of epoch (0-based)."""
        if not self.recent:
            return math.nan, math.nan
        per_cycle = sum(self.recent) / len(self.recent)
        this_epoch = (self.n_cycles - cycles_done) * per_cycle + self.test_s
        later = max(0, self.n_epochs - epoch - 1) * (self.n_cycles * per_cycle + self.test_s)
        return this_epoch, this_epoch + later


def duration(seconds: float) -> str:
    """A time left, as a person reads it: 45 s, 12 min, 3.4 h; '?' when unknown."""
    if math.isnan(seconds):
        return "?"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


class ComputeMeter:
    """What the learner's updates cost: CPU-seconds of the whole process (time.process_time:
    every thread, torch's included) and, on a CUDA device, GPU-seconds between events
    recorded around each update, read once at the epoch's end so no update waits for them."""

    def __init__(self, device) -> None:
        self.cuda = getattr(device, "type", "cpu") == "cuda"
        self.reset()

    def reset(self) -> None:
        self.cpu_s = 0.0
        self.events: list = []

    @contextlib.contextmanager
    def measure(self):
        cpu = time.process_time()
        if self.cuda:
            import torch

            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
        try:
            yield
        finally:
            if self.cuda:
                end.record()
                self.events.append((start, end))
            self.cpu_s += time.process_time() - cpu

    def seconds(self) -> tuple[float, float]:
        """(CPU-seconds, GPU-seconds) measured since reset."""
        gpu_s = 0.0
        if self.events:
            self.events[-1][1].synchronize()
            gpu_s = sum(a.elapsed_time(b) for a, b in self.events) / 1000.0
        return self.cpu_s, gpu_s


class CsvLog:
    """Appends EpochRecords to a CSV file, writing the header once.

    A resumed run continues the file from its checkpoint's epoch: rows at or after
    `start_epoch` (written after the checkpoint it resumes from, before a crash) are
    dropped so no epoch appears twice. A fresh run (start_epoch None) refuses a file that
    already holds epochs rather than mixing two runs in one CSV. A file written before a
    column was added is rewritten with today's columns, the new ones NaN in its old rows.
    """

    def __init__(self, path: str, start_epoch: int | None = None):
        self.path = path
        self.pending: list[str] = []  # rows not yet written (a failed write keeps them)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        rows = read_csv(path) if os.path.exists(path) and os.path.getsize(path) else []
        if rows and start_epoch is None:
            raise FileExistsError(
                f"{path} already holds {len(rows)} epochs of another run: resume it or use "
                "another run folder")
        kept = [r for r in rows if start_epoch is not None and r["epoch"] < start_epoch]
        columns = EpochRecord.columns()
        if not rows:
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(columns)
        elif list(rows[0]) != columns:
            with open(path, "w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(columns)
                writer.writerows([repr(r.get(c, math.nan)) for c in columns] for r in kept)
        elif len(kept) < len(rows):
            with open(path, newline="") as f:
                lines = f.read().splitlines(keepends=True)
            with open(path, "w", newline="") as f:  # the header and the kept rows, as they were
                f.writelines(lines[: 1 + len(kept)])

    def append(self, record: EpochRecord) -> None:
        """Append a row. If the write fails (a full disk) the file is cut back to whole rows,
        the row is kept in `pending` and written before the next one; OSError is raised."""
        row = asdict(record)
        buffer = io.StringIO()
        csv.writer(buffer).writerow([row[c] for c in EpochRecord.columns()])
        self.pending.append(buffer.getvalue())
        self.flush_pending()

    def flush_pending(self) -> None:
        """Write the rows a failed append kept (OSError, the file cut back, when it fails)."""
        if not self.pending:
            return
        data = "".join(self.pending).encode()
        with open(self.path, "ab", buffering=0) as f:
            write_whole(f, data)
        self.pending.clear()


class DensityTdCorrelation:
    """Per-trajectory mean |TD error| against complementary density, over one epoch.

    Trajectories are keyed by buffer slot; a slot overwritten within the epoch mixes two
    trajectories (rare: the buffer holds far more episodes than an epoch adds).
    """

    def __init__(self):
        self.td_sum = np.zeros(0)
        self.count = np.zeros(0)
        self.complementary = np.zeros(0)

    def add(self, slots: np.ndarray, td_errors: np.ndarray, complementary: np.ndarray) -> None:
        slots = np.asarray(slots, np.int64)
        if slots.size == 0:
            return
        needed = int(slots.max()) + 1
        if needed > self.td_sum.size:
            pad = max(needed, 2 * self.td_sum.size) - self.td_sum.size
            self.td_sum = np.concatenate([self.td_sum, np.zeros(pad)])
            self.count = np.concatenate([self.count, np.zeros(pad)])
            self.complementary = np.concatenate([self.complementary, np.zeros(pad)])
        n = self.td_sum.size  # bincount: several times faster than np.add.at per batch
        self.td_sum += np.bincount(slots, np.abs(np.asarray(td_errors, np.float64)), n)
        self.count += np.bincount(slots, minlength=n)
        self.complementary[slots] = complementary

    def pearson(self) -> float:
        seen = self.count > 0
        if seen.sum() < 3:
            return float("nan")
        td = self.td_sum[seen] / self.count[seen]
        comp = self.complementary[seen]
        if td.std() == 0 or comp.std() == 0:
            return float("nan")
        return float(np.corrcoef(comp, td)[0, 1])


def checkpoint_state(agent_state: dict, *, env_id: str, epoch: int, version: int,
                     best_success: float, totals: dict, task: dict | None = None) -> dict:
    """The learner's checkpoint: torch tensors and plain Python values only, so that
    torch.load(path, weights_only=True) reads it. task: the TaskSpec's as_dict() (shapes,
    bounds, success rule), which an exported policy carries (cdp_core.export)."""
    state = {"agent": agent_state, "env_id": env_id, "epoch": int(epoch),
             "version": int(version), "best_success": float(best_success),
             **{k: totals[k] for k in totals}}
    if task is not None:
        state["task"] = task
    return state


def checkpoint_bytes(state: dict) -> bytes:
    """The checkpoint as torch.save writes it, serialized in memory: what a failed write
    keeps to write again once there is room."""
    import torch

    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def save_checkpoint_file(state: dict, path: str) -> None:
    """Serialize (checkpoint_bytes) and write atomically (write_file_atomically)."""
    write_file_atomically(checkpoint_bytes(state), path)


def write_file_atomically(data: bytes, path: str, what: str = "the checkpoint") -> None:
    """Write the bytes to path.tmp with plain file I/O, fsynced, and rename it over path
    only when whole, so a crash mid-save never leaves a torn file. A failed write (full
    disk, read-only folder) removes path.tmp and raises the OSError of the write itself,
    errno and all (ENOSPC: "No space left on device", with how much `what` needs and how
    much is free); torch writing to the file itself reported a full disk as "[enforce fail
    at inline_container.cc] unexpected pos"."""
    folder = os.path.dirname(os.path.abspath(path))
    tmp = path + ".tmp"
    try:
        os.makedirs(folder, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:  # an interrupt mid-write leaves no partial file either
        with contextlib.suppress(OSError):
            os.remove(tmp)
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            raise OSError(err.errno, f"{err.strerror} ({what} needs "
                          f"{megabytes(len(data))}, {free_space(folder)} free)",
                          err.filename) from err
        raise
    with contextlib.suppress(OSError):  # the rename itself survives a power cut
        directory = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(directory)
        finally:
            os.close(directory)


def has_room(folder: str, nbytes: int) -> bool:
    """Whether the file system of folder (or its nearest existing parent) has nbytes free
    (True when that cannot be told: the write itself then decides)."""
    folder = os.path.abspath(folder)
    while not os.path.exists(folder) and os.path.dirname(folder) != folder:
        folder = os.path.dirname(folder)
    try:
        st = os.statvfs(folder)
    except OSError:
        return True
    return st.f_bavail * st.f_frsize >= nbytes


def is_disk_full(err: BaseException) -> bool:
    """Whether an error (or one it was raised from) is a full disk or an exceeded quota."""
    for _ in range(10):  # a chain of causes, never a cycle's worth
        if err is None:
            return False
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        err = err.__cause__ or err.__context__
    return False


def megabytes(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def free_space(folder: str) -> str:
    try:
        st = os.statvfs(folder)
    except OSError:
        return "unknown"
    return megabytes(st.f_bavail * st.f_frsize)


def write_failure(err: OSError) -> str:
    """A failed write's cause in words: "disk full: [Errno 28] No space left on device ..."."""
    kind = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded",
            errno.EROFS: "read-only file system", errno.EACCES: "permission denied",
            errno.EPERM: "permission denied", errno.EIO: "I/O error"}.get(err.errno)
    return f"{kind}: {err}" if kind else str(err)


def checkpoint_epoch(path: str) -> int | None:
    """The epoch saved in the checkpoint at path (None when there is none); raises OSError,
    or another error of torch.load, when it cannot be read."""
    import torch

    if not os.path.exists(path):
        return None
    return int(torch.load(path, weights_only=True, map_location="cpu")["epoch"])


def read_csv(path: str) -> list[dict[str, float]]:
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
