"""An episode as numpy arrays, and the validation every incoming episode goes through."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .spec import EpisodeSpec


def exact(value: float) -> str:
    """A float32 value as its shortest exact form (100.1, not 100; 1e+30): what was sent."""
    return str(np.float32(value))


class EpisodeRejected(ValueError):
    """An episode that does not fit the buffer's task; the message says why, `kind` what
    sort of refusal it is (the heading it is counted under in the logs)."""

    def __init__(self, message: str, kind: str = "invalid episode"):
        super().__init__(message)
        self.kind = kind


@dataclass
class EpisodeArrays:
    """One trajectory: o (T+1, obs), ag (T+1, goal), g (T, goal), u (T, act), success (T,)."""

    observations: np.ndarray
    achieved_goals: np.ndarray
    desired_goals: np.ndarray
    actions: np.ndarray
    is_success: np.ndarray


def episode_from_flat(spec: EpisodeSpec, *, env_id: str, horizon: int, obs_dim: int,
                      goal_dim: int, action_dim: int, observations, achieved_goals,
                      desired_goals, actions, is_success) -> EpisodeArrays:
    """Check an episode's declared shapes and flat arrays against `spec`, reshape without copying.

    Raises EpisodeRejected naming the first problem found: wrong env id, dimensions that
    disagree with the buffer, array lengths that disagree with the dimensions, NaN or Inf,
    values outside the spec's bounds (actions outside the action space, observations or
    goals of implausible magnitude).
    """
    if env_id != spec.env_id:
        raise EpisodeRejected(f"env id {env_id!r} differs from this buffer's {spec.env_id!r}",
                              "another task")
    declared = (horizon, obs_dim, goal_dim, action_dim)
    expected = (spec.horizon, spec.obs_dim, spec.goal_dim, spec.action_dim)
    if declared != expected:
        raise EpisodeRejected(
            f"dimensions (T, obs, goal, action) = {declared} differ from the buffer's {expected}",
            "other dimensions")
    T = spec.horizon
    shapes = {
        "observations": (T + 1, spec.obs_dim),
        "achieved_goals": (T + 1, spec.goal_dim),
        "desired_goals": (T, spec.goal_dim),
        "actions": (T, spec.action_dim),
    }
    flat = {"observations": observations, "achieved_goals": achieved_goals,
            "desired_goals": desired_goals, "actions": actions}
    # float32 rounding of a bound of 1.0 must not refuse an action of exactly 1.0.
    bounds = {"observations": spec.max_abs_observation, "achieved_goals": spec.max_abs_goal,
              "desired_goals": spec.max_abs_goal, "actions": spec.max_abs_action * (1 + 1e-6)}
    arrays = {}
    for name, shape in shapes.items():
        values = np.asarray(flat[name], dtype=np.float32)
        if values.ndim != 1 and values.shape != shape:
            values = values.reshape(-1)
        if values.size != shape[0] * shape[1]:
            raise EpisodeRejected(
                f"{name} has {values.size} values, expected {shape[0]} x {shape[1]} = "
                f"{shape[0] * shape[1]}", f"{name} of the wrong size")
        values = values.reshape(shape)
        if not np.isfinite(values).all():
            raise EpisodeRejected(f"{name} contains NaN or Inf", f"{name} not finite")
        largest = float(np.abs(values).max())
        if largest > bounds[name]:
            raise EpisodeRejected(f"{name} holds {exact(largest)}, outside this task's bound "
                                  f"|x| <= {exact(bounds[name])}", f"{name} out of bounds")
        arrays[name] = values
    success = np.asarray(is_success, dtype=bool).reshape(-1)
    if success.size != T:
        raise EpisodeRejected(f"is_success has {success.size} values, expected {T}",
                              "is_success of the wrong size")
    return EpisodeArrays(is_success=success, **arrays)


class SeenSequences:
    """The sequence numbers accepted from one incarnation of one source: a contiguous prefix
    (every number below `prefix`) plus the few above it that arrived early. Episodes
    normally arrive in order, so this stays O(1); after a permanent gap the set is cut at
    `max_pending`, and the numbers it skips count as seen (a very late arrival is then
    refused as a duplicate rather than kept in memory forever)."""

    def __init__(self, max_pending: int = 10_000):
        self.prefix = 0
        self.above: set[int] = set()
        self.max_pending = max_pending

    def __contains__(self, sequence: int) -> bool:
        return sequence < self.prefix or sequence in self.above

    def add(self, sequence: int) -> None:
        if sequence in self:
            return
        if sequence == self.prefix:
            self.prefix += 1
            while self.prefix in self.above:
                self.above.remove(self.prefix)
                self.prefix += 1
        else:
            self.above.add(sequence)
            if len(self.above) > self.max_pending:
                lowest = min(self.above)
                self.above.remove(lowest)
                self.prefix = lowest
                self.add(lowest)  # folds in the run above it

    @property
    def newest(self) -> int:
        return max(self.above) if self.above else self.prefix - 1

    def state(self) -> list:
        return [self.prefix, sorted(self.above)]

    def merge(self, prefix: int, above: set[int]) -> None:
        """Also count as seen every number below `prefix` and those in `above`."""
        self.prefix = max(self.prefix, prefix)
        self.above = {x for x in self.above | above if x >= self.prefix}
        while self.prefix in self.above:
            self.above.remove(self.prefix)
            self.prefix += 1


class EpisodeAdmission:
    """Which episodes a node takes in: valid for its task (episode_from_flat) and not seen
    before. An episode is identified by (source, incarnation, sequence); the incarnation is
    the env node process's start time, so a restarted node counting from 0 again is told
    apart from a resend. The replay node and the learner admit by the same rules, so the
    learner's normalizers never see an episode the replay node would refuse."""

    def __init__(self, spec: EpisodeSpec, senders: frozenset[str] | None = None,
                 health=None):
        self.spec = spec
        self.senders = senders  # the run's env nodes; None: any source
        self.seen: dict[tuple[str, int], SeenSequences] = {}
        self.health = health  # cdp_core.source_health.SourceHealth, or None: no screening

    def admit(self, source: str, incarnation: int, sequence: int, *, any_source: bool = False,
              **fields) -> tuple[EpisodeArrays, str]:
        """The validated episode and a note for the log ('' when unremarkable: a new
        incarnation, a gap before this sequence); EpisodeRejected for an invalid episode
        or a duplicate, or one from a source not of the run, which changes nothing, and
        for an episode the source-health screening holds apart (kind 'outlier' or 'held
        apart': counted as seen, so that a copy is a duplicate).
        any_source: the episode comes from the user's own input (a preloaded bag), not
        from the domain, so its source need not be one of the run's env nodes."""
        self.precheck(source, incarnation, sequence, any_source)
        episode = episode_from_flat(self.spec, **fields)
        key = (source, int(incarnation))
        seen = self.seen.get(key)
        note = ""
        if seen is None:
            known = [inc for src, inc in self.seen if src == source]
            if known:
                note = f"new incarnation {incarnation} of {source!r} (a restarted node)"
            seen = self.seen[key] = SeenSequences()
        if not note and sequence > seen.newest + 1:
            note = (f"episodes {seen.newest + 1}..{sequence - 1} of {source!r} have not "
                    "arrived (lost, or late)")
        seen.add(int(sequence))
        if self.health is not None and not any_source:  # the user's own bags: trusted
            why = self.health.judge(source, episode)
            if why:
                raise EpisodeRejected(why, self.health.kind)
        return episode, note

    def precheck(self, source: str, incarnation: int, sequence: int,
                 any_source: bool = False) -> None:
        """EpisodeRejected for an episode refused by its key alone (a source not of the run,
        or one already admitted): a flood of recorded episodes or invented senders is
        refused before its signature is checked or its arrays are read. any_source: as in
        admit."""
        if not any_source and self.senders is not None and source not in self.senders:
            raise EpisodeRejected(f"source {source!r} is not one of this run's env nodes "
                                  f"({', '.join(sorted(self.senders))})",
                                  "not a sender of this run")
        if self.holds(source, incarnation, sequence):
            raise EpisodeRejected(f"duplicate: episode {sequence} of {source!r} "
                                  f"(incarnation {incarnation}) was already accepted",
                                  "duplicate")

    def holds(self, source: str, incarnation: int, sequence: int) -> bool:
        """Whether this episode was accepted before (or recovered after a restart)."""
        seen = self.seen.get((source, int(incarnation)))
        return seen is not None and int(sequence) in seen

    def mark(self, source: str, incarnation: int, sequence: int) -> None:
        """Count an episode as accepted (one a restarted replay node recovered)."""
        self.seen.setdefault((source, int(incarnation)), SeenSequences()).add(int(sequence))

    def state(self) -> list:
        """JSON-able record of every accepted (source, incarnation, sequence)."""
        return [[source, incarnation, *seen.state()]
                for (source, incarnation), seen in list(self.seen.items())]

    def restore(self, state: list) -> None:
        """Take up a `state()` (merged into what is already seen)."""
        for source, incarnation, prefix, above in state:
            seen = self.seen.setdefault((str(source), int(incarnation)), SeenSequences())
            seen.merge(int(prefix), {int(x) for x in above})
