"""Hindsight Experience Replay: transitions with goals relabelled by the 'future' strategy."""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable

import numpy as np

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

REPLAY_STRATEGIES = ("future", "none")


def future_probability(replay_k: int) -> float:
    """Fraction of relabelled transitions: replay_k relabelled per original (0 = no HER)."""
    if replay_k < 0:
        raise ValueError("replay_k must be >= 0")
    return 1.0 - 1.0 / (1.0 + replay_k)


def relabel_probability(replay_strategy: str, replay_k: int) -> float:
    """The share of sampled transitions whose goal is relabelled, for a run's HER settings:
    the one place they are checked and turned into a probability (the replay node's batches
    and the learner's normalizer statistics must agree on it)."""
    if replay_strategy not in REPLAY_STRATEGIES:
        raise ValueError(f"replay_strategy must be one of {REPLAY_STRATEGIES}, "
                         f"not {replay_strategy!r}")
    return future_probability(replay_k) if replay_strategy == "future" else 0.0


@dataclass(frozen=True)
class HerSettings:
    """The HER settings the replay node (which relabels the batches) and the learner (whose
    normalizers see relabelled goals too) must share. Each SampleBatch request carries the
    learner's, and a replay node whose own differ refuses it, naming the fields, however
    either was started (docs/contract.md)."""

    replay_strategy: str
    replay_k: int

    def __post_init__(self) -> None:
        relabel_probability(self.replay_strategy, self.replay_k)  # raises with the reason

    @classmethod
    def of(cls, config) -> "HerSettings":
        """The settings of a config that has replay_strategy and replay_k fields."""
        return cls(config.replay_strategy, int(config.replay_k))

    @property
    def relabel_probability(self) -> float:
        return relabel_probability(self.replay_strategy, self.replay_k)

    def differences(self, other_strategy: str, other_k: int, here: str = "here",
                    there: str = "there") -> str:
        """'' when a peer's settings (as they came off the wire, unchecked) equal these;
        else each differing field with both values, e.g. 'replay_k: 4 here, 8 there'."""
        other = {"replay_strategy": other_strategy, "replay_k": other_k}
        return "; ".join(f"{f.name}: {getattr(self, f.name)!r} {here}, {other[f.name]!r} {there}"
                         for f in fields(self) if getattr(self, f.name) != other[f.name])


def sample_transitions(o: np.ndarray, ag: np.ndarray, g: np.ndarray, u: np.ndarray,
                       slots: np.ndarray, t: np.ndarray, future_p: float,
                       reward_fn: RewardFn, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Gather transitions (slot, t) and relabel a future_p fraction of their goals.

    o, ag: (episodes, T+1, dim); g: (episodes, T, goal); u: (episodes, T, act).
    A relabelled goal is the achieved goal at a step drawn uniformly from t+1..T of the same
    trajectory. Rewards are recomputed for every transition as r(ag_{t+1}, g).
    Returns o, g, u, o2, r, ag, ag2 and the relabelled mask `her`.
    """
    T = u.shape[1]
    slots = np.asarray(slots)
    t = np.asarray(t)
    goals = g[slots, t].copy()
    her = rng.random(slots.shape[0]) < future_p
    if her.any():
        offset = (rng.random(slots.shape[0]) * (T - t)).astype(np.int64)
        future_t = t + 1 + offset
        goals[her] = ag[slots[her], future_t[her]]
    ag2 = ag[slots, t + 1]
    return {
        "o": o[slots, t],
        "g": goals,
        "u": u[slots, t],
        "o2": o[slots, t + 1],
        "r": reward_fn(ag2, goals).astype(np.float32),
        "ag": ag[slots, t],
        "ag2": ag2,
        "her": her,
    }


MAX_N_STEP = 16
"""Longest multi-step return a batch carries steps for (MHER's useful range is 2-5)."""


def check_n_step(n_step: int, horizon: int) -> None:
    """ValueError unless 1 <= n_step <= min(MAX_N_STEP, horizon)."""
    if not 1 <= n_step <= min(MAX_N_STEP, horizon):
        raise ValueError(f"n_step must be in 1..{min(MAX_N_STEP, horizon)} (the horizon "
                         f"{horizon}, at most {MAX_N_STEP}), not {n_step}")


def later_steps(o: np.ndarray, ag: np.ndarray, slots: np.ndarray, t: np.ndarray,
                goals: np.ndarray, n_step: int,
                reward_fn: RewardFn) -> tuple[np.ndarray, np.ndarray]:
    """Steps t+1 .. t+n_step-1 of each transition, for multi-step relabelled returns
    (MHER, arXiv 2102.12962): the observation after each step, o_{t+k+1}, and its reward
    under the transition's (relabelled) goal, r(ag_{t+k+1}, g); shapes (B, n_step-1, obs)
    and (B, n_step-1). A step past the episode's end repeats the last one (o_T, r(ag_T, g)):
    LaterSteps.valid masks it out."""
    T = o.shape[1] - 1
    k = n_step - 1
    after = np.minimum(t[:, None] + np.arange(1, n_step)[None, :], T - 1) + 1
    rows = slots[:, None]
    later_r = reward_fn(ag[rows, after].reshape(len(slots) * k, -1),
                        np.repeat(goals, k, axis=0)).reshape(len(slots), k)
    return o[rows, after], later_r.astype(np.float32)


@dataclass(frozen=True)
class LaterSteps:
    """What a multi-step target needs beyond one transition: the observations after steps
    t+1 .. t+n-1 (B, n-1, obs), their rewards (B, n-1) and whether each step lies inside
    the episode (B, n-1)."""

    o: np.ndarray
    r: np.ndarray
    valid: np.ndarray

    @classmethod
    def of(cls, later_o: np.ndarray, later_r: np.ndarray, t: np.ndarray,
           horizon: int) -> "LaterSteps":
        k = later_r.shape[1]
        valid = (np.asarray(t)[:, None] + np.arange(1, k + 1)[None, :]) <= horizon - 1
        return cls(later_o, later_r, valid)


def sample_uniform(size: int, horizon: int, batch_size: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Slots uniform over the filled buffer and time steps uniform over 0..T-1."""
    return rng.integers(0, size, batch_size), rng.integers(0, horizon, batch_size)


def normalizer_blocks(o: np.ndarray, ag: np.ndarray, g: np.ndarray, u: np.ndarray,
                      future_p: float, reward_fn: RewardFn,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """What the learner's normalizers take from new episodes (as baselines): T
    HER-relabelled transitions of each, as (observations, goals) of shape (episodes, T, dim),
    one block per episode so that the normalizers can trim the most extreme episodes."""
    n, T = u.shape[0], u.shape[1]
    slots = np.repeat(np.arange(n), T)
    tr = sample_transitions(o, ag, g, u, slots, rng.integers(0, T, n * T), future_p,
                            reward_fn, rng)
    return tr["o"].reshape(n, T, -1), tr["g"].reshape(n, T, -1)
