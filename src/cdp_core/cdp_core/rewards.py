"""Vectorised sparse success rules of goal tasks, for HER relabelling (numpy only).

A task's rule is data (it travels in the task's TaskSpec), so that the replay node and the
learner relabel rewards without gymnasium or MuJoCo. Two kinds:

- "distance": success when ||ag - g|| <= distance_threshold (Fetch, HandReach, the mazes,
  any goal task whose goal is a point);
- "hand": the Shadow-Hand manipulation rule: the position part (ag[:3]) closer than
  distance_threshold and/or the rotation part (quaternion ag[3:7], w first) closer than
  rotation_threshold radians, the z rotation ignored where the task says so.

gymnasium-robotics' own `compute_reward` is vectorised but wrong on batches for the Pen tasks:
with `ignore_z_target_rotation` it does `euler_a[2] = euler_b[2]`, which on a batch overwrites
row 2 instead of the z column. `GoalReward` evaluates the same success test correctly on any
batch shape (tests/unit/test_rewards.py compares it with the env's per-goal reward).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SUCCESS_KINDS = ("distance", "hand")
_GIMBAL_EPS = 4 * np.finfo(np.float64).eps


def _quat_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (w, x, y, z) on the last axis."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _euler_xyz(q: np.ndarray) -> np.ndarray:
    """Angles (x, y, z) with R(q) = Rx(x) Ry(y) Rz(z), gymnasium-robotics' convention (its
    rotations.quat2euler); at the gimbal lock (|y| = pi/2) x is 0 and z takes the turn."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    s = 2.0 / np.sum(q * q, axis=-1)
    r00, r01, r02 = 1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)
    r10, r11, r12 = s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)
    r22 = 1.0 - s * (x * x + y * y)
    cos_y = np.sqrt(r22 * r22 + r12 * r12)
    regular = cos_y > _GIMBAL_EPS
    ex = np.where(regular, np.arctan2(-r12, r22), 0.0)
    ey = np.arctan2(r02, cos_y)
    ez = np.where(regular, np.arctan2(-r01, r00), np.arctan2(r10, r11))
    return np.stack([ex, ey, ez], axis=-1)


def _quat_of_euler_xyz(e: np.ndarray) -> np.ndarray:
    """The inverse of _euler_xyz: q(x) q(y) q(z) of the three axis rotations, w first."""
    half = 0.5 * np.asarray(e, dtype=np.float64)
    c, s = np.cos(half), np.sin(half)
    zero = np.zeros_like(c[..., 0])
    qx = np.stack([c[..., 0], s[..., 0], zero, zero], axis=-1)
    qy = np.stack([c[..., 1], zero, s[..., 1], zero], axis=-1)
    qz = np.stack([c[..., 2], zero, zero, s[..., 2]], axis=-1)
    return _quat_product(_quat_product(qx, qy), qz)


@dataclass(frozen=True)
class GoalReward:
    """r(ag, g) = 0 where the goal is achieved, else -1 (float32): the task's success rule."""

    kind: str  # one of SUCCESS_KINDS
    distance_threshold: float
    rotation_threshold: float = 0.0
    use_position: bool = True
    use_rotation: bool = False
    ignore_z_rotation: bool = False

    def __post_init__(self) -> None:
        if self.kind not in SUCCESS_KINDS:
            raise ValueError(f"unknown success rule {self.kind!r}: one of {SUCCESS_KINDS}")
        if not (np.isfinite(self.distance_threshold) and self.distance_threshold > 0):
            if self.kind == "distance" or self.use_position:
                raise ValueError(f"distance_threshold must be > 0, not {self.distance_threshold}")
        if self.kind == "hand":
            if self.use_rotation and not self.rotation_threshold > 0:
                raise ValueError(f"rotation_threshold must be > 0, not {self.rotation_threshold}")
            if not (self.use_position or self.use_rotation):
                raise ValueError("a hand rule must use the position, the rotation or both")

    def check_goal_dim(self, goal_dim: int) -> None:
        """Raise ValueError if goals of this length cannot be judged by this rule."""
        if self.kind == "hand" and goal_dim != 7:
            raise ValueError(f"the hand rule needs 7-D goals (position + quaternion), not {goal_dim}")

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
        if self.kind == "distance":
            return np.linalg.norm(achieved_goal - desired_goal, axis=-1) <= self.distance_threshold
        ok = np.ones(achieved_goal.shape[:-1], dtype=bool)
        if self.use_position:
            d_pos = np.linalg.norm(achieved_goal[..., :3] - desired_goal[..., :3], axis=-1)
            ok &= d_pos < self.distance_threshold
        if self.use_rotation:
            quat_a, quat_b = achieved_goal[..., 3:], desired_goal[..., 3:]
            if self.ignore_z_rotation:
                euler_a, euler_b = _euler_xyz(quat_a), _euler_xyz(quat_b)
                euler_a[..., 2] = euler_b[..., 2]  # the z column, on any batch shape
                quat_a = _quat_of_euler_xyz(euler_a)
            conjugate_b = quat_b * np.array([1.0, -1.0, -1.0, -1.0])
            quat_diff = _quat_product(quat_a, conjugate_b)
            d_rot = 2.0 * np.arccos(np.clip(quat_diff[..., 0], -1.0, 1.0))
            ok &= d_rot < self.rotation_threshold
        return ok

    def __call__(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return self.success(achieved_goal, desired_goal).astype(np.float32) - 1.0
