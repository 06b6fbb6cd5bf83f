import numpy as np
import pytest

from cdp_core.her import HerSettings, future_probability, sample_transitions, sample_uniform


class RecordingRng:
    """A Generator stand-in returning prepared uniform draws, for a hand-computed case."""

    def __init__(self, draws):
        self.draws = list(draws)

    def random(self, n):
        return np.asarray(self.draws.pop(0), dtype=np.float64)


def reward_fn(ag2, g):
    return -(np.linalg.norm(ag2 - g, axis=-1) > 0.5).astype(np.float32)


def make_episode_arrays(T=4):
    # One episode; achieved goal at step k is (k, 0); observation at step k is (10k,).
    o = np.arange(T + 1, dtype=np.float32).reshape(1, T + 1, 1) * 10
    ag = np.stack([np.arange(T + 1), np.zeros(T + 1)], axis=1)[None].astype(np.float32)
    g = np.full((1, T, 2), 9.0, np.float32)
    u = np.arange(T, dtype=np.float32).reshape(1, T, 1)
    return o, ag, g, u


def test_future_probability():
    assert future_probability(4) == pytest.approx(0.8)
    assert future_probability(0) == 0.0
    with pytest.raises(ValueError):
        future_probability(-1)


def test_her_settings_name_each_difference_with_both_values():
    mine = HerSettings("future", 4)
    assert mine.relabel_probability == pytest.approx(0.8)
    assert HerSettings("none", 4).relabel_probability == 0.0
    assert mine.differences("future", 4) == ""
    assert mine.differences("future", 8, "here", "the learner's") == (
        "replay_k: 4 here, 8 the learner's")
    both = mine.differences("none", 0)
    assert both == "replay_strategy: 'future' here, 'none' there; replay_k: 4 here, 0 there"
    # A peer's values straight off the wire are compared, not validated: '' is a difference.
    assert "replay_strategy: 'future' here, '' there" in mine.differences("", 4)
    with pytest.raises(ValueError, match="replay_strategy must be one of"):
        HerSettings("latest", 4)
    with pytest.raises(ValueError, match="replay_k must be >= 0"):
        HerSettings("future", -1)


def test_hand_computed_relabelling():
    o, ag, g, u = make_episode_arrays(T=4)
    slots = np.array([0, 0, 0])
    t = np.array([0, 1, 3])
    # her draws: first two relabelled (< 0.8), third kept.
    # future offsets: floor(u * (T - t)): t=0: floor(0.5*4)=2 -> future 3; t=1: floor(0.99*3)=2 -> 4.
    rng = RecordingRng([[0.1, 0.7, 0.9], [0.5, 0.99, 0.0]])
    batch = sample_transitions(o, ag, g, u, slots, t, 0.8, reward_fn, rng)
    np.testing.assert_array_equal(batch["her"], [True, True, False])
    np.testing.assert_array_equal(batch["g"], [[3, 0], [4, 0], [9, 9]])
    np.testing.assert_array_equal(batch["o"].ravel(), [0, 10, 30])
    np.testing.assert_array_equal(batch["o2"].ravel(), [10, 20, 40])
    np.testing.assert_array_equal(batch["u"].ravel(), [0, 1, 3])
    # r(ag_{t+1}, g): ag_1=(1,0) vs (3,0) -> -1; ag_2=(2,0) vs (4,0) -> -1; ag_4 vs (9,9) -> -1.
    np.testing.assert_array_equal(batch["r"], [-1, -1, -1])
    # Relabelling to the next step's achieved goal gives reward 0.
    rng = RecordingRng([[0.0], [0.0]])
    batch = sample_transitions(o, ag, g, u, np.array([0]), np.array([2]), 0.8, reward_fn, rng)
    np.testing.assert_array_equal(batch["g"], [[3, 0]])
    np.testing.assert_array_equal(batch["r"], [0])


def test_future_goal_always_after_t_and_within_episode():
    rng = np.random.default_rng(0)
    T = 50
    o = np.zeros((3, T + 1, 2), np.float32)
    ag = np.broadcast_to(np.arange(T + 1, dtype=np.float32)[None, :, None], (3, T + 1, 1)).copy()
    g = np.full((3, T, 1), -1.0, np.float32)
    u = np.zeros((3, T, 1), np.float32)
    slots, t = sample_uniform(3, T, 20000, rng)
    batch = sample_transitions(o, ag, g, u, slots, t, 0.8, reward_fn, rng)
    future_t = batch["g"][batch["her"], 0]
    assert (future_t >= t[batch["her"]] + 1).all() and (future_t <= T).all()
    assert batch["her"].mean() == pytest.approx(0.8, abs=0.01)
    # Offsets are uniform over t+1..T: for t=0 every future step appears.
    assert set(np.unique(future_t[t[batch["her"]] == 0])) == set(range(1, T + 1))


def test_no_her_keeps_goals():
    o, ag, g, u = make_episode_arrays()
    rng = np.random.default_rng(0)
    batch = sample_transitions(o, ag, g, u, np.zeros(100, int), rng.integers(0, 4, 100), 0.0,
                               reward_fn, rng)
    assert not batch["her"].any()
    assert (batch["g"] == 9).all()
