"""Shapes and plausible value ranges of one task's episodes, shared by every part of the stack."""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class EpisodeSpec:
    """Dimensions of an episode of horizon T.

    observations (T+1, obs_dim), achieved_goals (T+1, goal_dim), desired_goals (T, goal_dim),
    actions (T, action_dim), is_success (T,).

    The bounds are what an episode may hold (cdp_core.envs.spec_of sets them per task):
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
