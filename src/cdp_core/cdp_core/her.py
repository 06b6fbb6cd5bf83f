"""Hindsight Experience Replay: transitions with goals relabelled by HER's strategies
(future, final, episode), by goals drawn from the whole buffer (desired: "actual";
achieved), or by a stated mix of them."""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable

import numpy as np

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

REPLAY_STRATEGIES = ("future", "final", "episode", "none")
"""The named strategies: replay_k relabelled transitions per original, each relabelled
transition drawn by the strategy (none: nothing relabelled)."""

GOAL_SOURCES = ("real", "future", "final", "episode", "actual", "achieved")
"""Where a transition's goal comes from: real (its own desired goal, kept); from its own
episode: future (the achieved goal at a step drawn uniformly from t+1..T), final (ag_T),
episode (the achieved goal at a step drawn uniformly from 1..T); from any stored episode,
uniformly over the buffer: actual (a desired goal, mrl's "actual") and achieved (an achieved
goal at any step 0..T). A mix of them is written as replay_strategy
'future=0.4,actual=0.4,real=0.2' (real may be left out: it is what the others leave),
optionally with ',warmup=N': until the buffer has stored N env steps, every relabelled share
is future's."""

BUFFER_SOURCES = ("actual", "achieved")
"""The goal sources that draw from other episodes than the transition's."""

SHARE_TOLERANCE = 1e-9
"""Stated shares must sum to 1 within this."""


def future_probability(replay_k: int) -> float:
    """Fraction of relabelled transitions: replay_k relabelled per original (0 = no HER)."""
    if replay_k < 0:
        raise ValueError("replay_k must be >= 0")
    return 1.0 - 1.0 / (1.0 + replay_k)


@dataclass(frozen=True)
class Relabelling:
    """How a batch's goals are chosen: the share of each goal source (GOAL_SOURCES' order,
    real included, summing to 1), whether the shares are exact counts in each batch (a
    stated mix) or each transition's own draw (a named strategy with replay_k, HER's way),
    and the future-only warm-up in env steps stored."""

    shares: tuple[float, ...]
    exact: bool = False
    warmup_steps: int = 0

    @property
    def relabel_share(self) -> float:
        """The relabelled share: for a named strategy exactly future_probability(replay_k)."""
        return float(sum(self.shares[1:]))

    def share(self, source: str) -> float:
        return self.shares[GOAL_SOURCES.index(source)]

    @property
    def named(self) -> str | None:
        """The one strategy of a replay_k setting (future, final, episode), else None."""
        if self.exact:
            return None
        used = [s for s, p in zip(GOAL_SOURCES[1:], self.shares[1:]) if p > 0]
        return used[0] if len(used) == 1 else None

    @property
    def is_default_path(self) -> bool:
        """HER's future strategy with replay_k (or none): the draws baselines' sampler makes."""
        return not self.exact and (self.named in (None, "future"))

    def at(self, env_steps: int) -> "Relabelling":
        """The relabelling in force once `env_steps` env steps are stored: during the
        warm-up, every relabelled share goes to future (exact counts as the mix's)."""
        if env_steps >= self.warmup_steps:
            return self
        shares = [0.0] * len(GOAL_SOURCES)
        shares[0], shares[1] = self.shares[0], self.relabel_share
        return Relabelling(tuple(shares), self.exact, 0)

    @property
    def canonical(self) -> str:
        """The replay_strategy string of a stated mix, one spelling for one mix."""
        parts = [f"{s}={p!r}" for s, p in zip(GOAL_SOURCES[1:], self.shares[1:]) if p > 0]
        if not parts:  # the real share is what the others leave: named only when alone
            parts.append("real=1.0")
        if self.warmup_steps:
            parts.append(f"warmup={self.warmup_steps}")
        return ",".join(parts)


def parse_relabelling(replay_strategy: str, replay_k: int) -> Relabelling:
    """The Relabelling a run's replay_strategy and replay_k state; ValueError with the reason.
    A named strategy relabels a replay_k / (replay_k + 1) share; a stated mix
    ('future=0.4,actual=0.4,real=0.2[,warmup=N]') states its shares, and replay_k is unused."""
    p_relabel = future_probability(replay_k)
    if replay_strategy in REPLAY_STRATEGIES:
        shares = [0.0] * len(GOAL_SOURCES)
        if replay_strategy == "none":
            shares[0] = 1.0
        else:
            shares[0], shares[GOAL_SOURCES.index(replay_strategy)] = 1.0 - p_relabel, p_relabel
        return Relabelling(tuple(shares))
    if "=" not in replay_strategy:
        raise ValueError(f"replay_strategy must be one of {REPLAY_STRATEGIES}, or a mix of "
                         f"{', '.join(GOAL_SOURCES)} such as 'future=0.4,actual=0.4,real=0.2', "
                         f"not {replay_strategy!r}")
    stated: dict[str, float] = {}
    warmup = 0
    for item in replay_strategy.split(","):
        name, eq, value = (part.strip() for part in item.partition("="))
        if not eq or name in stated or (name == "warmup" and warmup):
            raise ValueError(f"replay_strategy {replay_strategy!r}: write each source once "
                             "as name=share, comma-separated")
        try:
            number = int(value) if name == "warmup" else float(value)
        except ValueError:
            raise ValueError(f"replay_strategy {replay_strategy!r}: {name}={value!r} is not "
                             f"{'a whole number of env steps' if name == 'warmup' else 'a share'}"
                             ) from None
        if name == "warmup":
            if number < 0:
                raise ValueError(f"replay_strategy {replay_strategy!r}: warmup must be >= 0")
            warmup = number
            continue
        if name not in GOAL_SOURCES:
            raise ValueError(f"replay_strategy {replay_strategy!r}: {name!r} is not a goal "
                             f"source ({', '.join(GOAL_SOURCES)}) or warmup")
        if not 0.0 <= number <= 1.0:
            raise ValueError(f"replay_strategy {replay_strategy!r}: share {name}={number} is "
                             "not in [0, 1]")
        stated[name] = number
    others = sum(p for s, p in stated.items() if s != "real")
    total = others + stated.get("real", max(0.0, 1.0 - others))
    if abs(total - 1.0) > SHARE_TOLERANCE:
        raise ValueError(f"replay_strategy {replay_strategy!r}: the shares sum to "
                         f"{total:g}, not 1")
    # real is always what the others leave, so that 'future=0.8' and 'future=0.8,real=0.2'
    # are one mix (and one spelling on the wire).
    shares = [max(0.0, 1.0 - others)] + [stated.get(s, 0.0) for s in GOAL_SOURCES[1:]]
    return Relabelling(tuple(shares), exact=True, warmup_steps=warmup)


def relabel_probability(replay_strategy: str, replay_k: int) -> float:
    """The share of sampled transitions whose goal is relabelled, for a run's HER settings:
    the one place they are checked and turned into a probability (the replay node's batches
    and the learner's normalizer statistics must agree on it)."""
    return parse_relabelling(replay_strategy, replay_k).relabel_share


def canonical_strategy(replay_strategy: str, replay_k: int) -> str:
    """One spelling of a replay_strategy (a named one as is, a mix in GOAL_SOURCES' order,
    its real share left implied), so that two nodes given one mix in different words agree;
    a strategy that does not parse is returned unchanged."""
    if replay_strategy in REPLAY_STRATEGIES:
        return replay_strategy
    try:
        return parse_relabelling(replay_strategy, max(0, int(replay_k))).canonical
    except ValueError:
        return replay_strategy


@dataclass(frozen=True)
class HerSettings:
    """The HER settings the replay node (which relabels the batches) and the learner (whose
    normalizers see relabelled goals too) must share. Each SampleBatch request carries the
    learner's, and a replay node whose own differ refuses it, naming the fields, however
    either was started (docs/contract.md)."""

    replay_strategy: str
    replay_k: int

    def __post_init__(self) -> None:
        parse_relabelling(self.replay_strategy, self.replay_k)  # raises with the reason
        object.__setattr__(self, "replay_strategy",
                           canonical_strategy(self.replay_strategy, self.replay_k))

    @classmethod
    def of(cls, config) -> "HerSettings":
        """The settings of a config that has replay_strategy and replay_k fields."""
        return cls(config.replay_strategy, int(config.replay_k))

    @property
    def relabelling(self) -> Relabelling:
        return parse_relabelling(self.replay_strategy, self.replay_k)

    @property
    def relabel_probability(self) -> float:
        return self.relabelling.relabel_share

    def differences(self, other_strategy: str, other_k: int, here: str = "here",
                    there: str = "there") -> str:
        """'' when a peer's settings (as they came off the wire, unchecked) equal these;
        else each differing field with both values, e.g. 'replay_k: 4 here, 8 there'."""
        other = {"replay_strategy": canonical_strategy(other_strategy, other_k),
                 "replay_k": other_k}
        return "; ".join(f"{f.name}: {getattr(self, f.name)!r} {here}, {other[f.name]!r} {there}"
                         for f in fields(self) if getattr(self, f.name) != other[f.name])


def sample_transitions(o: np.ndarray, ag: np.ndarray, g: np.ndarray, u: np.ndarray,
                       slots: np.ndarray, t: np.ndarray, relabel: "float | Relabelling",
                       reward_fn: RewardFn, rng: np.random.Generator,
                       filled: int | None = None) -> dict[str, np.ndarray]:
    """Gather transitions (slot, t) and relabel their goals.

    o, ag: (episodes, T+1, dim); g: (episodes, T, goal); u: (episodes, T, act).
    relabel: a probability (HER's future strategy: each transition's goal, with that
    probability, becomes the achieved goal at a step drawn uniformly from t+1..T of the same
    trajectory), or a Relabelling (GOAL_SOURCES; its `at` warm-up already applied). Goals
    from the buffer (actual, achieved) come from slots 0..filled-1 (None: every episode
    given), uniformly. Rewards are recomputed for every transition as r(ag_{t+1}, g).
    Returns o, g, u, o2, r, ag, ag2, the relabelled mask `her`, each goal's `source` (index
    into GOAL_SOURCES) and `goal_slot` (the episode it was taken from).
    """
    slots = np.asarray(slots)
    t = np.asarray(t)
    if isinstance(relabel, Relabelling):
        if relabel.is_default_path:
            goals, her, source, goal_slot = _future_goals(ag, g, slots, t,
                                                          relabel.relabel_share, rng)
        else:
            goals, source, goal_slot = _relabelled_goals(ag, g, slots, t, relabel, rng, filled)
            her = source != 0
    else:
        goals, her, source, goal_slot = _future_goals(ag, g, slots, t, relabel, rng)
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
        "source": source,
        "goal_slot": goal_slot,
    }


def _future_goals(ag, g, slots, t, future_p, rng):
    """HER's future strategy, each transition its own draw: the draws (and their order) of
    baselines' sampler, which the default run's seeded decisions are pinned to."""
    T = g.shape[1]
    goals = g[slots, t].copy()
    her = rng.random(slots.shape[0]) < future_p
    if her.any():
        offset = (rng.random(slots.shape[0]) * (T - t)).astype(np.int64)
        future_t = t + 1 + offset
        goals[her] = ag[slots[her], future_t[her]]
    return goals, her, her.astype(np.int8), slots.copy()


def share_counts(shares, batch_size: int) -> np.ndarray:
    """Transitions of each source in a batch of batch_size: the shares' exact counts, the
    remainders given by largest fraction (ties to the earlier source)."""
    ideal = np.asarray(shares, np.float64) * batch_size
    counts = np.floor(ideal + 1e-9).astype(np.int64)
    left = batch_size - int(counts.sum())
    if left > 0:
        order = np.argsort(-(ideal - counts), kind="stable")
        counts[order[:left]] += 1
    return counts


def _relabelled_goals(ag, g, slots, t, relabel: Relabelling, rng, filled):
    """Goals by source: a named strategy's per-transition draw (final, episode), or a mix's
    exact counts assigned to random positions of the batch."""
    B, T = slots.shape[0], g.shape[1]
    filled = g.shape[0] if filled is None else int(filled)
    goals = g[slots, t].copy()
    goal_slot = slots.copy()
    if relabel.exact:
        source = np.empty(B, np.int8)
        position = rng.permutation(B)
        start = 0
        for code, count in enumerate(share_counts(relabel.shares, B)):
            source[position[start:start + count]] = code
            start += count
    else:  # final or episode with replay_k: each transition relabelled with the share
        her = rng.random(B) < relabel.relabel_share
        source = np.where(her, GOAL_SOURCES.index(relabel.named), 0).astype(np.int8)
    for code, name in enumerate(GOAL_SOURCES[1:], start=1):
        rows = np.flatnonzero(source == code)
        if not rows.size:
            continue
        own, at = slots[rows], t[rows]
        if name == "future":
            step = at + 1 + (rng.random(rows.size) * (T - at)).astype(np.int64)
            goals[rows] = ag[own, step]
        elif name == "final":
            goals[rows] = ag[own, T]
        elif name == "episode":
            goals[rows] = ag[own, rng.integers(1, T + 1, rows.size)]
        else:  # actual / achieved: any stored episode, uniformly
            other = rng.integers(0, filled, rows.size)
            goal_slot[rows] = other
            if name == "actual":
                goals[rows] = g[other, rng.integers(0, T, rows.size)]
            else:
                goals[rows] = ag[other, rng.integers(0, T + 1, rows.size)]
    return goals, source, goal_slot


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
                      relabel: "float | Relabelling", reward_fn: RewardFn,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """What the learner's normalizers take from new episodes (as baselines): T
    HER-relabelled transitions of each, as (observations, goals) of shape (episodes, T, dim),
    one block per episode so that the normalizers can trim the most extreme episodes.
    relabel as sample_transitions'; goals from the buffer (actual, achieved) are taken from
    these new episodes, the learner's sample of what the replay buffer holds."""
    n, T = u.shape[0], u.shape[1]
    slots = np.repeat(np.arange(n), T)
    tr = sample_transitions(o, ag, g, u, slots, rng.integers(0, T, n * T), relabel,
                            reward_fn, rng)
    return tr["o"].reshape(n, T, -1), tr["g"].reshape(n, T, -1)
