"""Proportional prioritized experience replay (Schaul et al. 2016), the PER baseline.

`SumTree` is an array-backed binary sum tree in numpy. Batches are handled level by
level (about 20 levels at 1e6 leaves) instead of item by item, so a batch of 256 costs
a few dozen small numpy calls rather than 256 * 20 Python steps.
"""
from __future__ import annotations

import numpy as np

__all__ = ["SumTree", "PrioritizedTransitionSampler"]


class SumTree:
    """Sum tree over `capacity` non-negative priorities.

    Layout: node 1 is the root, node i has children 2i and 2i+1, leaves occupy
    [L, 2L) with L the next power of two >= capacity; padding leaves stay 0 and are
    never sampled. Parents are recomputed from their children (not patched by deltas),
    so sums never drift.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._leaf0 = 1 << max(0, (self.capacity - 1).bit_length())
        self._depth = self._leaf0.bit_length() - 1  # edges from root to a leaf
        self._tree = np.zeros(2 * self._leaf0, dtype=np.float64)

    @property
    def total(self) -> float:
        """Sum of all priorities."""
        return float(self._tree[1])  # root (the only leaf when capacity == 1)

    def _check_indices(self, indices: np.ndarray) -> np.ndarray:
        idx = np.asarray(indices)
        if idx.ndim != 1 or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
            raise ValueError(f"indices must be a 1-D integer array, got {idx.dtype} {idx.shape}")
        idx = idx.astype(np.int64, copy=False)
        if idx.size and (idx.min() < 0 or idx.max() >= self.capacity):
            raise ValueError(f"indices must be in [0, {self.capacity})")
        return idx

    def get(self, indices: np.ndarray) -> np.ndarray:
        """Priorities of the given leaves."""
        return self._tree[self._leaf0 + self._check_indices(indices)]

    def update(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        """Set priorities of leaves (a scalar is broadcast); a repeated index: last wins.

        Raises ValueError (and changes nothing) on mismatched lengths, out-of-range
        indices, or priorities that are negative or not finite.
        """
        idx = self._check_indices(indices)
        pri = np.asarray(priorities, dtype=np.float64)
        if pri.ndim == 0:
            pri = np.full(idx.size, float(pri))
        if pri.shape != idx.shape:
            raise ValueError(f"priorities shape {pri.shape} != indices shape {idx.shape}")
        if not np.isfinite(pri).all() or (pri < 0).any():
            raise ValueError("priorities must be finite and >= 0")
        if idx.size == 0:
            return
        # numpy leaves the winner of duplicate fancy assignments unspecified: keep the
        # last occurrence explicitly (np.unique on the reversed array finds it).
        uniq, first_in_rev = np.unique(idx[::-1], return_index=True)
        self._tree[self._leaf0 + uniq] = pri[::-1][first_in_rev]
        nodes = (self._leaf0 + uniq) >> 1  # sorted, so duplicates are adjacent
        tree = self._tree
        while nodes.size and nodes[0] >= 1:
            keep = np.empty(nodes.size, dtype=bool)
            keep[0] = True
            np.not_equal(nodes[1:], nodes[:-1], out=keep[1:])
            nodes = nodes[keep]
            tree[nodes] = tree[2 * nodes] + tree[2 * nodes + 1]
            if nodes[0] == 1:
                break
            nodes >>= 1

    def find_prefix_sum(self, values: np.ndarray) -> np.ndarray:
        """Leaf i with cumsum[i-1] <= v < cumsum[i] for each v (searchsorted 'right').

        All queries descend together, one level per step. A query never enters a
        zero-sum subtree, so it cannot land on a zero-priority or padding leaf even when
        v rounds to >= total; callers must ensure total > 0.
        """
        v = np.array(values, dtype=np.float64)  # copy: decremented in place
        node = np.ones(v.shape, dtype=np.int64)
        tree = self._tree
        for _ in range(self._depth):
            left = node << 1
            left_sum = tree[left]
            go_right = (v >= left_sum) & (tree[left + 1] > 0.0)
            v -= np.where(go_right, left_sum, 0.0)
            node = left + go_right
        return node - self._leaf0

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n stratified proportional draws: one uniform value in each of n equal
        segments of [0, total), as in the PER paper.

        Raises ValueError when the tree is empty (total == 0).
        """
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        total = self.total
        if not total > 0.0:
            raise ValueError("cannot sample from a sum tree with total priority 0")
        seg = total / n
        values = (np.arange(n) + rng.random(n)) * seg
        return self.find_prefix_sum(values)


class PrioritizedTransitionSampler:
    """Proportional PER over transition indices 0..capacity_transitions-1.

    Priority of a transition: (|td| + eps) ** alpha; new transitions get the largest
    priority seen so far (1.0 initially) so each is replayed at least once soon.
    Importance weights: w_i = (N * P(i)) ** -beta, divided by the batch's largest
    weight (PER paper, Algorithm 1), so w <= 1. beta grows linearly from beta0 to 1
    over `beta_steps` calls of `sample` (one call = one minibatch = one learner update)
    and then stays at 1.
    """

    def __init__(
        self,
        capacity_transitions: int,
        alpha: float = 0.6,
        beta0: float = 0.4,
        beta_steps: int = 100_000,
        eps: float = 1e-6,
    ) -> None:
        if not alpha >= 0:
            raise ValueError(f"alpha must be >= 0, got {alpha}")
        if not 0 <= beta0 <= 1:
            raise ValueError(f"beta0 must be in [0, 1], got {beta0}")
        if beta_steps < 1:
            raise ValueError(f"beta_steps must be >= 1, got {beta_steps}")
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps}")
        self.alpha = float(alpha)
        self.beta0 = float(beta0)
        self.beta_steps = int(beta_steps)
        self.eps = float(eps)
        self.tree = SumTree(capacity_transitions)
        self.capacity = self.tree.capacity
        self.max_priority = 1.0
        self.steps = 0  # number of sample() calls so far
        self._stored = np.zeros(self.capacity, dtype=bool)

    @property
    def beta(self) -> float:
        """beta the next `sample` call will use."""
        frac = min(1.0, self.steps / self.beta_steps)
        return self.beta0 + (1.0 - self.beta0) * frac

    def add(self, indices: np.ndarray) -> None:
        """Mark transitions as stored (new or overwritten) at the current max priority."""
        idx = self.tree._check_indices(indices)
        self.tree.update(idx, np.full(idx.size, self.max_priority))
        self._stored[idx] = True

    def sample(
        self, n: int, size: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Draw n transitions proportionally to priority; advances beta by one step.

        Args:
            n: Batch size.
            size: Number of stored transitions N in the weight formula.
            rng: Caller's generator.

        Returns:
            (indices (n,) int64, weights (n,) float64 in (0, 1]).
        """
        if not 1 <= size <= self.capacity:
            raise ValueError(f"size must be in [1, {self.capacity}], got {size}")
        idx = self.tree.sample(n, rng)
        beta = self.beta
        prob = self.tree.get(idx) / self.tree.total
        # (N P)^-beta / max(N P)^-beta == (P / min P)^-beta; N cancels but is kept
        # explicit to match the paper's formula.
        w = (size * prob) ** (-beta)
        w /= w.max()
        self.steps += 1
        return idx, w

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """Set priorities (|td| + eps) ** alpha for sampled transitions.

        Raises ValueError and changes nothing if the lengths differ, a TD error is NaN
        or inf, or an index is outside [0, capacity) or was never added. Negative TD
        errors are fine (their magnitude is used). Repeated indices: the last wins.
        """
        idx = np.asarray(indices)
        td = np.asarray(td_errors, dtype=np.float64)
        if idx.ndim != 1 or td.ndim != 1 or idx.shape != td.shape:
            raise ValueError(
                f"indices {idx.shape} and td_errors {td.shape} must be 1-D of equal length"
            )
        if not np.isfinite(td).all():
            raise ValueError("td_errors must be finite (got NaN or inf)")
        idx = self.tree._check_indices(idx)
        if not self._stored[idx].all():
            raise ValueError("indices include transitions that were never added")
        pri = (np.abs(td) + self.eps) ** self.alpha
        self.tree.update(idx, pri)
        if pri.size:
            self.max_priority = max(self.max_priority, float(pri.max()))

    def restore(self, priorities: np.ndarray, max_priority: float, steps: int) -> None:
        """Checkpoint restore: transitions 0..len(priorities)-1 stored with these priorities
        (already (|td| + eps) ** alpha), the max priority and the beta schedule's position."""
        index = np.arange(len(priorities))
        self.tree.update(index, np.asarray(priorities, np.float64))
        self._stored[index] = True
        self.max_priority = float(max_priority)
        self.steps = int(steps)
