"""An episode as numpy arrays, and the validation every incoming episode goes through."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .spec import EpisodeSpec


class EpisodeRejected(ValueError):
    """An episode that does not fit the buffer's task; the message says why."""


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
    disagree with the buffer, array lengths that disagree with the dimensions, NaN or Inf.
    """
    if env_id != spec.env_id:
        raise EpisodeRejected(f"env id {env_id!r} differs from this buffer's {spec.env_id!r}")
    declared = (horizon, obs_dim, goal_dim, action_dim)
    expected = (spec.horizon, spec.obs_dim, spec.goal_dim, spec.action_dim)
    if declared != expected:
        raise EpisodeRejected(
            f"dimensions (T, obs, goal, action) = {declared} differ from the buffer's {expected}")
    T = spec.horizon
    shapes = {
        "observations": (T + 1, spec.obs_dim),
        "achieved_goals": (T + 1, spec.goal_dim),
        "desired_goals": (T, spec.goal_dim),
        "actions": (T, spec.action_dim),
    }
    flat = {"observations": observations, "achieved_goals": achieved_goals,
            "desired_goals": desired_goals, "actions": actions}
    arrays = {}
    for name, shape in shapes.items():
        values = np.asarray(flat[name], dtype=np.float32)
        if values.ndim != 1 and values.shape != shape:
            values = values.reshape(-1)
        if values.size != shape[0] * shape[1]:
            raise EpisodeRejected(
                f"{name} has {values.size} values, expected {shape[0]} x {shape[1]} = "
                f"{shape[0] * shape[1]}")
        values = values.reshape(shape)
        if not np.isfinite(values).all():
            raise EpisodeRejected(f"{name} contains NaN or Inf")
        arrays[name] = values
    success = np.asarray(is_success, dtype=bool).reshape(-1)
    if success.size != T:
        raise EpisodeRejected(f"is_success has {success.size} values, expected {T}")
    return EpisodeArrays(is_success=success, **arrays)
