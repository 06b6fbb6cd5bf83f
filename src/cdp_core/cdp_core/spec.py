"""A task's episode shapes, plausible value ranges and success rule, shared by every part of
the stack (numpy only: no gymnasium or MuJoCo)."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

from .rewards import GoalReward


@dataclass(frozen=True)
class EpisodeSpec:
    """Dimensions of an episode of horizon T.

    observations (T+1, obs_dim), achieved_goals (T+1, goal_dim), desired_goals (T, goal_dim),
    actions (T, action_dim), is_success (T,).

    The bounds are what an episode may hold (cdp_core.envs.task_of sets them per task):
    actions within the action space, observations and goals within a plausible magnitude,
    so that finite but absurd values (1e30) are refused before they reach a buffer or a
    normalizer. Infinite bounds check nothing but finiteness.
    """

    env_id: str
    horizon: int
    obs_dim: int
    goal_dim: int
    action_dim: int
    max_abs_action: float = math.inf
    max_abs_observation: float = math.inf
    max_abs_goal: float = math.inf


@dataclass(frozen=True)
class TaskSpec:
    """A task as the replay node and the learner know it: its episodes' shapes and bounds and
    the success rule HER's relabelled rewards follow. Env nodes (and any robot driver) announce
    it (cdp_msgs/TaskSpec), so that neither needs the simulator to serve the task."""

    episode: EpisodeSpec
    success: GoalReward

    def __post_init__(self) -> None:
        e = self.episode
        for name in ("horizon", "obs_dim", "goal_dim", "action_dim"):
            if getattr(e, name) < 1:
                raise ValueError(f"{name} must be >= 1, not {getattr(e, name)}")
        if not e.max_abs_action > 0 or not math.isfinite(e.max_abs_action):
            raise ValueError(f"max_abs_action must be finite and > 0, not {e.max_abs_action}")
        for name in ("max_abs_observation", "max_abs_goal"):
            if not getattr(e, name) > 0:  # inf: no bound; NaN fails here too
                raise ValueError(f"{name} must be > 0 (inf: no bound), not {getattr(e, name)}")
        self.success.check_goal_dim(e.goal_dim)

    @property
    def task_id(self) -> str:
        return self.episode.env_id

    @property
    def bounded(self) -> bool:
        """Whether observations and goals have plausible-value bounds (else only finiteness
        is checked, and a run warns)."""
        return math.isfinite(self.episode.max_abs_observation) and math.isfinite(
            self.episode.max_abs_goal)

    def as_dict(self) -> dict:
        """{'episode': {...}, 'success': {...}} (JSON-able; unbounded values are inf)."""
        return {"episode": {f.name: getattr(self.episode, f.name) for f in fields(self.episode)},
                "success": {f.name: getattr(self.success, f.name) for f in fields(self.success)}}

    @classmethod
    def from_dict(cls, d: dict) -> "TaskSpec":
        """The inverse of as_dict; ValueError (TypeError for unknown fields) otherwise."""
        return cls(EpisodeSpec(**d["episode"]), GoalReward(**d["success"]))

    def differences(self, other: "TaskSpec") -> list[str]:
        """'field: ours vs theirs' for every field that differs (empty: the same task)."""
        ours, theirs = _flat(self), _flat(other)
        return [f"{k}: {ours[k]!r} vs {theirs[k]!r}" for k in ours if ours[k] != theirs[k]]


def _flat(task: TaskSpec) -> dict:
    return {**{f"episode.{f.name}": getattr(task.episode, f.name) for f in fields(task.episode)},
            **{f"success.{f.name}": getattr(task.success, f.name) for f in fields(task.success)}}
