"""The replay memory served by the replay node: storage, sampling methods, request checks."""
from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass, field

import numpy as np

from .buffer import EpisodeBuffer
from .density import DensityConfig, TrajectoryDensityModel, complementary_density, log_sum_density
from .episode import EpisodeArrays
from .her import RewardFn, future_probability, sample_transitions, sample_uniform
from .priorities import RankPrioritizer
from .spec import EpisodeSpec
from .sumtree import PrioritizedTransitionSampler

# uniform: DDPG+HER; cdp: + Curiosity-Driven Prioritization; per: + Prioritized Experience Replay.
REPLAY_METHODS = ("uniform", "cdp", "per")
REPLAY_STRATEGIES = ("future", "none")


class RequestRefused(ValueError):
    """A sampling or refit request that cannot be served; the message says why."""


class CheckpointMismatch(ValueError):
    """A replay checkpoint written for another task, buffer size or replay method."""


CHECKPOINT_FORMAT = 1


@dataclass
class ReplayConfig:
    """Replay settings; defaults are those of the paper's code base (baselines her)."""

    replay_method: str = "uniform"        # which trajectories are replayed: uniform (DDPG+HER)
    replay_strategy: str = "future"       # HER goal relabelling: future, or none (plain DDPG)
    replay_k: int = 4                     # relabelled transitions per original ('future')
    capacity_transitions: int = 1_000_000  # buffer size in transitions (whole episodes kept)
    max_batch_size: int = 65_536          # larger requests are refused
    seed: int = 0
    # CDP: the V-GMM settings and the rank exponent (1 = the paper: p proportional to rank).
    density: DensityConfig = field(default_factory=DensityConfig)
    rank_exponent: float = 1.0
    # PER (Schaul et al. 2016, proportional): priority (|TD| + eps)^alpha, importance
    # weights with beta annealed from per_beta0 to 1 over per_beta_steps sampled batches.
    per_alpha: float = 0.6
    per_beta0: float = 0.4
    per_beta_steps: int = 100_000
    per_eps: float = 1e-6
    # PER: |TD| above this is clipped before it becomes a priority (0: the task's horizon T,
    # the widest TD possible when rewards lie in [-1, 0] and returns in [-1/(1-gamma), 0]
    # with the default gamma 1 - 1/T). One absurd TD then cannot pin PER's maximum
    # priority, which every new transition inherits, far above all others.
    per_max_td: float = 0.0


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


class ReplayMemory:
    """Stores validated episodes and serves HER-relabelled batches.

    Thread-safe: storing and sampling take a lock (both are short); a refit (CDP) runs
    outside it and swaps its result in whole.
    """

    def __init__(self, spec: EpisodeSpec, reward_fn: RewardFn, config: ReplayConfig):
        if config.replay_method not in REPLAY_METHODS:
            raise ValueError(f"replay_method must be one of {REPLAY_METHODS}, "
                             f"not {config.replay_method!r}")
        if config.replay_strategy not in REPLAY_STRATEGIES:
            raise ValueError(f"replay_strategy must be one of {REPLAY_STRATEGIES}, "
                             f"not {config.replay_strategy!r}")
        self.spec = spec
        self.config = config
        self.reward_fn = reward_fn
        self.buffer = EpisodeBuffer(spec, config.capacity_transitions)
        self.future_p = (future_probability(config.replay_k)
                         if config.replay_strategy == "future" else 0.0)
        self.rng = np.random.default_rng(config.seed)
        self.lock = threading.Lock()
        self.refit_lock = threading.Lock()  # one refit at a time
        self.batches_served = 0
        capacity = self.buffer.capacity
        self.method = config.replay_method
        if self.method == "cdp":
            self.density = TrajectoryDensityModel(config.density)
            self.prioritizer = RankPrioritizer(capacity, config.rank_exponent)
            self.complementary = np.full(capacity, np.nan, np.float32)
            self.log_normalizer: float | None = None
            # Slots stored since the last refit and not yet scored: they are scored together
            # before the next draw (one model call and one re-rank per burst of episodes
            # instead of one per episode; each re-rank is O(N log N)).
            self.unscored = np.zeros(capacity, bool)
        if self.method == "per":
            self.max_td = config.per_max_td or float(spec.horizon)
            self.per = PrioritizedTransitionSampler(
                capacity * spec.horizon, config.per_alpha, config.per_beta0,
                config.per_beta_steps, config.per_eps)

    def add_episode(self, episode: EpisodeArrays) -> int:
        with self.lock:
            slot = self.buffer.store(episode)
            if self.method == "cdp":
                self.prioritizer.set_size(self.buffer.size)
                if self.log_normalizer is not None:
                    self.unscored[slot] = True
            elif self.method == "per":
                T = self.spec.horizon
                self.per.add(slot * T + np.arange(T))
            return slot

    def _score_unscored_locked(self) -> None:
        """CDP: score the episodes stored since the last refit by the current model, on the
        scale of that refit. Call with self.lock held."""
        slots = np.flatnonzero(self.unscored)
        if not slots.size:
            return
        self.unscored[slots] = False
        log_density = self.density.log_density(self.buffer.trajectory_features(slots))
        comp = complementary_density(log_density, self.log_normalizer)
        self.prioritizer.assign(slots, comp, log_density)
        self.complementary[slots] = comp

    def probabilities(self) -> np.ndarray:
        """CDP: (capacity,) replay probability of each slot, as the next draw will use it."""
        if self.method != "cdp":
            raise RequestRefused(f"replay_method {self.method!r} keeps no trajectory priorities")
        with self.lock:
            self._score_unscored_locked()
            return self.prioritizer.probabilities()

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
            b, T = self.buffer, self.spec.horizon
            weights = complementary = None
            if self.method == "cdp":
                # Trajectories by rank of complementary density; the time step as in HER.
                self._score_unscored_locked()
                slots = self.prioritizer.sample(batch_size, self.rng)
                t = self.rng.integers(0, T, batch_size)
                if self.log_normalizer is not None:
                    complementary = self.complementary[slots]
            elif self.method == "per":
                index, w = self.per.sample(batch_size, b.transitions, self.rng)
                slots, t = index // T, index % T
                weights = w.astype(np.float32)
            else:
                slots, t = sample_uniform(b.size, T, batch_size, self.rng)
            tr = sample_transitions(b.o, b.ag, b.g, b.u, slots, t, self.future_p,
                                    self.reward_fn, self.rng)
            self.batches_served += 1
        return Batch(tr["o"], tr["g"], tr["u"], tr["o2"], tr["r"], slots, t, weights,
                     complementary)

    def update_priorities(self, slots: np.ndarray, t: np.ndarray, td_errors: np.ndarray) -> int:
        """PER: new priorities from the learner's |TD errors|; refused whole on bad input."""
        if self.method != "per":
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
        td_errors = np.minimum(td_errors, self.max_td)
        with self.lock:
            if slots.size and (slots.max() >= self.buffer.size or t.max() >= self.spec.horizon):
                raise RequestRefused(
                    f"unknown transition: trajectory index < {self.buffer.size} and time "
                    f"index < {self.spec.horizon} required")
            self.per.update_priorities(slots * self.spec.horizon + t, td_errors)
        return int(slots.size)

    def refit(self, epoch: int) -> RefitReport:
        """End-of-epoch call. CDP refits the V-GMM on the whole buffer and swaps in new
        priorities; the fit runs outside the lock, so storing and sampling go on (with the
        old priorities) meanwhile. Other methods only report the buffer."""
        if self.method != "cdp":
            with self.lock:
                return RefitReport(self.buffer.size, self.buffer.transitions,
                                   message=f"epoch {epoch}: {self.method} replay fits no model")
        if not self.refit_lock.acquire(blocking=False):
            raise RequestRefused("a refit is already running")
        try:
            return self._refit_cdp(epoch)
        finally:
            self.refit_lock.release()

    def _refit_cdp(self, epoch: int) -> RefitReport:
        with self.lock:
            size = self.buffer.size
            stored_before = self.buffer.stored_total
            if size < self.config.density.n_components:
                return RefitReport(
                    size, size * self.spec.horizon,
                    message=f"epoch {epoch}: {size} stored trajectories are too few to fit a "
                            f"{self.config.density.n_components}-component density model")
            features = self.buffer.trajectory_features().copy()
        fit = self.density.fit(features)
        log_density = self.density.log_density(features)
        with self.lock:
            b = self.buffer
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
                         + ("" if fit.converged else " (not converged)")))

    # ---- checkpoint -----------------------------------------------------------------------

    def _checkpoint_meta(self) -> dict:
        s = self.spec
        return {"format": CHECKPOINT_FORMAT, "env_id": s.env_id, "horizon": s.horizon,
                "obs_dim": s.obs_dim, "goal_dim": s.goal_dim, "action_dim": s.action_dim,
                "capacity_episodes": self.buffer.capacity, "replay_method": self.method}

    def save(self, path: str, epoch: int) -> int:
        """Write the stored episodes and the sampler state to `path` (.npz), atomically
        (a crash mid-write leaves the previous file). The copy is taken under the lock
        (a memcpy, tenths of a second for a full 1e6-transition buffer); the write is not.
        CDP keeps no fitted model here: `load` is followed by a refit on the restored
        buffer. Returns the number of episodes saved."""
        with self.lock:
            b, n = self.buffer, self.buffer.size
            arrays = b.filled_copy()
            meta = {**self._checkpoint_meta(), "epoch": int(epoch), "size": n,
                    "stored_total": b.stored_total, "batches_served": self.batches_served,
                    "rng": self.rng.bit_generator.state}
            if self.method == "per":
                index = np.arange(n * self.spec.horizon)
                arrays["per_priorities"] = self.per.tree.get(index)
                meta["per_max_priority"] = self.per.max_priority
                meta["per_steps"] = self.per.steps
        directory = os.path.dirname(os.path.abspath(path))
        os.makedirs(directory, exist_ok=True)
        tmp = os.path.join(directory, f".{os.path.basename(path)}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, path)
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
            n, T = int(meta["size"]), self.spec.horizon
            arrays = {k: f[k] for k in f.files if k != "meta"}
        b = self.buffer
        problem = b.check_restorable(arrays, n)
        if not problem and self.method == "per":
            pri = arrays.get("per_priorities")
            if pri is None or pri.shape != (n * T,):
                got = "missing" if pri is None else pri.shape
                problem = f"per_priorities is {got}, expected {(n * T,)}"
            elif not (np.isfinite(pri).all() and (pri > 0).all()):
                problem = "PER priorities must be finite and positive"
        if problem:
            raise CheckpointMismatch(f"replay checkpoint {path}: {problem}")
        with self.lock:
            if b.size:
                raise RuntimeError("load into a replay memory that already holds episodes")
            b.restore(arrays, n, int(meta["stored_total"]))
            self.batches_served = int(meta["batches_served"])
            self.rng.bit_generator.state = meta["rng"]
            if self.method == "cdp":
                self.prioritizer.set_size(n)
            elif self.method == "per":
                self.per.restore(arrays["per_priorities"], meta["per_max_priority"],
                                 meta["per_steps"])
        return meta
