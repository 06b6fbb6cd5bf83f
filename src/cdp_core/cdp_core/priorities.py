"""Rank-based trajectory prioritisation for CDP (paper eq. CDP).

Trajectories are ranked by complementary density (rank 0 = most common), and a slot is
replayed with probability  rank**exponent / sum(rank**exponent)  (exponent 1 = paper).
`RankPrioritizer` keeps one value per replay-buffer slot and publishes an immutable
sampling snapshot; samplers never rank per request, they binary-search the snapshot's
cumulative distribution.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["rank_probabilities", "SamplingSnapshot", "RankPrioritizer"]


def _check_exponent(exponent: float) -> float:
    exponent = float(exponent)
    if not np.isfinite(exponent) or exponent < 0:
        raise ValueError(f"exponent must be finite and >= 0, got {exponent}")
    return exponent


def _ranks(complementary: np.ndarray, tiebreak: np.ndarray | None) -> np.ndarray:
    """Ordinal ranks 0..N-1, ascending; ties broken by tiebreak, then by position."""
    if tiebreak is None:
        order = np.argsort(complementary, kind="stable")
    else:
        order = np.lexsort((tiebreak, complementary))  # last key is primary; stable
    ranks = np.empty(order.size, dtype=np.int64)
    ranks[order] = np.arange(order.size, dtype=np.int64)
    return ranks


def rank_probabilities(
    complementary: np.ndarray,
    exponent: float = 1.0,
    tiebreak: np.ndarray | None = None,
) -> np.ndarray:
    """Sampling probabilities from complementary densities (paper eq. CDP).

    Args:
        complementary: (N,) complementary densities; only their order matters (larger =
            rarer = replayed more). The smallest gets rank 0 and, for exponent > 0,
            probability 0, exactly as in the paper.
        exponent: Priority exponent alpha in p ∝ rank**alpha. 1.0 = the paper; 0.0 =
            uniform (0**0 = 1, so rank 0 is sampled too); values between soften it.
        tiebreak: Optional (N,) secondary key, same direction (larger = rarer), for
            entries whose complementary densities tie. Pass -log_density: 1 - rho
            saturates at 1.0 in float64 for most high-dimensional trajectories, and the
            log density recovers their true order. Remaining ties go by position.

    Returns:
        (N,) float64 probabilities summing to 1. N == 1 gives [1.0]: rank 0 alone would
        make the paper's 0/0, and the only trajectory must be sampleable.

    Raises:
        ValueError: empty / non-1-D / non-finite input, mismatched tiebreak, bad exponent.
    """
    exponent = _check_exponent(exponent)
    c = np.asarray(complementary, dtype=np.float64)
    if c.ndim != 1 or c.size == 0:
        raise ValueError(f"complementary must be a non-empty 1-D array, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("complementary contains NaN or inf")
    t = None
    if tiebreak is not None:
        t = np.asarray(tiebreak, dtype=np.float64)
        if t.shape != c.shape:
            raise ValueError(f"tiebreak shape {t.shape} != complementary shape {c.shape}")
        if not np.isfinite(t).all():
            raise ValueError("tiebreak contains NaN or inf")
    weights = _ranks(c, t).astype(np.float64) ** exponent
    total = weights.sum()
    if total <= 0.0:  # only N == 1 with exponent > 0
        return np.full(c.size, 1.0 / c.size)
    return weights / total


@dataclass(frozen=True, eq=False)
class SamplingSnapshot:
    """Immutable sampling distribution over the filled slots 0..size-1.

    Attributes:
        size: Number of filled slots it covers.
        probs: (size,) read-only probability of each slot (probs[slot]).
        slots: Read-only slots with positive probability, or None for uniform.
        cdf: Read-only cumulative weights over `slots` (cdf[-1] = total), or None.
        prioritized: False for uniform sampling (no density model / no valued slot).
    """

    size: int
    probs: np.ndarray
    slots: np.ndarray | None
    cdf: np.ndarray | None
    prioritized: bool

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw n slots (with replacement): O(log N) per draw via searchsorted."""
        if self.size == 0:
            raise ValueError("cannot sample: no filled slots")
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        if self.cdf is None:
            return rng.integers(0, self.size, size=n)
        u = rng.random(n) * self.cdf[-1]
        # Sorted keys search about twice as fast (cache locality) and the slots come out in
        # buffer order, which also speeds the batch gather; a batch is an unordered sample.
        u.sort()
        # side='right' skips zero-width bins; the clip covers u rounding up to the total.
        pos = np.searchsorted(self.cdf, u, side="right")
        np.minimum(pos, self.cdf.size - 1, out=pos)
        return self.slots[pos]


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


class RankPrioritizer:
    """Per-slot complementary densities and an immutable sampling snapshot.

    Filled slots are 0..size-1 (the replay buffer fills slots in order, then wraps).
    The size is known from `set_size` (call it when an episode is stored) and grows
    automatically to cover any slot passed to `refresh` / `assign`.

    Life cycle:
      * before the first `refresh` (no density model): uniform over the filled slots;
      * `refresh(slots, comp)` after each refit: replaces every value (slots not in
        `slots` lose theirs), re-ranks and publishes a new snapshot immediately;
      * `assign(slots, comp)` for episodes stored between refits, scored by the current
        model: values are written and the snapshot is marked dirty; it is rebuilt once,
        lazily, on the next `sample` / `snapshot` / `flush`. A rebuild re-ranks all
        slots (O(N log N), about 3 ms at N = 20k here), so a burst of episodes costs
        one rebuild instead of one each, and the next draw already covers them.
      * A filled slot without a value under the current model (stored after the refit
        but never assigned) gets the mean weight of the valued slots, i.e. is treated
        as average rather than starved or favoured.

    Not thread-safe on its own: its owner serialises every call (CdpSampler's are made
    with the replay memory's lock held, cdp_core.samplers), so it keeps no lock of its own.
    A rebuild publishes a new immutable `SamplingSnapshot` with one attribute assignment,
    so a snapshot taken earlier stays valid while the prioritizer changes.
    """

    def __init__(self, capacity_episodes: int, exponent: float = 1.0) -> None:
        if capacity_episodes < 1:
            raise ValueError(f"capacity_episodes must be >= 1, got {capacity_episodes}")
        self.capacity = int(capacity_episodes)
        self.exponent = _check_exponent(exponent)
        self._comp = np.zeros(self.capacity, dtype=np.float64)
        self._tie = np.zeros(self.capacity, dtype=np.float64)  # -log density; 0 if unknown
        self._valued = np.zeros(self.capacity, dtype=bool)
        self._size = 0
        self._prioritized = False
        self._dirty = False
        self._snapshot = self._build()

    # ----------------------------------------------------------------- inspection
    @property
    def size(self) -> int:
        """Number of filled slots."""
        return self._size

    @property
    def prioritized(self) -> bool:
        """True once `refresh` has installed densities from a model."""
        return self._prioritized

    @property
    def snapshot(self) -> SamplingSnapshot:
        """Current immutable distribution (rebuilt first if assignments are pending)."""
        if self._dirty:
            self.flush()
        return self._snapshot

    def probabilities(self) -> np.ndarray:
        """(capacity,) probability of each slot under the current snapshot (0 if unfilled)."""
        snap = self.snapshot
        out = np.zeros(self.capacity, dtype=np.float64)
        out[: snap.size] = snap.probs
        return out

    # ----------------------------------------------------------------- writers
    def set_size(self, size: int) -> None:
        """Set the number of filled slots (0..capacity)."""
        size = int(size)
        if not 0 <= size <= self.capacity:
            raise ValueError(f"size must be in [0, {self.capacity}], got {size}")
        if size != self._size:
            self._size = size
            self._dirty = True

    def refresh(
        self,
        slots: np.ndarray,
        complementary: np.ndarray,
        log_density: np.ndarray | None = None,
    ) -> SamplingSnapshot:
        """Install a refit's values for `slots` (normally all filled slots) and re-rank.

        Args:
            slots: (M,) distinct slot indices.
            complementary: (M,) complementary densities (see density.complementary_density).
            log_density: Optional (M,) log densities, used to break ties in complementary
                (recommended: 1 - rho saturates at 1.0 for most 707-dim trajectories).

        Returns the new snapshot, already published.
        """
        s, c, t = self._validate(slots, complementary, log_density)
        self._valued[:] = False
        self._write(s, c, t)
        self._prioritized = True
        return self._rebuild()

    def assign(
        self,
        slots: np.ndarray,
        complementary: np.ndarray,
        log_density: np.ndarray | None = None,
    ) -> None:
        """Set values for newly stored episodes (scored by the current model).

        The snapshot is rebuilt lazily (see class docstring).

        Raises:
            RuntimeError: before the first `refresh` (there is no model to score with).
        """
        s, c, t = self._validate(slots, complementary, log_density)
        if not self._prioritized:
            raise RuntimeError("assign called before the first refresh")
        self._write(s, c, t)
        self._dirty = True

    def flush(self) -> SamplingSnapshot:
        """Rebuild now if assignments or size changes are pending; return the snapshot."""
        if self._dirty:
            return self._rebuild()
        return self._snapshot

    # ----------------------------------------------------------------- sampling
    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw n filled slots by priority (uniform before the first refresh)."""
        return self.snapshot.sample(n, rng)

    # ----------------------------------------------------------------- internals
    def _validate(
        self,
        slots: np.ndarray,
        complementary: np.ndarray,
        log_density: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        s = np.asarray(slots)
        if s.ndim != 1 or not np.issubdtype(s.dtype, np.integer):
            raise ValueError(f"slots must be a 1-D integer array, got {s.dtype} {s.shape}")
        c = np.asarray(complementary, dtype=np.float64)
        if c.shape != s.shape:
            raise ValueError(f"complementary shape {c.shape} != slots shape {s.shape}")
        if s.size and (s.min() < 0 or s.max() >= self.capacity):
            raise ValueError(f"slots must be in [0, {self.capacity})")
        seen = np.zeros(self.capacity, dtype=bool)
        seen[s] = True  # O(N + capacity): cheaper than sorting for a duplicate check
        if np.count_nonzero(seen) != s.size:
            raise ValueError("slots contain duplicates")
        if not np.isfinite(c).all():
            raise ValueError("complementary contains NaN or inf")
        t = None
        if log_density is not None:
            ld = np.asarray(log_density, dtype=np.float64)
            if ld.shape != s.shape:
                raise ValueError(f"log_density shape {ld.shape} != slots shape {s.shape}")
            if not np.isfinite(ld).all():
                raise ValueError("log_density contains NaN or inf")
            t = -ld  # lower density = rarer = larger key
        return s.astype(np.int64), c, t

    def _write(self, s: np.ndarray, c: np.ndarray, t: np.ndarray | None) -> None:
        self._comp[s] = c
        self._tie[s] = 0.0 if t is None else t
        self._valued[s] = True
        if s.size:
            self._size = max(self._size, int(s.max()) + 1)

    def _rebuild(self) -> SamplingSnapshot:
        snap = self._build()
        self._snapshot = snap  # single assignment: the publication point
        self._dirty = False
        return snap

    def _build(self) -> SamplingSnapshot:
        size = self._size
        if size == 0:
            return SamplingSnapshot(0, _frozen(np.zeros(0)), None, None, False)
        valued = np.flatnonzero(self._valued[:size])
        if not self._prioritized or valued.size == 0:
            probs = _frozen(np.full(size, 1.0 / size))
            return SamplingSnapshot(size, probs, None, None, False)
        p_valued = rank_probabilities(
            self._comp[valued], self.exponent, tiebreak=self._tie[valued]
        )
        # Unvalued slots weigh as much as an average valued slot (mean of p*nv is 1).
        weights = np.ones(size, dtype=np.float64)
        weights[valued] = p_valued * valued.size
        probs = weights / weights.sum()
        positive = np.flatnonzero(probs > 0.0)
        cdf = np.cumsum(probs[positive])
        return SamplingSnapshot(
            size, _frozen(probs), _frozen(positive), _frozen(cdf), True
        )
