"""RecentWindow: replays only the newest `window_episodes` stored episodes, uniformly.

A method from a package, as a user would write one: a Sampler subclass with a settings
dataclass (the replay node's parameters method.window_episodes, method.announce)."""
from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from cdp_core.samplers import Draw, Sampler


@dataclass
class RecentSettings:
    window_episodes: int = 8
    """Episodes, newest first, that batches are drawn from."""
    announce: bool = False
    """Print the first draw's slot range to stderr (the replay node's log)."""

    def __post_init__(self) -> None:
        if self.window_episodes < 1:
            raise ValueError(f"window_episodes must be >= 1, not {self.window_episodes}")


class RecentWindow(Sampler):
    settings = RecentSettings

    def __init__(self, memory, settings=None):
        super().__init__(memory, settings or RecentSettings())
        self.draws = 0

    def window(self) -> np.ndarray:
        """The slots of the newest window_episodes episodes."""
        m = self.memory
        n = min(m.size, self.settings.window_episodes)
        newest = np.arange(m.stored_total - n, m.stored_total)
        return newest % m.capacity

    def draw(self, batch_size: int, rng: np.random.Generator) -> Draw:
        window = self.window()
        slots = window[rng.integers(0, len(window), batch_size)]
        t = rng.integers(0, self.memory.horizon, batch_size)
        if self.draws == 0 and self.settings.announce:
            print(f"RecentWindow: first draw of {batch_size} from the newest {len(window)} "
                  f"episodes (window {self.settings.window_episodes})", file=sys.stderr,
                  flush=True)
        self.draws += 1
        return Draw(slots, t)


class NotASampler:
    """What a replay_method must not name."""
