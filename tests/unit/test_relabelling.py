"""Relabelling strategies beyond HER's future: final, episode, goals drawn from the whole
buffer (desired: "actual"; achieved), and mixes of them in stated shares with a future-only
warm-up. Each strategy's goals and recomputed rewards on seeded draws (the shares exact in
every batch), through every replay method and MHER's later steps, and the learner's shares
checked against the replay node's as replay_k is."""
from types import SimpleNamespace

import numpy as np
import pytest

from cdp_core.config import DensityConfig, ReplayConfig, SharedConfig
from cdp_core.episode import EpisodeArrays
from cdp_core.her import (GOAL_SOURCES, HerSettings, normalizer_blocks, parse_relabelling,
                          sample_transitions, share_counts)
from cdp_core.replay import ReplayMemory
from cdp_core.spec import EpisodeSpec

T = 10
EPISODES = 12
SPEC = EpisodeSpec("FetchPush-v4", horizon=T, obs_dim=2, goal_dim=2, action_dim=1)
SOURCE = {name: code for code, name in enumerate(GOAL_SOURCES)}


def reward_fn(ag2, g):
    return -(np.abs(ag2 - g).max(axis=-1) > 0.5).astype(np.float32)


def provenance_episode(e: int) -> EpisodeArrays:
    """Every goal names where it lies: the achieved goal at step s of episode e is (e, s),
    the desired goal at step t is (1000 + e, 100 + t); o_s = (s, e)."""
    steps = np.arange(T + 1, dtype=np.float32)
    o = np.stack([steps, np.full(T + 1, e, np.float32)], 1)
    ag = np.stack([np.full(T + 1, e, np.float32), steps], 1)
    g = np.stack([np.full(T, 1000 + e, np.float32), 100 + np.arange(T, dtype=np.float32)], 1)
    return EpisodeArrays(o, ag, g, np.zeros((T, 1), np.float32), np.zeros(T, bool))


def memory_with(method: str, strategy: str, episodes: int = EPISODES) -> ReplayMemory:
    config = ReplayConfig(replay_method=method, capacity_transitions=64 * T,
                          density=DensityConfig(n_components=2, max_iter=20))
    memory = ReplayMemory(SPEC, reward_fn, config,
                          shared=SharedConfig(env_id=SPEC.env_id, seed=3,
                                              replay_strategy=strategy))
    for e in range(episodes):
        memory.add_episode(provenance_episode(e))
    if method == "cdp":
        assert memory.refit(0).fitted
    return memory


def check_goals(slots, t, goals, r, source, goal_slot, size):
    """Each goal is what its source says, taken where goal_slot says, and every reward is
    recomputed for it: r(ag_{t+1}, g) with ag_{t+1} = (slot, t + 1)."""
    e, s = goals[:, 0], goals[:, 1]
    own = goal_slot == slots
    for name, code in SOURCE.items():
        rows = source == code
        if name in ("real", "actual"):  # desired goals (1000 + episode, 100 + step)
            assert (e[rows] == 1000 + goal_slot[rows]).all()
            assert ((s[rows] >= 100) & (s[rows] < 100 + T)).all()
        else:  # achieved goals (episode, step)
            assert (e[rows] == goal_slot[rows]).all()
        if name == "real":
            assert own[rows].all() and (s[rows] == 100 + t[rows]).all()
        elif name == "future":
            assert own[rows].all() and ((s[rows] > t[rows]) & (s[rows] <= T)).all()
        elif name == "final":
            assert own[rows].all() and (s[rows] == T).all()
        elif name == "episode":
            assert own[rows].all() and ((s[rows] >= 1) & (s[rows] <= T)).all()
        elif name == "achieved":
            assert ((s[rows] >= 0) & (s[rows] <= T)).all()
        if name in ("actual", "achieved"):
            assert ((goal_slot[rows] >= 0) & (goal_slot[rows] < size)).all()
    ag2 = np.stack([slots, t + 1], 1).astype(np.float32)
    np.testing.assert_array_equal(r, reward_fn(ag2, goals))


MIXES = {
    "future=0.5": {"future": 0.5, "real": 0.5},
    "final=0.5,real=0.5": {"final": 0.5, "real": 0.5},
    "episode=0.5": {"episode": 0.5, "real": 0.5},
    "actual=0.5": {"actual": 0.5, "real": 0.5},
    "achieved=0.5": {"achieved": 0.5, "real": 0.5},
    "future=0.4,actual=0.4,real=0.2": {"future": 0.4, "actual": 0.4, "real": 0.2},
    "real=0.1,future=0.3,final=0.1,episode=0.1,actual=0.2,achieved=0.2":
        {"real": 0.1, "future": 0.3, "final": 0.1, "episode": 0.1, "actual": 0.2,
         "achieved": 0.2},
}


@pytest.mark.parametrize("method", ["uniform", "cdp", "per"])
@pytest.mark.parametrize("strategy", list(MIXES))
def test_each_mix_has_its_exact_shares_goals_and_rewards_with_every_replay_method(method,
                                                                                  strategy):
    memory = memory_with(method, strategy)
    batch_size = 50
    expected = {name: round(share * batch_size) for name, share in MIXES[strategy].items()}
    seen_relabelled_success = False
    for _ in range(20):
        b = memory.sample(batch_size)
        counts = np.bincount(b.goal_source, minlength=len(GOAL_SOURCES))
        assert {n: int(counts[c]) for n, c in SOURCE.items() if counts[c]} == expected
        check_goals(b.slots, b.t, b.g, b.r, b.goal_source, b.goal_slot, EPISODES)
        seen_relabelled_success |= bool((b.r[b.goal_source == SOURCE["future"]] == 0).any())
    if "future" in expected:
        assert seen_relabelled_success  # some future goals are the next step's: reward 0


@pytest.mark.parametrize("method", ["uniform", "cdp", "per"])
@pytest.mark.parametrize("strategy", ["final", "episode"])
def test_named_strategies_relabel_the_replay_k_share_of_their_own_episode(method, strategy):
    memory = memory_with(method, strategy)
    sources = []
    for _ in range(40):
        b = memory.sample(100)
        check_goals(b.slots, b.t, b.g, b.r, b.goal_source, b.goal_slot, EPISODES)
        assert set(np.unique(b.goal_source)) <= {0, SOURCE[strategy]}
        sources.append(b.goal_source)
    # Each transition's own draw, as HER's future: 4000 draws of probability 0.8.
    assert np.mean(np.concatenate(sources) != 0) == pytest.approx(0.8, abs=0.03)


@pytest.mark.parametrize("method", ["uniform", "cdp", "per"])
@pytest.mark.parametrize("strategy", ["future=0.4,actual=0.4,real=0.2", "achieved=0.5",
                                      "final=0.6", "episode"])
def test_mher_later_steps_are_rewarded_under_each_relabelled_goal(method, strategy):
    memory = memory_with(method, strategy)
    n_step = 4
    b = memory.sample(64, n_step=n_step)
    check_goals(b.slots, b.t, b.g, b.r, b.goal_source, b.goal_slot, EPISODES)
    after = np.minimum(b.t[:, None] + np.arange(1, n_step)[None, :], T - 1) + 1
    # o_{t+k+1} = (t+k+1, slot) of the transition's own episode, whatever its goal's source.
    np.testing.assert_array_equal(b.later_o[..., 0], after)
    np.testing.assert_array_equal(b.later_o[..., 1], np.repeat(b.slots[:, None], n_step - 1, 1))
    ag_after = np.stack([np.broadcast_to(b.slots[:, None], after.shape), after], -1)
    expected = reward_fn(ag_after.astype(np.float32), b.g[:, None, :])
    np.testing.assert_array_equal(b.later_r, expected)


def test_the_warm_up_relabels_every_share_by_future_until_the_steps_are_stored():
    strategy = f"future=0.4,actual=0.4,real=0.2,warmup={5 * T}"
    memory = memory_with("uniform", strategy, episodes=4)  # 40 env steps stored: warming up
    for _ in range(5):
        counts = np.bincount(memory.sample(50).goal_source, minlength=len(GOAL_SOURCES))
        assert counts[SOURCE["future"]] == 40 and counts[SOURCE["real"]] == 10
        assert counts.sum() == 50
    memory.add_episode(provenance_episode(4))  # 50 stored: the mix from here on
    counts = np.bincount(memory.sample(50).goal_source, minlength=len(GOAL_SOURCES))
    assert (counts[SOURCE["future"]], counts[SOURCE["actual"]], counts[SOURCE["real"]]) == (
        20, 20, 10)
    warm = parse_relabelling(strategy, 4)
    assert warm.at(0).share("future") == pytest.approx(0.8) and warm.at(50) is warm


def test_the_learners_normalizer_goals_follow_the_same_shares_from_its_new_episodes():
    episodes = [provenance_episode(e) for e in range(3)]
    o, ag, g, u = (np.stack([getattr(e, k) for e in episodes]) for k in
                   ("observations", "achieved_goals", "desired_goals", "actions"))
    relabel = parse_relabelling("future=0.4,actual=0.4,real=0.2", 4)
    tr = sample_transitions(o, ag, g, u, np.repeat(np.arange(3), T),
                            np.tile(np.arange(T), 3), relabel, reward_fn,
                            np.random.default_rng(0))
    counts = np.bincount(tr["source"], minlength=len(GOAL_SOURCES))
    assert (counts[SOURCE["future"]], counts[SOURCE["actual"]], counts[SOURCE["real"]]) == (
        12, 12, 6)
    check_goals(np.repeat(np.arange(3), T), np.tile(np.arange(T), 3), tr["g"], tr["r"],
                tr["source"], tr["goal_slot"], 3)
    _, goals = normalizer_blocks(o, ag, g, u, relabel, reward_fn, np.random.default_rng(0))
    assert goals.shape == (3, T, 2)
    desired = goals[..., 0] >= 1000
    assert desired.sum() == 18  # real 6 + actual 12 of 30


def test_share_counts_are_exact_and_fill_the_batch():
    np.testing.assert_array_equal(share_counts((0.2, 0.4, 0, 0, 0.4, 0), 10), [2, 4, 0, 0, 4, 0])
    for batch_size in (1, 7, 256, 2048):
        counts = share_counts((0.2, 0.4, 0, 0, 0.4, 0), batch_size)
        assert counts.sum() == batch_size
        assert np.abs(counts - np.array([0.2, 0.4, 0, 0, 0.4, 0]) * batch_size).max() < 1


def test_strategies_parse_to_one_spelling_and_bad_ones_are_refused_with_the_reason():
    assert HerSettings("future", 4).relabel_probability == pytest.approx(0.8)
    assert HerSettings("final", 4).relabelling.share("final") == pytest.approx(0.8)
    mix = HerSettings("actual = 0.4, future=0.4, real=0.2", 4)
    assert mix.replay_strategy == "future=0.4,actual=0.4"
    assert mix.relabel_probability == pytest.approx(0.8)
    assert HerSettings("future=0.4,actual=0.4,warmup=25000", 4).replay_strategy == (
        "future=0.4,actual=0.4,warmup=25000")
    for bad, reason in (("futur", "must be one of"), ("future=0.6,actual=0.6", "sum to 1.2"),
                        ("future=0.5,real=0.2", "sum to 0.7"), ("bogus=0.2", "not a goal source"),
                        ("future=0.2,future=0.3", "each source once"),
                        ("future=x", "not a share"), ("future=0.5,warmup=-1", "warmup"),
                        ("future=1.5", "not in")):
        with pytest.raises(ValueError, match=reason):
            SharedConfig(replay_strategy=bad)


def test_a_learner_with_other_shares_or_warm_up_is_refused_batches_with_both_values():
    """The replay node's SampleBatch handler, given a request as the learner's client makes
    it (cdp_bridge.convert.sample_request): one mix in other words is served, other shares or
    another warm-up are refused naming both."""
    pytest.importorskip("cdp_msgs")
    from cdp_bridge.convert import sample_request
    from cdp_msgs.srv import SampleBatch
    from cdp_replay_node.replay_node import ReplayNode

    memory = memory_with("uniform", "future=0.4,actual=0.4,real=0.2,warmup=100")
    refused = []
    node = SimpleNamespace(
        store=SimpleNamespace(memory=memory), spec=SPEC,
        refuse_request=lambda what, reason, response, kind="": refused.append(
            (reason, kind)) or response)

    def ask(strategy):
        request = sample_request(8, HerSettings(strategy, 4))
        return ReplayNode.sample(node, request, SampleBatch.Response())

    assert ask("actual=0.4,future=0.4,warmup=100").batch_size == 8 and not refused
    for other in ("future=0.5,actual=0.3,warmup=100", "future=0.4,actual=0.4",
                  "future"):
        assert not ask(other).success
        reason, kind = refused.pop()
        assert kind == "settings differ"
        assert ("replay_strategy: 'future=0.4,actual=0.4,warmup=100' here, "
                f"{HerSettings(other, 4).replay_strategy!r} the learner's") in reason


@pytest.mark.parametrize("method", ["cdp", "per"])
def test_a_mix_with_mher_trains_in_process_with_each_prioritized_method(tmp_path, method):
    """The whole loop (cdp_core.trainer, as the learner node runs it) on FetchReach with a
    mix, MHER's 2-step returns and CDP's refit or PER's priorities: the epochs finish with
    finite losses, and the batches' goals came in the mix's exact shares."""
    import logging

    from cdp_core.local import LocalStack
    from cdp_core.stack import StackConfig
    from cdp_core.training import read_csv

    config = StackConfig.from_sections(
        {"/**": {"env_id": "FetchReach-v4", "replay_strategy": "future=0.4,achieved=0.4"},
         "env_node": {"n_envs": 2}, "replay_node": {"replay_method": method},
         "learner_node": {"n_epochs": 2, "n_cycles": 3, "n_batches": 4, "batch_size": 50,
                          "test_episodes": 2, "tensorboard": False, "hidden_size": 32,
                          "n_step": 2}},
        run_dir=str(tmp_path))
    stack = LocalStack(config)
    served = []
    sample = stack.memory.sample
    stack.memory.sample = lambda *a: served.append(sample(*a)) or served[-1]
    try:
        trainer = stack.trainer(logging.getLogger("test_relabelling"))
        try:
            trainer.run()
        finally:
            trainer.close()
    finally:
        stack.close()
    rows = read_csv(tmp_path / "progress.csv")
    assert len(rows) == 2
    assert all(np.isfinite([r["critic_loss"], r["actor_loss"]]).all() for r in rows)
    assert len(served) == 2 * 3 * 4 and all(b.later_o is not None for b in served)
    for b in served:
        counts = np.bincount(b.goal_source, minlength=len(GOAL_SOURCES))
        assert (counts[SOURCE["future"]], counts[SOURCE["achieved"]], counts[SOURCE["real"]]) == (
            20, 20, 10)
