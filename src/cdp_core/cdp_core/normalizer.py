"""Running mean/std normalizer for observations and goals (as in HER's DDPG), with the most
extreme episodes trimmed so that a handful of episodes cannot move it.

The plain running statistics of HER's DDPG let one episode of in-bound extremes (every
observation at 99 where the simulator gives 0-2) inflate a std a hundredfold for the rest of
the run, which ends learning. Here the statistics are built from episodes: each episode e
brings its n_e samples' mean mu_e and variance v_e, and

    mean = trimmed weighted mean of mu_e,  var = trimmed mean of v_e + trimmed variance of mu_e

(the law of total variance), where per dimension the `trim` lowest and `trim` highest mu_e
(and v_e) are left out. With trim = 0 that is exactly the plain sample mean and variance.
Any `trim` episodes, whatever values they carry, are then the most extreme on each side or
lie inside the genuine episodes' range: they change the mean by at most trim / (B - 2 trim)
of the spread of the genuine episodes' means (B episodes seen), the variance likewise. The
trimmed sets are kept exactly and in O(trim) memory: the lowest and highest `trim` values of
all episodes seen are always among the old ones and the new ones.

Statistics come from float64 sums so that long runs (millions of samples) do not lose
precision; the exposed mean/std are float32 because that is what the networks eat.
"""
from __future__ import annotations

from typing import Any

import numpy as np


class RunningNormalizer:
    """Tracks mean and std of vectors of length ``size`` and normalizes with them.

    std = sqrt(max(eps**2, var)); the eps floor keeps constant features (e.g. a goal
    coordinate that never moves) from being blown up by a tiny variance. ``trim`` is the
    number of episodes per dimension and side left out of the statistics (0: plain HER);
    with B episodes seen, min(trim, (B - 1) // 2) are, so early on the estimate is the
    median episode's.
    """

    def __init__(self, size: int, eps: float = 1e-2, clip_range: float = 5.0,
                 trim: int = 0) -> None:
        if size <= 0:
            raise ValueError(f"size must be positive, got {size}")
        if eps <= 0 or clip_range <= 0:
            raise ValueError(f"eps and clip_range must be positive, got {eps}, {clip_range}")
        if trim < 0:
            raise ValueError(f"trim must be >= 0, got {trim}")
        self.size = int(size)
        self.eps = float(eps)
        self.clip_range = float(clip_range)
        self.trim = int(trim)
        self._reset()

    def _reset(self) -> None:
        zeros = lambda: np.zeros(self.size, np.float64)  # noqa: E731
        self._episodes = 0
        self._count = 0.0
        self._sum_mu, self._sum_mu2, self._sum_v = zeros(), zeros(), zeros()  # weighted by n_e
        # The `trim` lowest and highest (value, weight) of mu_e and of v_e per dimension,
        # sorted along axis 0 (all of them while there are at most 2 trim episodes).
        empty = lambda: np.zeros((0, self.size), np.float64)  # noqa: E731
        self._ext_mu, self._ext_mu_w, self._ext_v, self._ext_v_w = empty(), empty(), empty(), empty()
        # Plain sums restored from a checkpoint of the untrimmed normalizer: never trimmed.
        self._base = (zeros(), zeros(), 0.0)
        self._recompute()

    def _keep_extremes(self, values, weights, new_values, new_weights):
        pool_v = np.concatenate([values, new_values])
        pool_w = np.concatenate([weights, new_weights])
        order = np.argsort(pool_v, axis=0, kind="stable")
        pool_v = np.take_along_axis(pool_v, order, 0)
        pool_w = np.take_along_axis(pool_w, order, 0)
        if len(pool_v) > 2 * self.trim:
            keep = np.r_[0:self.trim, len(pool_v) - self.trim:len(pool_v)]
            pool_v, pool_w = pool_v[keep], pool_w[keep]
        return pool_v, pool_w

    def _trimmed_out(self, values, weights, t):
        """Per dimension: the weight, sum w*x and sum w*x^2 of the t lowest and t highest."""
        if t == 0:
            zero = np.zeros(self.size)
            return zero, zero, zero
        rows = np.r_[0:t, len(values) - t:len(values)]
        v, w = values[rows], weights[rows]
        return w.sum(0), (w * v).sum(0), (w * v * v).sum(0)

    def _recompute(self) -> None:
        # Cached so that normalize(), called on every training batch, does no extra work.
        base_sum, base_sumsq, base_count = self._base
        if self._count + base_count == 0:
            self._mean = np.zeros(self.size, np.float32)
            self._std = np.ones(self.size, np.float32)
            return
        t = min(self.trim, (self._episodes - 1) // 2) if self._episodes else 0
        out_w, out_mu, out_mu2 = self._trimmed_out(self._ext_mu, self._ext_mu_w, t)
        out_v_w, out_v, _ = self._trimmed_out(self._ext_v, self._ext_v_w, t)
        weight = self._count - out_w + base_count
        mean = (self._sum_mu - out_mu + base_sum) / weight
        second = (self._sum_mu2 - out_mu2 + base_sumsq) / weight  # E[mu_e^2] with the base's E[x^2]
        v_weight = self._count - out_v_w
        within = (self._sum_v - out_v) / v_weight if self._episodes else 0.0
        # The base's within-episode variance is inside its E[x^2]; weigh the episodes' by
        # their share so that trim = 0 gives exactly the plain sample variance.
        share = (self._count - out_w) / weight
        var = second - mean**2 + share * within
        self._mean = mean.astype(np.float32)
        self._std = np.sqrt(np.maximum(self.eps**2, var)).astype(np.float32)

    def _as_blocks(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        if x.ndim < 2 or x.ndim > 3 or x.shape[-1] != self.size:
            raise ValueError(f"expected shape (samples, {self.size}) or (episodes, samples, "
                             f"{self.size}), got {x.shape}")
        return (x if x.ndim == 3 else x[None]).astype(np.float64, copy=False)

    def update(self, x: np.ndarray) -> None:
        """Adds samples to the statistics: ``x`` of shape (episodes, samples, size), one
        block per episode, or (samples, size), one episode.

        Raises ValueError, leaving the statistics untouched, on a wrong shape or any
        non-finite value (one NaN would poison the sums forever).
        """
        blocks = self._as_blocks(x)
        if not np.isfinite(blocks).all():
            raise ValueError("normalizer update contains non-finite values")
        if blocks.shape[0] == 0 or blocks.shape[1] == 0:
            return
        n = float(blocks.shape[1])
        mu = blocks.mean(axis=1)
        v = blocks.var(axis=1)
        w = np.full_like(mu, n)
        self._sum_mu += n * mu.sum(0)
        self._sum_mu2 += n * np.square(mu).sum(0)
        self._sum_v += n * v.sum(0)
        self._count += n * len(blocks)
        self._episodes += len(blocks)
        self._ext_mu, self._ext_mu_w = self._keep_extremes(self._ext_mu, self._ext_mu_w, mu, w)
        self._ext_v, self._ext_v_w = self._keep_extremes(self._ext_v, self._ext_v_w, v, w)
        self._recompute()

    @property
    def count(self) -> float:
        """Number of samples seen."""
        return self._count + self._base[2]

    @property
    def episodes(self) -> int:
        """Number of episodes (blocks) seen."""
        return self._episodes

    @property
    def mean(self) -> np.ndarray:
        """Mean, float32 (size,); zeros before any update."""
        return self._mean.copy()

    @property
    def std(self) -> np.ndarray:
        """Std with the eps floor, float32 (size,); ones before any update."""
        return self._std.copy()

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """clip((x - mean) / std, -clip_range, clip_range) as float32, same shape as ``x``."""
        x = np.asarray(x, dtype=np.float32)
        if x.ndim == 0 or x.shape[-1] != self.size:
            raise ValueError(f"expected shape (..., {self.size}), got {x.shape}")
        out = (x - self._mean) / self._std
        return np.clip(out, -self.clip_range, self.clip_range, out=out)

    _ARRAYS = ("sum_mu", "sum_mu2", "sum_v", "ext_mu", "ext_mu_w", "ext_v", "ext_v_w")

    def state_dict(self) -> dict[str, Any]:
        """Sums, extremes, counts and settings as numpy arrays / numbers (copies)."""
        state = {name: getattr(self, f"_{name}").copy() for name in self._ARRAYS}
        base_sum, base_sumsq, base_count = self._base
        state.update(base_sum=base_sum.copy(), base_sumsq=base_sumsq.copy(),
                     base_count=float(base_count), count=float(self._count),
                     episodes=int(self._episodes), eps=self.eps, clip_range=self.clip_range,
                     trim=self.trim)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores a state produced by :meth:`state_dict` (arrays may be array-likes), or
        the plain sums (sum, sumsq, count) of a checkpoint written before episodes were
        trimmed: those become a base that is never trimmed."""
        legacy = "sum" in state  # the untrimmed normalizer's checkpoint
        trim = int(state.get("trim", self.trim))
        as_array = lambda key: np.asarray(state[key], np.float64)  # noqa: E731
        if legacy:
            base = (as_array("sum").reshape(-1), as_array("sumsq").reshape(-1),
                    float(state["count"]))
            episodes, own_count = 0, 0.0
            arrays = {name: np.zeros((0, self.size)) if name.startswith("ext")
                      else np.zeros(self.size) for name in self._ARRAYS}
        else:
            base = (as_array("base_sum").reshape(-1), as_array("base_sumsq").reshape(-1),
                    float(state["base_count"]))
            episodes, own_count = int(state["episodes"]), float(state["count"])
            arrays = {name: as_array(name) for name in self._ARRAYS}
        kept = min(episodes, 2 * trim)
        fits = base[0].shape == base[1].shape == (self.size,) and all(
            a.shape == ((kept, self.size) if name.startswith("ext") else (self.size,))
            for name, a in arrays.items())
        if not fits:
            raise ValueError(f"normalizer state does not fit size {self.size} and trim {trim}")
        finite = all(np.isfinite(a).all() for a in (*base[:2], *arrays.values()))
        if not (finite and np.isfinite(base[2]) and np.isfinite(own_count)
                and min(base[2], own_count, episodes) >= 0):
            raise ValueError("normalizer state contains invalid values")
        self._reset()
        self.eps = float(state.get("eps", self.eps))
        self.clip_range = float(state.get("clip_range", self.clip_range))
        self.trim = trim
        for name, value in arrays.items():
            setattr(self, f"_{name}", value.copy())
        self._base = (base[0].copy(), base[1].copy(), base[2])
        self._count, self._episodes = own_count, episodes
        self._recompute()
