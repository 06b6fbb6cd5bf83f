"""Running mean/std normalizer for observations and goals (as in HER's DDPG).

Statistics come from float64 running sums so that long runs (millions of samples) do not
lose precision; the exposed mean/std are float32 because that is what the networks eat.
"""
from __future__ import annotations

from typing import Any

import numpy as np


class RunningNormalizer:
    """Tracks mean and std of vectors of length ``size`` and normalizes with them.

    std = sqrt(max(eps**2, E[x^2] - E[x]^2)); the eps floor keeps constant features (e.g. a
    goal coordinate that never moves) from being blown up by a tiny variance.
    """

    def __init__(self, size: int, eps: float = 1e-2, clip_range: float = 5.0) -> None:
        if size <= 0:
            raise ValueError(f"size must be positive, got {size}")
        if eps <= 0 or clip_range <= 0:
            raise ValueError(f"eps and clip_range must be positive, got {eps}, {clip_range}")
        self.size = int(size)
        self.eps = float(eps)
        self.clip_range = float(clip_range)
        self._sum = np.zeros(self.size, np.float64)
        self._sumsq = np.zeros(self.size, np.float64)
        self._count = 0.0
        self._recompute()

    def _recompute(self) -> None:
        # Cached so that normalize(), called on every training batch, does no extra work.
        if self._count == 0:
            self._mean = np.zeros(self.size, np.float32)
            self._std = np.ones(self.size, np.float32)
            return
        mean = self._sum / self._count
        var = self._sumsq / self._count - mean**2
        self._mean = mean.astype(np.float32)
        self._std = np.sqrt(np.maximum(self.eps**2, var)).astype(np.float32)

    def _as_batch(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        if x.ndim == 0 or x.shape[-1] != self.size:
            raise ValueError(f"expected shape (..., {self.size}), got {x.shape}")
        return x.reshape(-1, self.size)

    def update(self, x: np.ndarray) -> None:
        """Adds the samples in ``x`` (shape (..., size)) to the running statistics.

        Raises ValueError, leaving the statistics untouched, on a wrong last dimension or any
        non-finite value (one NaN would poison the sums forever).
        """
        batch = self._as_batch(x).astype(np.float64, copy=False)
        if not np.isfinite(batch).all():
            raise ValueError("normalizer update contains non-finite values")
        if batch.shape[0] == 0:
            return
        self._sum += batch.sum(axis=0)
        self._sumsq += np.square(batch).sum(axis=0)
        self._count += batch.shape[0]
        self._recompute()

    @property
    def count(self) -> float:
        """Number of samples seen."""
        return self._count

    @property
    def mean(self) -> np.ndarray:
        """Running mean, float32 (size,); zeros before any update."""
        return self._mean.copy()

    @property
    def std(self) -> np.ndarray:
        """Running std with the eps floor, float32 (size,); ones before any update."""
        return self._std.copy()

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """clip((x - mean) / std, -clip_range, clip_range) as float32, same shape as ``x``."""
        x = np.asarray(x, dtype=np.float32)
        if x.ndim == 0 or x.shape[-1] != self.size:
            raise ValueError(f"expected shape (..., {self.size}), got {x.shape}")
        out = (x - self._mean) / self._std
        return np.clip(out, -self.clip_range, self.clip_range, out=out)

    def state_dict(self) -> dict[str, Any]:
        """Sums, count and settings as numpy arrays / floats (copies)."""
        return {
            "sum": self._sum.copy(),
            "sumsq": self._sumsq.copy(),
            "count": float(self._count),
            "eps": self.eps,
            "clip_range": self.clip_range,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores a state produced by :meth:`state_dict` (arrays may be array-likes)."""
        s = np.asarray(state["sum"], dtype=np.float64).reshape(-1)
        sq = np.asarray(state["sumsq"], dtype=np.float64).reshape(-1)
        count = float(state["count"])
        if s.shape != (self.size,) or sq.shape != (self.size,):
            raise ValueError(f"state arrays have shapes {s.shape}, {sq.shape}; expected ({self.size},)")
        if count < 0 or not (np.isfinite(s).all() and np.isfinite(sq).all() and np.isfinite(count)):
            raise ValueError("normalizer state contains invalid values")
        self._sum = s.copy()
        self._sumsq = sq.copy()
        self._count = count
        self.eps = float(state.get("eps", self.eps))
        self.clip_range = float(state.get("clip_range", self.clip_range))
        self._recompute()
