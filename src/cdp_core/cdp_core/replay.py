"""The replay memory served by the replay node: storage, sampling methods, request checks."""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from .buffer import EpisodeBuffer
from .episode import EpisodeArrays
from .her import RewardFn, future_probability, sample_transitions, sample_uniform
from .spec import EpisodeSpec

REPLAY_METHODS = ("uniform",)
REPLAY_STRATEGIES = ("future", "none")


class RequestRefused(ValueError):
    """A sampling or refit request that cannot be served; the message says why."""


@dataclass
class ReplayConfig:
    """Replay settings; defaults are those of the paper's code base (baselines her)."""

    replay_method: str = "uniform"        # which trajectories are replayed: uniform (DDPG+HER)
    replay_strategy: str = "future"       # HER goal relabelling: future, or none (plain DDPG)
    replay_k: int = 4                     # relabelled transitions per original ('future')
    capacity_transitions: int = 1_000_000  # buffer size in transitions (whole episodes kept)
    max_batch_size: int = 65_536          # larger requests are refused
    seed: int = 0


@dataclass
class RefitReport:
    stored_episodes: int
    stored_transitions: int
    fit_time_s: float = 0.0
    fit_iterations: int = 0
    converged: bool = False
    effective_components: int = 0
    fit_samples: int = 0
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
    extras: dict = field(default_factory=dict)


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
        self.batches_served = 0

    def add_episode(self, episode: EpisodeArrays) -> int:
        with self.lock:
            return self.buffer.store(episode)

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
            slots, t = sample_uniform(b.size, self.spec.horizon, batch_size, self.rng)
            tr = sample_transitions(b.o, b.ag, b.g, b.u, slots, t, self.future_p,
                                    self.reward_fn, self.rng)
            self.batches_served += 1
        return Batch(tr["o"], tr["g"], tr["u"], tr["o2"], tr["r"], slots, t)

    def refit(self, epoch: int) -> RefitReport:
        """End-of-epoch call. Uniform replay fits no model and only reports the buffer."""
        with self.lock:
            return RefitReport(self.buffer.size, self.buffer.transitions,
                               message=f"epoch {epoch}: {self.config.replay_method} replay, no density model")
