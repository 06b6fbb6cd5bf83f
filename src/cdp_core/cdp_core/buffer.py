"""Preallocated ring buffer of whole trajectories (the replay memory of DDPG+HER)."""
from __future__ import annotations

import numpy as np

from .episode import EpisodeArrays
from .spec import EpisodeSpec


class EpisodeBuffer:
    """Stores up to capacity_transitions // T episodes; when full, the oldest is overwritten.

    Arrays are indexed by slot: o (slots, T+1, obs), ag (slots, T+1, goal), g (slots, T, goal),
    u (slots, T, act), success (slots, T). Slots 0..size-1 hold data.
    """

    ARRAYS = ("o", "ag", "g", "u", "success")

    def __init__(self, spec: EpisodeSpec, capacity_transitions: int = 1_000_000):
        if capacity_transitions < spec.horizon:
            raise ValueError(
                f"capacity of {capacity_transitions} transitions holds no episode of T={spec.horizon}")
        self.spec = spec
        self.capacity = capacity_transitions // spec.horizon
        T = spec.horizon
        self.o = np.zeros((self.capacity, T + 1, spec.obs_dim), np.float32)
        self.ag = np.zeros((self.capacity, T + 1, spec.goal_dim), np.float32)
        self.g = np.zeros((self.capacity, T, spec.goal_dim), np.float32)
        self.u = np.zeros((self.capacity, T, spec.action_dim), np.float32)
        self.success = np.zeros((self.capacity, T), bool)
        self.size = 0
        self.stored_total = 0  # episodes ever stored; next slot is stored_total % capacity

    @property
    def next_slot(self) -> int:
        return self.stored_total % self.capacity

    @property
    def transitions(self) -> int:
        return self.size * self.spec.horizon

    def store(self, episode: EpisodeArrays) -> int:
        """Copy a validated episode into the next slot and return that slot."""
        slot = self.next_slot
        self.o[slot] = episode.observations
        self.ag[slot] = episode.achieved_goals
        self.g[slot] = episode.desired_goals
        self.u[slot] = episode.actions
        self.success[slot] = episode.is_success
        self.stored_total += 1
        self.size = min(self.size + 1, self.capacity)
        return slot

    def trajectory_features(self, slots: np.ndarray | None = None) -> np.ndarray:
        """Achieved goals flattened over all T+1 steps, one row per slot (CDP's density input)."""
        ag = self.ag[: self.size] if slots is None else self.ag[slots]
        return ag.reshape(ag.shape[0], ag.shape[1] * ag.shape[2])

    def filled_copy(self) -> dict[str, np.ndarray]:
        """Copies of the filled part of every array (for a checkpoint)."""
        return {k: getattr(self, k)[: self.size].copy() for k in self.ARRAYS}

    def check_restorable(self, arrays: dict[str, np.ndarray], size: int) -> str:
        """Why `arrays` cannot be restored as `size` filled slots ('' if they can)."""
        if not 0 <= size <= self.capacity:
            return f"size {size} outside 0..{self.capacity}"
        for k in self.ARRAYS:
            want = (size, *getattr(self, k).shape[1:])
            got = arrays[k].shape if k in arrays else "missing"
            if got != want:
                return f"{k} is {got}, expected {want}"
        return ""

    def restore(self, arrays: dict[str, np.ndarray], size: int, stored_total: int) -> None:
        """Fill slots 0..size-1 from checked arrays and set the ring position."""
        for k in self.ARRAYS:
            getattr(self, k)[:size] = arrays[k]
        self.size, self.stored_total = size, stored_total
