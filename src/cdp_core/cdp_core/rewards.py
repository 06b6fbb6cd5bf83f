"""Vectorised sparse rewards of the Fetch and Shadow-Hand manipulation tasks, for HER relabelling.

gymnasium-robotics' own `compute_reward` is vectorised but wrong on batches for the Pen tasks:
with `ignore_z_target_rotation` it does `euler_a[2] = euler_b[2]`, which on a batch overwrites
row 2 instead of the z column. `GoalReward` reads the task's thresholds from the environment
and evaluates the same success test correctly on any batch shape.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import quiet_robotics  # noqa: F401  (before gymnasium_robotics)
from gymnasium_robotics.utils import rotations


@dataclass(frozen=True)
class GoalReward:
    """r(ag, g) = 0 where the goal is achieved, else -1 (float32)."""

    kind: str  # "fetch" (position distance) or "hand" (position and/or orientation)
    distance_threshold: float
    rotation_threshold: float = 0.0
    use_position: bool = True
    use_rotation: bool = False
    ignore_z_rotation: bool = False

    @classmethod
    def from_env(cls, env) -> "GoalReward":
        """Read the success thresholds of a gymnasium-robotics goal env (wrapped or not)."""
        base = env.unwrapped
        if getattr(base, "reward_type", "sparse") != "sparse":
            raise ValueError("only sparse-reward tasks are supported")
        if hasattr(base, "rotation_threshold"):
            return cls(
                kind="hand",
                distance_threshold=float(base.distance_threshold),
                rotation_threshold=float(base.rotation_threshold),
                use_position=base.target_position != "ignore",
                use_rotation=base.target_rotation != "ignore",
                ignore_z_rotation=bool(base.ignore_z_target_rotation),
            )
        return cls(kind="fetch", distance_threshold=float(base.distance_threshold))

    def success(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """Boolean success for goals shaped (..., goal_dim)."""
        achieved_goal = np.asarray(achieved_goal, dtype=np.float64)
        desired_goal = np.asarray(desired_goal, dtype=np.float64)
        if achieved_goal.shape != desired_goal.shape:
            raise ValueError(f"goal shapes differ: {achieved_goal.shape} vs {desired_goal.shape}")
        # The rotation helpers handle (n, dim) arrays only: work on a flat batch.
        lead = achieved_goal.shape[:-1]
        achieved_goal = achieved_goal.reshape(-1, achieved_goal.shape[-1])
        desired_goal = desired_goal.reshape(-1, desired_goal.shape[-1])
        return self._success_2d(achieved_goal, desired_goal).reshape(lead)

    def _success_2d(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        if self.kind == "fetch":
            return np.linalg.norm(achieved_goal - desired_goal, axis=-1) <= self.distance_threshold
        ok = np.ones(achieved_goal.shape[:-1], dtype=bool)
        if self.use_position:
            d_pos = np.linalg.norm(achieved_goal[..., :3] - desired_goal[..., :3], axis=-1)
            ok &= d_pos < self.distance_threshold
        if self.use_rotation:
            quat_a, quat_b = achieved_goal[..., 3:], desired_goal[..., 3:]
            if self.ignore_z_rotation:
                euler_a = rotations.quat2euler(quat_a)
                euler_b = rotations.quat2euler(quat_b)
                euler_a[..., 2] = euler_b[..., 2]  # the z column, on any batch shape
                quat_a = rotations.euler2quat(euler_a)
            quat_diff = rotations.quat_mul(quat_a, rotations.quat_conjugate(quat_b))
            d_rot = 2.0 * np.arccos(np.clip(quat_diff[..., 0], -1.0, 1.0))
            ok &= d_rot < self.rotation_threshold
        return ok

    def __call__(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return self.success(achieved_goal, desired_goal).astype(np.float32) - 1.0
