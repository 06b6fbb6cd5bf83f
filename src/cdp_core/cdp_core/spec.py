"""Shapes of one task's episodes, shared by every part of the stack."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EpisodeSpec:
    """Dimensions of an episode of horizon T.

    observations (T+1, obs_dim), achieved_goals (T+1, goal_dim), desired_goals (T, goal_dim),
    actions (T, action_dim), is_success (T,).
    """

    env_id: str
    horizon: int
    obs_dim: int
    goal_dim: int
    action_dim: int

    @property
    def trajectory_feature_dim(self) -> int:
        """Length of a trajectory's achieved goals flattened over all T+1 steps (CDP's input)."""
        return (self.horizon + 1) * self.goal_dim
