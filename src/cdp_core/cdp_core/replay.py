"""The replay memory served by the replay node: storage, one sampler per replay method,
request checks, checkpoints.

ReplayMemory stores episodes and relabels batches (HER); which transitions a batch holds
is its sampler's business: UniformSampler (DDPG+HER), CdpSampler (+ Curiosity-Driven
Prioritization: trajectories by rank of complementary density under a V-GMM refitted each
epoch) or PerSampler (+ Prioritized Experience Replay over transitions). A fourth method is
a fourth class in SAMPLERS; nothing else changes.
"""
from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .buffer import EpisodeBuffer
from .density import DensityConfig, TrajectoryDensityModel, complementary_density, log_sum_density
from .episode import EpisodeAdmission, EpisodeArrays
from .episode_log import EpisodeLog
from .her import RewardFn, future_probability, sample_transitions, sample_uniform
from .priorities import RankPrioritizer
from .spec import EpisodeSpec
from .sumtree import PrioritizedTransitionSampler

REPLAY_STRATEGIES = ("future", "none")


class RequestRefused(ValueError):
    """A sampling or refit request that cannot be served; the message says why."""


class CheckpointMismatch(ValueError):
    """A replay checkpoint written for another task, buffer size or replay method."""


CHECKPOINT_FORMAT = 1


@dataclass
class ReplayConfig:
    """Replay settings; defaults are those of the paper's code base (baselines her)."""

    replay_method: str = "uniform"
    """Which trajectories are replayed: uniform (DDPG+HER), cdp (+ Curiosity-Driven
    Prioritization) or per (+ PER)."""
    replay_strategy: str = "future"
    """HER goal relabelling: future, or none (plain DDPG)."""
    replay_k: int = 4
    """HER ratio: relabelled transitions per original one ('future')."""
    capacity_transitions: int = 1_000_000
    """Buffer capacity in transitions (whole episodes kept)."""
    max_batch_size: int = 65_536
    """Largest SampleBatch request served; larger ones are refused."""
    seed: int = 0
    """Seed of the sampler."""
    density: DensityConfig = field(default_factory=DensityConfig)
    """CDP: the V-GMM settings (parameters density.*)."""
    rank_exponent: float = 1.0
    """CDP: p proportional to rank^exponent (1: the paper; 1/temperature in the authors'
    later code)."""
    per_alpha: float = 0.6
    """PER (Schaul et al. 2016, proportional): priority (|TD| + eps)^alpha."""
    per_beta0: float = 0.4
    """PER: importance-weight exponent at the start, annealed to 1."""
    per_beta_steps: int = 100_000
    """PER: sampled batches over which beta anneals to 1."""
    per_eps: float = 1e-6
    """PER: added to |TD|."""
    per_max_td: float = 0.0
    """PER: larger |TD| is clipped to this before it becomes a priority (0: the task's
    horizon T, the widest TD possible when rewards lie in [-1, 0] and returns in
    [-1/(1-gamma), 0] with the default gamma 1 - 1/T), so that one absurd TD cannot pin
    PER's maximum priority, which every new transition inherits, far above all others."""


@dataclass
class RefitReport:
    stored_episodes: int
    stored_transitions: int
    fit_time_s: float = 0.0
    fit_iterations: int = 0
    converged: bool = False
    effective_components: int = 0
    fit_samples: int = 0
    lower_bound: float = 0.0
    log_density_min: float = 0.0
    log_density_mean: float = 0.0
    log_density_max: float = 0.0
    max_probability: float = 0.0
    effective_trajectories: float = 0.0
    fitted: bool = False
    message: str = ""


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
    complementary: np.ndarray | None = None  # CDP: complementary density per transition


class Sampler:
    """How one replay method picks a batch's transitions, and what state it keeps.

    `stored` and `draw` are called with the memory's lock held; `update_priorities` and
    `refit` take it themselves (a refit fits outside it). The base class is uniform."""

    fits_model = False  # refit fits a model (and is redone on a restored buffer)

    def __init__(self, memory: "ReplayMemory"):
        self.memory = memory

    def stored(self, slot: int) -> None:
        """An episode was written to `slot` (new, or overwriting the oldest)."""

    def draw(self, batch_size: int, rng: np.random.Generator):
        """(slots, t, importance weights or None, complementary densities or None)."""
        slots, t = sample_uniform(self.memory.buffer.size, self.memory.spec.horizon,
                                  batch_size, rng)
        return slots, t, None, None

    def update_priorities(self, slots: np.ndarray, t: np.ndarray, td_errors: np.ndarray) -> int:
        raise RequestRefused(f"replay_method {self.memory.method!r} keeps no TD priorities")

    def probabilities(self) -> np.ndarray:
        raise RequestRefused(f"replay_method {self.memory.method!r} keeps no trajectory "
                             "priorities")

    def refit(self, epoch: int) -> RefitReport:
        m = self.memory
        with m.lock:
            return RefitReport(m.buffer.size, m.buffer.transitions,
                               message=f"epoch {epoch}: {m.method} replay fits no model")

    def state(self) -> tuple[dict, dict]:
        """(arrays, metadata) for a checkpoint; called with the lock held."""
        return {}, {}

    def check_state(self, arrays: dict, meta: dict, n: int) -> str:
        """Why a checkpoint's sampler state cannot be restored ('' if it can)."""
        return ""

    def restore(self, arrays: dict, meta: dict, n: int) -> None:
        """Load `state`; called with the lock held, after the buffer is restored."""


class UniformSampler(Sampler):
    """DDPG+HER: every stored transition equally likely."""


class CdpSampler(Sampler):
    """CDP (the paper's Method): trajectories drawn with probability proportional to the rank
    of their complementary density under a V-GMM fitted on the whole buffer at each epoch
    end; the time step within a trajectory uniform, as HER's. Uniform until the first fit.
    The model is not checkpointed: a restored buffer is refitted (fits_model)."""

    fits_model = True

    def __init__(self, memory: "ReplayMemory"):
        super().__init__(memory)
        capacity = memory.buffer.capacity
        config = memory.config
        self.density = TrajectoryDensityModel(config.density)
        self.prioritizer = RankPrioritizer(capacity, config.rank_exponent)
        self.complementary = np.full(capacity, np.nan, np.float32)
        self.log_normalizer: float | None = None
        # Slots stored since the last refit and not yet scored: they are scored together
        # before the next draw (one model call and one re-rank per burst of episodes
        # instead of one per episode; each re-rank is O(N log N)).
        self.unscored = np.zeros(capacity, bool)
        self.refit_lock = threading.Lock()  # one refit at a time

    def stored(self, slot: int) -> None:
        self.prioritizer.set_size(self.memory.buffer.size)
        if self.log_normalizer is not None:
            self.unscored[slot] = True

    def _score_unscored(self) -> None:
        """Score the episodes stored since the last refit by the current model, on the
        scale of that refit. Call with the memory's lock held."""
        slots = np.flatnonzero(self.unscored)
        if not slots.size:
            return
        self.unscored[slots] = False
        log_density = self.density.log_density(self.memory.buffer.trajectory_features(slots))
        comp = complementary_density(log_density, self.log_normalizer)
        self.prioritizer.assign(slots, comp, log_density)
        self.complementary[slots] = comp

    def probabilities(self) -> np.ndarray:
        with self.memory.lock:
            self._score_unscored()
            return self.prioritizer.probabilities()

    def draw(self, batch_size: int, rng: np.random.Generator):
        self._score_unscored()
        slots = self.prioritizer.sample(batch_size, rng)
        t = rng.integers(0, self.memory.spec.horizon, batch_size)
        complementary = self.complementary[slots] if self.log_normalizer is not None else None
        return slots, t, None, complementary

    def refit(self, epoch: int) -> RefitReport:
        """Refit the V-GMM on the whole buffer and swap in new priorities; the fit runs
        outside the lock, so storing and sampling go on (with the old priorities)."""
        if not self.refit_lock.acquire(blocking=False):
            raise RequestRefused("a refit is already running")
        try:
            return self._refit(epoch)
        finally:
            self.refit_lock.release()

    def _refit(self, epoch: int) -> RefitReport:
        m = self.memory
        with m.lock:
            size = m.buffer.size
            stored_before = m.buffer.stored_total
            if size < m.config.density.n_components:
                return RefitReport(
                    size, size * m.spec.horizon,
                    message=f"epoch {epoch}: {size} stored trajectories are too few to fit a "
                            f"{m.config.density.n_components}-component density model")
            features = m.buffer.trajectory_features().copy()
        fit = self.density.fit(features)
        log_density = self.density.log_density(features)
        with m.lock:
            b = m.buffer
            full = np.empty(b.size, np.float64)
            full[:size] = log_density
            # Episodes stored during the fit (new slots or overwritten ones): score them too.
            stored_since = b.stored_total - stored_before
            if stored_since:
                changed = np.unique((stored_before + np.arange(stored_since)) % b.capacity)
                full[changed] = self.density.log_density(b.trajectory_features(changed))
            comp = complementary_density(full)
            self.unscored[:] = False  # every filled slot is scored above
            self.prioritizer.set_size(b.size)
            snapshot = self.prioritizer.refresh(np.arange(b.size), comp, full)
            self.complementary[: b.size] = comp
            self.log_normalizer = log_sum_density(full)
            probs = snapshot.probs
            return RefitReport(
                b.size, b.transitions, fit_time_s=fit.fit_time_s, fit_iterations=fit.iterations,
                converged=fit.converged, effective_components=fit.effective_components,
                fit_samples=fit.fit_samples, lower_bound=fit.lower_bound,
                log_density_min=float(full.min()), log_density_mean=float(full.mean()),
                log_density_max=float(full.max()), max_probability=float(probs.max()),
                effective_trajectories=float(1.0 / np.square(probs).sum()), fitted=True,
                message=(f"epoch {epoch}: fitted on {fit.fit_samples} trajectories in "
                         f"{fit.fit_time_s:.2f} s, {fit.iterations} iterations"
                         + ("" if fit.converged else " (not converged)")
                         + "".join(f"; sklearn: {w}" for w in fit.warnings[:2])))

    def restore(self, arrays: dict, meta: dict, n: int) -> None:
        self.prioritizer.set_size(n)


class PerSampler(Sampler):
    """PER (Schaul et al. 2016, proportional) over stored transitions: priority
    (|TD| + eps)^alpha from the learner's TD errors, importance weights with beta annealed
    to 1; new transitions at the largest priority so far."""

    def __init__(self, memory: "ReplayMemory"):
        super().__init__(memory)
        c = memory.config
        self.max_td = c.per_max_td or float(memory.spec.horizon)
        self.per = PrioritizedTransitionSampler(memory.buffer.capacity * memory.spec.horizon,
                                                c.per_alpha, c.per_beta0, c.per_beta_steps,
                                                c.per_eps)

    def stored(self, slot: int) -> None:
        T = self.memory.spec.horizon
        self.per.add(slot * T + np.arange(T))

    def draw(self, batch_size: int, rng: np.random.Generator):
        T = self.memory.spec.horizon
        index, w = self.per.sample(batch_size, self.memory.buffer.transitions, rng)
        return index // T, index % T, w.astype(np.float32), None

    def update_priorities(self, slots: np.ndarray, t: np.ndarray, td_errors: np.ndarray) -> int:
        """New priorities from the learner's |TD errors|; refused whole on bad input."""
        m = self.memory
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
        td_errors = np.minimum(td_errors, self.max_td)
        with m.lock:
            if slots.size and (slots.max() >= m.buffer.size or t.max() >= m.spec.horizon):
                raise RequestRefused(
                    f"unknown transition: trajectory index < {m.buffer.size} and time "
                    f"index < {m.spec.horizon} required")
            self.per.update_priorities(slots * m.spec.horizon + t, td_errors)
        return int(slots.size)

    def state(self) -> tuple[dict, dict]:
        index = np.arange(self.memory.buffer.size * self.memory.spec.horizon)
        return ({"per_priorities": self.per.tree.get(index)},
                {"per_max_priority": self.per.max_priority, "per_steps": self.per.steps})

    def check_state(self, arrays: dict, meta: dict, n: int) -> str:
        pri = arrays.get("per_priorities")
        expected = (n * self.memory.spec.horizon,)
        if pri is None or pri.shape != expected:
            return f"per_priorities is {'missing' if pri is None else pri.shape}, expected {expected}"
        if not (np.isfinite(pri).all() and (pri > 0).all()):
            return "PER priorities must be finite and positive"
        return ""

    def restore(self, arrays: dict, meta: dict, n: int) -> None:
        self.per.restore(arrays["per_priorities"], meta["per_max_priority"], meta["per_steps"])


SAMPLERS: dict[str, type[Sampler]] = {"uniform": UniformSampler, "cdp": CdpSampler,
                                      "per": PerSampler}
REPLAY_METHODS = tuple(SAMPLERS)


class ReplayMemory:
    """Stores validated episodes and serves HER-relabelled batches drawn by its sampler.

    Thread-safe: storing and sampling take a lock (both are short); a refit (CDP) runs
    outside it and swaps its result in whole.
    """

    def __init__(self, spec: EpisodeSpec, reward_fn: RewardFn, config: ReplayConfig):
        if config.replay_method not in SAMPLERS:
            raise ValueError(f"replay_method must be one of {REPLAY_METHODS}, "
                             f"not {config.replay_method!r}")
        if config.replay_strategy not in REPLAY_STRATEGIES:
            raise ValueError(f"replay_strategy must be one of {REPLAY_STRATEGIES}, "
                             f"not {config.replay_strategy!r}")
        self.spec = spec
        self.config = config
        self.method = config.replay_method
        self.reward_fn = reward_fn
        self.buffer = EpisodeBuffer(spec, config.capacity_transitions)
        self.future_p = (future_probability(config.replay_k)
                         if config.replay_strategy == "future" else 0.0)
        self.rng = np.random.default_rng(config.seed)
        self.lock = threading.Lock()
        self.batches_served = 0
        self.sampler = SAMPLERS[self.method](self)
        self.log: EpisodeLog | None = None

    def attach_log(self, log: EpisodeLog) -> None:
        """Log every episode stored from now on (see cdp_core.episode_log)."""
        self.log = log

    def add_episode(self, episode: EpisodeArrays, key: tuple[str, int, int] | None = None) -> int:
        """Store an episode; key, its (source, incarnation, sequence), goes to the log."""
        with self.lock:
            index = self.buffer.stored_total
            slot = self.buffer.store(episode)
            self.sampler.stored(slot)
            if self.log is not None:
                self.log.append(index, episode, key)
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
        return self.sampler.probabilities()

    def check_batch_size(self, batch_size: int) -> None:
        if batch_size <= 0:
            raise RequestRefused(f"batch_size must be positive, got {batch_size}")
        if batch_size > self.config.max_batch_size:
            raise RequestRefused(
                f"batch_size {batch_size} exceeds max_batch_size {self.config.max_batch_size}")
        if self.buffer.size == 0:
            raise RequestRefused("the replay buffer is empty: no episode stored yet")

    def sample(self, batch_size: int) -> Batch:
        """A batch of transitions; raises RequestRefused for bad sizes or an empty buffer."""
        with self.lock:
            self.check_batch_size(batch_size)
            b = self.buffer
            slots, t, weights, complementary = self.sampler.draw(batch_size, self.rng)
            tr = sample_transitions(b.o, b.ag, b.g, b.u, slots, t, self.future_p,
                                    self.reward_fn, self.rng)
            self.batches_served += 1
        return Batch(tr["o"], tr["g"], tr["u"], tr["o2"], tr["r"], slots, t, weights,
                     complementary)

    def update_priorities(self, slots: np.ndarray, t: np.ndarray, td_errors: np.ndarray) -> int:
        """PER: new priorities from the learner's |TD errors|; refused whole on bad input
        (and by methods that keep no TD priorities)."""
        return self.sampler.update_priorities(slots, t, td_errors)

    def refit(self, epoch: int) -> RefitReport:
        """End-of-epoch call: CDP refits its density model; other methods only report."""
        return self.sampler.refit(epoch)

    # ---- checkpoint -----------------------------------------------------------------------

    def _checkpoint_meta(self) -> dict:
        s = self.spec
        return {"format": CHECKPOINT_FORMAT, "env_id": s.env_id, "horizon": s.horizon,
                "obs_dim": s.obs_dim, "goal_dim": s.goal_dim, "action_dim": s.action_dim,
                "capacity_episodes": self.buffer.capacity, "replay_method": self.method}

    def save(self, path: str, epoch: int,
             extra_state: Callable[[], object] | None = None) -> int:
        """Write the stored episodes and the sampler state to `path` (.npz), atomically
        (a crash mid-write leaves the previous file). The copy is taken under the lock
        (a memcpy, tenths of a second for a full 1e6-transition buffer); the write is not.
        CDP keeps no fitted model here: `load` is followed by a refit on the restored
        buffer. extra_state() is called under the same lock and kept as the metadata's
        "extra" (the replay node's duplicate filter). Returns the number of episodes saved."""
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
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, path)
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
    from .envs import make_env, spec_of
    from .rewards import GoalReward

    env = make_env(env_id)
    try:
        memory = ReplayMemory(spec_of(env, env_id), GoalReward.from_env(env),
                              config or ReplayConfig())
    finally:
        env.close()
    memory.attach_log(EpisodeLog(snapshot_path + ".episodes", memory.spec))
    admission = EpisodeAdmission(memory.spec)
    recover_with_filter(memory, admission, snapshot_path)
    return memory, admission
