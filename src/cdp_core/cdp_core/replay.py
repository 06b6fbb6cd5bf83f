"""The replay memory served by the replay node: storage, request checks, locking,
checkpoints.

ReplayMemory stores episodes and relabels batches (HER); which transitions a batch holds
is its sampler's business (cdp_core.samplers: the contract, the three shipped methods and
register_sampler for a fourth). The memory owns all locking: a sampler is always called with
the memory's lock held, except for the slow middle step of a refit.
"""
from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .buffer import EpisodeBuffer
from .episode import EpisodeAdmission, EpisodeArrays
from .episode_log import EpisodeLog
from .config import ReplayConfig, SharedConfig
from .her import HerSettings, RewardFn, check_n_step, later_steps, sample_transitions
from .samplers import NothingStoredYet, RefitReport, RequestRefused, sampler_class
from .spec import EpisodeSpec

class CheckpointMismatch(ValueError):
    """A replay checkpoint written for another task, buffer size or replay method."""


CHECKPOINT_FORMAT = 1


@dataclass(frozen=True)
class Occupancy:
    """How full the memory is, read at one moment under its lock."""

    episodes: int
    transitions: int
    capacity_episodes: int
    batches_served: int


@dataclass
class Batch:
    o: np.ndarray
    g: np.ndarray
    u: np.ndarray
    o2: np.ndarray
    r: np.ndarray
    slots: np.ndarray
    t: np.ndarray
    weights: np.ndarray | None = None  # None: every importance weight is 1
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # the method's (Draw.extras)
    # Multi-step returns (n_step > 1; cdp_core.her.later_steps): o_{t+k+1} (B, n-1, obs) and
    # r(ag_{t+k+1}, g) (B, n-1) for k = 1..n-1; None for one-step batches.
    later_o: np.ndarray | None = None
    later_r: np.ndarray | None = None
    # Where each goal came from (cdp_core.her.GOAL_SOURCES index) and the slot of its
    # episode (another one for the buffer's goals): the replay memory's own account, for
    # tests and benches; not on the wire (None in a batch read from a SampleBatch answer).
    goal_source: np.ndarray | None = None
    goal_slot: np.ndarray | None = None


class _MemoryView:
    """The MemoryView a sampler gets: the memory's sizes and features, not its lock."""

    def __init__(self, memory: "ReplayMemory"):
        self._buffer = memory.buffer
        self.capacity = memory.buffer.capacity
        self.horizon = memory.spec.horizon
        self.config = memory.config
        self.method = memory.method

    @property
    def size(self) -> int:
        return self._buffer.size

    @property
    def transitions(self) -> int:
        return self._buffer.transitions

    @property
    def stored_total(self) -> int:
        return self._buffer.stored_total

    def trajectory_features(self, slots=None) -> np.ndarray:
        return self._buffer.trajectory_features(slots)


class LowPriorityWorker:
    """One daemon thread, at `niceness` above its process (Linux nice values are per
    thread), that runs the calls given to `run` one at a time while the caller waits. A
    thread of its own because a raised nice value cannot be lowered again without
    privilege."""

    def __init__(self, niceness: int):
        import queue

        self.niceness = niceness
        self.jobs: queue.Queue = queue.Queue()
        self.thread = threading.Thread(target=self._serve, name="refit", daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        if self.niceness:
            try:
                tid = threading.get_native_id()
                os.setpriority(os.PRIO_PROCESS, tid,
                               os.getpriority(os.PRIO_PROCESS, tid) + self.niceness)
            except (OSError, AttributeError):  # not Linux: the fit runs at normal priority
                pass
        while True:
            fn, args, done, out = self.jobs.get()
            try:
                out.append((True, fn(*args)))
            except BaseException as err:  # re-raised in the caller
                out.append((False, err))
            done.set()

    def run(self, fn, *args):
        done, out = threading.Event(), []
        self.jobs.put((fn, args, done, out))
        done.wait()
        ok, value = out[0]
        if not ok:
            raise value
        return value


class ReplayMemory:
    """Stores validated episodes and serves HER-relabelled batches drawn by its sampler.

    Thread-safe: storing and sampling take a lock (both are short); a refit (CDP) runs
    outside it and swaps its result in whole.
    """

    def __init__(self, spec: EpisodeSpec, reward_fn: RewardFn, config: ReplayConfig,
                 method_settings=None, shared: SharedConfig | None = None):
        """method_settings: the replay method's own settings (its class's `settings`
        dataclass, cdp_core.samplers), None for a method without any. shared: the run's HER
        settings and seed (the sampler's); None: SharedConfig's defaults."""
        sampler = sampler_class(config.replay_method)
        shared = shared if shared is not None else SharedConfig()
        self.her = HerSettings.of(shared)
        self.future_p = self.her.relabel_probability
        self.relabelling = self.her.relabelling
        self.spec = spec
        self.config = config
        self.method = config.replay_method
        self.reward_fn = reward_fn
        self.buffer = EpisodeBuffer(spec, config.capacity_transitions)
        self._worker: LowPriorityWorker | None = None  # made at the first refit
        self.rng = np.random.default_rng(shared.seed)
        self.lock = threading.Lock()
        self.refit_lock = threading.Lock()  # one refit at a time
        self.batches_served = 0
        self.sampler = sampler(_MemoryView(self), method_settings)
        self.log: EpisodeLog | None = None

    def occupancy(self) -> Occupancy:
        """Stored episodes and transitions, capacity and batches served, consistent with
        each other (taken under the lock, which storing and sampling hold)."""
        with self.lock:
            b = self.buffer
            return Occupancy(b.size, b.transitions, b.capacity, self.batches_served)

    @property
    def fits_model(self) -> bool:
        """Whether the replay method fits a model at a refit (CDP), which a restored buffer
        needs again."""
        return self.sampler.fits_model

    def attach_log(self, log: EpisodeLog) -> None:
        """Log every episode stored from now on (see cdp_core.episode_log)."""
        self.log = log

    def add_episode(self, episode: EpisodeArrays, key: tuple[str, int, int] | None = None,
                    on_stored: Callable[[], None] | None = None) -> int:
        """Store an episode; key, its (source, incarnation, sequence), goes to the log. A
        log write that fails (a full disk) raises OSError after the episode is stored: it
        is served, but a restart before the next snapshot would not recover it.
        on_stored(): called under the memory's lock once the episode is stored and logged
        (the replay node records it there, so that no snapshot holds an episode that its
        recording does not)."""
        with self.lock:
            index = self.buffer.stored_total
            slot = self.buffer.store(episode)
            self.sampler.stored(slot)
            try:
                if self.log is not None:
                    self.log.append(index, episode, key)
            finally:
                if on_stored is not None:
                    on_stored()
            return slot

    def recover(self, snapshot_path: str) -> tuple[dict | None, int]:
        """Restart after a crash or a stop: the snapshot, if there is one (`load`), then the
        episode log's records stored after it. Returns (the snapshot's metadata or None,
        the number of episodes taken from the log)."""
        meta = self.load(snapshot_path) if os.path.exists(snapshot_path) else None
        replayed = 0
        if self.log is not None:
            keys = {index: (source, incarnation, sequence)
                    for index, source, incarnation, sequence in self.log.keys()}
            for index, episode in self.log.records(after=self.buffer.stored_total):
                self.add_episode(episode, keys.get(index))  # re-logged with its key
                replayed += 1
        return meta, replayed

    def probabilities(self) -> np.ndarray:
        """CDP: (capacity,) replay probability of each slot, as the next draw will use it."""
        with self.lock:
            return self.sampler.probabilities()

    def check_batch_size(self, batch_size: int) -> None:
        if batch_size <= 0:
            raise RequestRefused(f"batch_size must be positive, got {batch_size}")
        if batch_size > self.config.max_batch_size:
            raise RequestRefused(
                f"batch_size {batch_size} exceeds max_batch_size {self.config.max_batch_size}")
        if self.buffer.size == 0:
            raise NothingStoredYet("the replay buffer is empty: no episode stored yet")

    def relabelling_now(self):
        """The run's relabelling, its future-only warm-up counted in env steps stored
        (episodes ever stored x the horizon); the default's: the future probability itself,
        whose draws are baselines'."""
        r = self.relabelling
        if r.is_default_path:
            return self.future_p
        return r.at(self.buffer.stored_total * self.spec.horizon)

    def sample(self, batch_size: int, n_step: int = 1) -> Batch:
        """A batch of transitions, with their next n_step - 1 steps when n_step > 1 (for
        multi-step returns); raises RequestRefused for bad sizes or an empty buffer."""
        with self.lock:
            self.check_batch_size(batch_size)
            b = self.buffer
            try:
                check_n_step(n_step, b.spec.horizon)
            except ValueError as err:
                raise RequestRefused(str(err)) from None
            draw = self.sampler.draw(batch_size, self.rng)
            tr = sample_transitions(b.o, b.ag, b.g, b.u, draw.slots, draw.t,
                                    self.relabelling_now(), self.reward_fn, self.rng, b.size)
            later = ((None, None) if n_step == 1 else
                     later_steps(b.o, b.ag, draw.slots, draw.t, tr["g"], n_step,
                                 self.reward_fn))
            self.batches_served += 1
        return Batch(tr["o"], tr["g"], tr["u"], tr["o2"], tr["r"], draw.slots, draw.t,
                     draw.weights, dict(draw.extras), *later, tr["source"], tr["goal_slot"])

    def update_priorities(self, slots: np.ndarray, t: np.ndarray, td_errors: np.ndarray) -> int:
        """PER: new priorities from the learner's |TD errors|; refused whole on bad input
        (and by methods that keep no TD priorities). Returns how many were updated."""
        if not self.sampler.keeps_td_priorities:
            raise RequestRefused(f"replay_method {self.method!r} keeps no TD priorities")
        slots, t = np.asarray(slots, np.int64), np.asarray(t, np.int64)
        td_errors = np.asarray(td_errors, np.float64)
        if not (slots.shape == t.shape == td_errors.shape) or slots.ndim != 1:
            raise RequestRefused(
                f"index and TD arrays differ in length: {slots.size} trajectory indices, "
                f"{t.size} time indices, {td_errors.size} TD errors")
        if not np.isfinite(td_errors).all():
            raise RequestRefused("TD errors contain NaN or Inf")
        if (td_errors < 0).any():
            raise RequestRefused("TD errors must be |TD| >= 0; got negative values")
        with self.lock:
            if slots.size and (slots.min() < 0 or t.min() < 0 or slots.max() >= self.buffer.size
                               or t.max() >= self.spec.horizon):
                raise RequestRefused(
                    f"unknown transition: trajectory index < {self.buffer.size} and time "
                    f"index < {self.spec.horizon} required")
            self.sampler.update_priorities(slots, t, td_errors)
        return int(slots.size)

    def refit(self, epoch: int) -> RefitReport:
        """End-of-epoch call: CDP refits its density model; other methods only report. The
        fit runs outside the lock (storing and sampling go on with the old priorities) and
        its result is swapped in whole; a second refit while one runs is refused."""
        if not self.refit_lock.acquire(blocking=False):
            raise RequestRefused("a refit is already running")
        try:
            with self.lock:
                work = self.sampler.refit_begin(epoch)
            if isinstance(work, RefitReport):
                return work
            result = self._refit_worker().run(self.sampler.refit_compute, work)
            with self.lock:
                return self.sampler.refit_commit(epoch, work, result)
        finally:
            self.refit_lock.release()

    def _refit_worker(self) -> "LowPriorityWorker":
        if self._worker is None:
            self._worker = LowPriorityWorker(self.config.refit_niceness)
        return self._worker

    # ---- checkpoint -----------------------------------------------------------------------

    def _checkpoint_meta(self) -> dict:
        s = self.spec
        return {"format": CHECKPOINT_FORMAT, "env_id": s.env_id, "horizon": s.horizon,
                "obs_dim": s.obs_dim, "goal_dim": s.goal_dim, "action_dim": s.action_dim,
                "capacity_episodes": self.buffer.capacity, "replay_method": self.method}

    def save(self, path: str, epoch: int,
             extra_state: Callable[[], object] | None = None,
             before_drop: Callable[[], None] | None = None) -> int:
        """Write the stored episodes and the sampler state to `path` (.npz), atomically
        (a crash mid-write leaves the previous file). The copy is taken under the lock
        (a memcpy, tenths of a second for a full 1e6-transition buffer); the write is not.
        CDP keeps no fitted model here: `load` is followed by a refit on the restored
        buffer. extra_state() is called under the same lock and kept as the metadata's
        "extra" (the replay node's duplicate filter). before_drop(): called once the file is
        in place, before the episode-log segments it covers are deleted (the replay node
        writes its recording out there: an episode leaves the log only once it is in a bag
        on disk; if it raises, the segments stay). Returns the number of episodes saved."""
        with self.lock:
            b, n = self.buffer, self.buffer.size
            arrays = b.filled_copy()
            sampler_arrays, sampler_meta = self.sampler.state()
            arrays.update(sampler_arrays)
            meta = {**self._checkpoint_meta(), "epoch": int(epoch), "size": n,
                    "stored_total": b.stored_total, "batches_served": self.batches_served,
                    "rng": self.rng.bit_generator.state, **sampler_meta}
            if extra_state is not None:
                meta["extra"] = extra_state()
            # Episodes stored from here on go to a new log segment; the older ones are in
            # this snapshot once it is written.
            covered = self.log.rotate() if self.log is not None else None
        directory = os.path.dirname(os.path.abspath(path))
        os.makedirs(directory, exist_ok=True)
        tmp = os.path.join(directory, f".{os.path.basename(path)}.tmp")
        try:
            with open(tmp, "wb") as f:
                np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
            os.replace(tmp, path)
        except OSError:  # a full disk: no partial file; the log segments keep the episodes
            try:
                os.remove(tmp)
            except OSError:
                pass
            raise
        if before_drop is not None:
            before_drop()
        if covered is not None:
            self.log.drop_through(covered)
        return n

    def load(self, path: str) -> dict:
        """Restore a `save`d buffer into this (empty) memory; returns the file's metadata.

        Raises CheckpointMismatch (and changes nothing) if the file is for another task,
        capacity or replay method, or its arrays do not have the shapes it claims."""
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            expected = self._checkpoint_meta()
            wrong = {k: (meta.get(k), v) for k, v in expected.items() if meta.get(k) != v}
            if wrong:
                raise CheckpointMismatch(
                    f"replay checkpoint {path} does not fit this replay node: " + ", ".join(
                        f"{k} is {got!r}, here {want!r}" for k, (got, want) in wrong.items()))
            n = int(meta["size"])
            arrays = {k: f[k] for k in f.files if k != "meta"}
        b = self.buffer
        problem = b.check_restorable(arrays, n) or self.sampler.check_state(arrays, meta, n)
        if problem:
            raise CheckpointMismatch(f"replay checkpoint {path}: {problem}")
        with self.lock:
            if b.size:
                raise RuntimeError("load into a replay memory that already holds episodes")
            b.restore(arrays, n, int(meta["stored_total"]))
            self.batches_served = int(meta["batches_served"])
            self.rng.bit_generator.state = meta["rng"]
            self.sampler.restore(arrays, meta, n)
        return meta


def recover_with_filter(memory: ReplayMemory, admission: EpisodeAdmission,
                        snapshot_path: str) -> tuple[dict | None, int]:
    """A replay node's restart: `memory.recover` (the snapshot, then the episode log's
    episodes stored after it), and into `admission` the duplicate filter of every episode
    the memory then holds (the snapshot's filter plus the log's keys). Returns recover's
    (the snapshot's metadata or None, the number of episodes taken from the log)."""
    meta, logged = memory.recover(snapshot_path)
    admission.restore((meta or {}).get("extra", {}).get("admission", []))
    if memory.log is not None:
        for _, source, incarnation, sequence in memory.log.keys():
            admission.mark(source, incarnation, sequence)
    return meta, logged


def read_held(snapshot_path: str, env_id: str,
              config: ReplayConfig | None = None) -> tuple[ReplayMemory, EpisodeAdmission]:
    """What a replay node restarted on snapshot_path (and its episode log) would hold: its
    memory and its duplicate filter, read back the same way (for benches and tests)."""
    from .envs import make_env, task_of

    env = make_env(env_id)
    try:
        task = task_of(env, env_id)
    finally:
        env.close()
    memory = ReplayMemory(task.episode, task.success, config or ReplayConfig())
    memory.attach_log(EpisodeLog(snapshot_path + ".episodes", memory.spec))
    admission = EpisodeAdmission(memory.spec)
    recover_with_filter(memory, admission, snapshot_path)
    return memory, admission
