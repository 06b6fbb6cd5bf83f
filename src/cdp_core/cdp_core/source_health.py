"""Per-source health: a faulty sender's influence bounded by its share of the data, not by a
count of its episodes (no ROS import).

Signatures keep strangers out and the trimmed normalizers absorb a handful of extreme
episodes, but a faulty node of the run itself (a buggy driver, a sensor fault) sends
authentic, in-bound episodes for as long as it runs: twenty at the bounds (9% of the data)
ended learning. So each episode is screened against the episodes of every source before it
is trained on:

- its features are the episode means of the observation, achieved-goal and desired-goal
  dimensions; the reference is the last REFERENCE_EPISODES screened episodes of all sources,
  whatever their verdict;
- its score is the largest, over those dimensions, of |feature - median| / (1.4826 MAD +
  SCALE_FLOOR x the dimension's plausible bound): a robust z-score whose floor keeps
  near-constant or discrete dimensions (an object resting on a table, a maze's few goal
  cells, where the MAD can be 0) from calling a genuine episode absurd; an episode scoring
  above `threshold` is an outlier and is not trained on. With the default threshold of 6 a
  mean must lie more than 30% of the bound from the median: bounds set as
  `cdp_core.calibrate` sets them (10x the largest value seen) or as the paper's task
  families have them keep every genuine mean within 10% of the bound of 0, so no two genuine
  episodes differ by that much, whatever the shape of their distribution;
- a source with HOLD_OUTLIERS outliers among its last HOLD_RECENT episodes is held apart:
  none of its episodes is trained on until READMIT_AFTER of its episodes in a row are
  inliers again (the readmission rule).

The median and MAD break down only at 50% contamination, so a faulty source with less than
half the data stays an outlier for good, while the genuine sources are judged as before. The
limit: a single-source run (or faulty sources with more than half the data) cannot be told
from a new regime: after about REFERENCE_EPISODES / 2 such episodes they are the reference,
and the source is readmitted READMIT_AFTER episodes later. Dimensions without a plausible
bound (an unbounded task) are not screened. Screening starts once MIN_REFERENCE episodes are
in the reference; a restarted node takes its reference and its sources' records up from its
saved state (the replay node's snapshot, the learner's admission file), so that both screen
alike.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .spec import EpisodeSpec

REFERENCE_EPISODES = 200
MIN_REFERENCE = 8
HOLD_OUTLIERS = 3
HOLD_RECENT = 20
READMIT_AFTER = 20
SCALE_FLOOR = 0.05
MAD_TO_SD = 1.4826  # the MAD of a normal distribution times this is its SD


@dataclass
class SourceState:
    recent: collections.deque = field(default_factory=lambda: collections.deque(
        maxlen=HOLD_RECENT))
    episodes: int = 0
    outliers: int = 0
    held: bool = False
    inliers_in_a_row: int = 0
    held_episodes: int = 0


class SourceHealth:
    """Screens each source's episodes (module docstring). `judge` returns '' for an episode
    to train on, else the reason it is held apart; `kind` of the last verdict is
    'outlier' or 'held apart'. `log(text)` is told when a source is held apart or
    readmitted."""

    OUTLIER = "outlier"
    HELD = "held apart"

    def __init__(self, spec: EpisodeSpec, threshold: float,
                 log: Callable[[str], None] | None = None):
        self.threshold = float(threshold)
        self.log = log or (lambda text: None)
        bounds = ([spec.max_abs_observation] * spec.obs_dim
                  + [spec.max_abs_goal] * (2 * spec.goal_dim))
        self.names = ([f"observation[{i}]" for i in range(spec.obs_dim)]
                      + [f"achieved_goal[{i}]" for i in range(spec.goal_dim)]
                      + [f"desired_goal[{i}]" for i in range(spec.goal_dim)])
        floor = SCALE_FLOOR * np.asarray(bounds, np.float64)
        self.screened = np.isfinite(floor)
        self.floor = np.where(self.screened, floor, 1.0)
        self.reference = np.zeros((REFERENCE_EPISODES, len(bounds)))
        self.filled = 0
        self.next = 0
        self.sources: dict[str, SourceState] = {}
        self.kind = ""

    @property
    def enabled(self) -> bool:
        return self.threshold > 0 and bool(self.screened.any())

    @staticmethod
    def features(episode) -> np.ndarray:
        return np.concatenate([np.asarray(episode.observations, np.float64).mean(axis=0),
                               np.asarray(episode.achieved_goals, np.float64).mean(axis=0),
                               np.asarray(episode.desired_goals, np.float64).mean(axis=0)])

    def score(self, features: np.ndarray) -> tuple[float, int, float]:
        """(score, the dimension that gave it, the reference median there)."""
        ref = self.reference[:self.filled]
        median = np.median(ref, axis=0)
        mad = np.median(np.abs(ref - median), axis=0)
        z = np.abs(features - median) / (MAD_TO_SD * mad + self.floor)
        z[~self.screened] = 0.0
        worst = int(np.argmax(z))
        return float(z[worst]), worst, float(median[worst])

    def judge(self, source: str, episode) -> str:
        self.kind = ""
        if not self.enabled:
            return ""
        f = self.features(episode)
        why = ""
        if self.filled >= MIN_REFERENCE:
            score, d, median = self.score(f)
            if score > self.threshold:
                why = (f"outlier: its {self.names[d]} episode mean {str(np.float32(f[d]))} lies "
                       f"{score:.1f} spreads from the median {median:.4g} of the last "
                       f"{self.filled} episodes (threshold {self.threshold:g})")
        self.reference[self.next] = f
        self.next = (self.next + 1) % REFERENCE_EPISODES
        self.filled = min(self.filled + 1, REFERENCE_EPISODES)
        state = self.sources.setdefault(source, SourceState())
        state.episodes += 1
        state.recent.append(bool(why))
        state.outliers += bool(why)
        if state.held:
            state.inliers_in_a_row = 0 if why else state.inliers_in_a_row + 1
            if state.inliers_in_a_row >= READMIT_AFTER:
                state.held = False
                self.log(f"source {source!r} readmitted: {READMIT_AFTER} episodes in a row "
                         f"are inliers ({state.held_episodes} held apart meanwhile)")
        elif sum(state.recent) >= HOLD_OUTLIERS:
            state.held, state.inliers_in_a_row = True, 0
            self.log(f"source {source!r} held apart: {sum(state.recent)} of its last "
                     f"{len(state.recent)} episodes are outliers against the episodes of "
                     f"all sources; none of its episodes is trained on until "
                     f"{READMIT_AFTER} in a row are inliers")
        if why:
            self.kind = self.OUTLIER
        elif state.held:
            self.kind = self.HELD
            why = (f"held apart: source {source!r} sent {sum(state.recent)} outliers in its "
                   f"last {len(state.recent)} episodes")
        if state.held and why:
            state.held_episodes += 1
        return why

    def state(self) -> dict:
        """JSON-able: the reference (oldest first) and each source's record, so that a
        restarted node screens as it did (a learner with an empty reference would take in
        what the replay node, screening, refuses)."""
        order = [(self.next - self.filled + i) % REFERENCE_EPISODES for i in range(self.filled)]
        return {"reference": self.reference[order].tolist(),
                "sources": {name: [list(map(bool, st.recent)), st.episodes, st.outliers,
                                   st.held, st.inliers_in_a_row, st.held_episodes]
                            for name, st in self.sources.items()}}

    def restore(self, state: dict) -> None:
        """Take up a `state()` (one of another spec's width is ignored)."""
        rows = np.asarray(state.get("reference", []), np.float64)
        if rows.ndim != 2 or rows.shape[1] != self.reference.shape[1]:
            return
        rows = rows[-REFERENCE_EPISODES:]
        self.reference[:len(rows)] = rows
        self.filled, self.next = len(rows), len(rows) % REFERENCE_EPISODES
        for name, (recent, episodes, outliers, held, in_a_row, held_episodes) in state.get(
                "sources", {}).items():
            st = self.sources[str(name)] = SourceState()
            st.recent.extend(bool(x) for x in recent)
            st.episodes, st.outliers, st.held = int(episodes), int(outliers), bool(held)
            st.inliers_in_a_row, st.held_episodes = int(in_a_row), int(held_episodes)

    def held_sources(self) -> list[str]:
        return sorted(s for s, state in self.sources.items() if state.held)

    def report(self) -> dict[str, str]:
        """/diagnostics values: the sources held apart, and each source's outliers."""
        return {"held_apart_sources": ",".join(self.held_sources()) or "none",
                **{f"outliers_from_{s}": f"{state.outliers}/{state.episodes}"
                   for s, state in sorted(self.sources.items()) if state.outliers}}
