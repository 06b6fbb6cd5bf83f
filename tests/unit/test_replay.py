"""ReplayMemory with each replay method: uniform, cdp and per."""
import threading

import numpy as np
import pytest

from cdp_core.config import SharedConfig
from cdp_core.episode import EpisodeArrays
from cdp_core.replay import CheckpointMismatch, ReplayConfig, ReplayMemory, RequestRefused
from cdp_core.spec import EpisodeSpec
from conftest import tmpfs

SPEC = EpisodeSpec("FetchPush-v4", horizon=10, obs_dim=4, goal_dim=3, action_dim=2)


def reward_fn(ag2, g):
    return -(np.linalg.norm(ag2 - g, axis=-1) > 0.05).astype(np.float32)


def trajectory(rng, rare: bool) -> EpisodeArrays:
    """Common trajectories: the object stays near the origin. Rare: it moves far and wide."""
    T = SPEC.horizon
    ag = rng.normal(0, 0.01, (T + 1, 3))
    if rare:
        ag += np.linspace(0, 1, T + 1)[:, None] * rng.normal(0, 1.0, 3) + rng.normal(0, .1, (T + 1, 3))
    return EpisodeArrays(rng.normal(size=(T + 1, 4)).astype(np.float32), ag.astype(np.float32),
                         np.zeros((T, 3), np.float32), np.zeros((T, 2), np.float32),
                         np.zeros(T, bool))


def filled(method, n_common=500, n_rare=100, seed=0, shared=None, **config):
    rng = np.random.default_rng(seed)
    memory = ReplayMemory(SPEC, reward_fn, ReplayConfig(replay_method=method, **config),
                          shared=shared)
    rare = rng.permutation(np.r_[np.zeros(n_common, bool), np.ones(n_rare, bool)])
    for is_rare in rare:
        memory.add_episode(trajectory(rng, is_rare))
    return memory, rare


def test_unknown_method_is_refused():
    with pytest.raises(ValueError, match="replay_method"):
        ReplayMemory(SPEC, reward_fn, ReplayConfig(replay_method="best"))


def test_bad_requests_are_refused():
    memory = ReplayMemory(SPEC, reward_fn, ReplayConfig(max_batch_size=100))
    with pytest.raises(RequestRefused, match="empty"):
        memory.sample(10)
    memory.add_episode(trajectory(np.random.default_rng(0), False))
    for size in (0, -3, 101):
        with pytest.raises(RequestRefused, match="batch_size"):
            memory.sample(size)
    assert len(memory.sample(100).r) == 100


def test_cdp_is_uniform_before_the_first_fit_then_favours_rare_trajectories():
    memory, rare = filled("cdp")
    before = memory.sample(60_000)
    assert before.extras == {}
    counts = np.bincount(before.slots, minlength=len(rare))
    assert abs(counts[rare].sum() / 60_000 - rare.mean()) < 0.01  # uniform: the rare share

    report = memory.refit(0)
    assert report.fitted and report.fit_samples == len(rare) and report.fit_time_s > 0
    assert 1 <= report.effective_components <= 3
    probs = memory.sampler.prioritizer.probabilities()[: len(rare)]
    assert probs.sum() == pytest.approx(1.0)
    # Rank-based: the rare sixth holds the top ranks, so its mean probability is about
    # (N - n_rare/2) / ((N - n_rare) / 2) = 2.2 times the common trajectories'.
    assert probs[rare].mean() > 2 * probs[~rare].mean()
    assert np.mean(probs[rare] > np.quantile(probs[~rare], 0.9)) > 0.95
    assert probs.min() == 0.0  # the most common trajectory has rank 0
    after = memory.sample(60_000)
    assert list(after.extras) == ["complementary_density"]
    assert after.extras["complementary_density"].shape == (60_000,)
    share = np.isin(after.slots, np.flatnonzero(rare)).mean()
    assert share > 1.6 * rare.mean()


def test_cdp_empirical_frequencies_match_rank_probabilities():
    memory, rare = filled("cdp", n_common=150, n_rare=30, seed=3)
    memory.refit(0)
    probs = memory.sampler.prioritizer.probabilities()[: len(rare)]
    draws = 300_000
    slots = np.concatenate([memory.sample(50_000).slots for _ in range(draws // 50_000)])
    freq = np.bincount(slots, minlength=len(rare)) / draws
    # Tolerance: 5 binomial standard deviations of each slot's frequency.
    sigma = np.sqrt(probs * (1 - probs) / draws)
    assert np.all(np.abs(freq - probs) <= 5 * sigma + 1e-9)
    # The rank law itself: p proportional to rank 0..N-1 of the complementary density, i.e.
    # of descending density (log densities break the ties where 1 - rho rounds to 1).
    log_density = memory.sampler.density.log_density(memory.buffer.trajectory_features())
    order = np.argsort(np.argsort(-log_density, kind="stable"), kind="stable")
    np.testing.assert_allclose(probs, order / order.sum(), atol=1e-12)


def test_cdp_scores_episodes_stored_between_refits():
    memory, rare = filled("cdp", n_common=200, n_rare=40, seed=1)
    memory.refit(0)
    rng = np.random.default_rng(9)
    slot_common = memory.add_episode(trajectory(rng, False))
    slot_rare = memory.add_episode(trajectory(rng, True))
    # Scored together before the next draw.
    assert list(np.flatnonzero(memory.sampler.unscored)) == sorted([slot_common, slot_rare])
    probs = memory.probabilities()
    assert not memory.sampler.unscored.any()
    assert probs[slot_rare] > probs[slot_common]
    assert np.isfinite(memory.sampler.complementary[[slot_common, slot_rare]]).all()


def test_sampling_during_refits_never_sees_a_torn_distribution():
    memory, rare = filled("cdp", n_common=300, n_rare=60, seed=2, capacity_transitions=400 * 10)
    memory.refit(0)
    errors = []
    stop = threading.Event()

    draws = []
    refitting = threading.Event()
    during = []  # the draws made while a refit ran

    def sampler():
        rng = np.random.default_rng(5)
        try:
            while not stop.is_set():
                batch = memory.sample(512)
                probs = memory.probabilities()  # under the memory's lock, as a draw is
                if batch.slots.min() < 0 or batch.slots.max() >= memory.occupancy().episodes:
                    errors.append("index outside the buffer")
                if not np.isclose(probs.sum(), 1.0):
                    errors.append(f"probabilities sum to {probs.sum()}")
                memory.add_episode(trajectory(rng, bool(rng.random() < 0.2)))
                draws.append(len(batch.slots))
                if refitting.is_set():
                    during.append(len(batch.slots))
        except Exception as err:  # an exception in the thread must fail the test
            errors.append(repr(err))

    thread = threading.Thread(target=sampler)
    thread.start()
    try:
        # Refits until the sampler has drawn beside them a few times (on a loaded machine
        # the thread may get no turn during one refit), at most 12.
        for epoch in range(12):
            refitting.set()
            memory.refit(epoch + 1)
            refitting.clear()
            if epoch >= 2 and len(during) > 3:
                break
    finally:
        stop.set()
        thread.join()
    assert not errors, errors[:3]
    assert len(during) > 3, (len(draws), len(during))  # the sampler ran beside the refits


def test_only_one_refit_at_a_time():
    memory, _ = filled("cdp", n_common=50, n_rare=10)
    assert memory.refit_lock.acquire()  # the memory, not the sampler, owns every lock
    try:
        with pytest.raises(RequestRefused, match="already running"):
            memory.refit(0)
    finally:
        memory.refit_lock.release()


def test_a_cdp_refit_of_an_empty_buffer_fails_with_its_reason():
    memory = ReplayMemory(SPEC, reward_fn, ReplayConfig(replay_method="cdp"))
    report = memory.refit(0)
    assert not report.success and "empty" in report.message and not report.fitted


def test_per_weights_and_priority_updates():
    memory, _ = filled("per", n_common=50, n_rare=0, per_max_td=1e4)
    batch = memory.sample(256)
    assert batch.weights is not None and batch.weights.shape == (256,)
    assert np.all((batch.weights > 0) & (batch.weights <= 1))
    # One transition with a huge TD error, every other sampled one with ~0: it dominates.
    td = np.zeros(256)
    td[0] = 1000.0
    assert memory.update_priorities(batch.slots, batch.t, td) == 256
    index = batch.slots[0] * SPEC.horizon + batch.t[0]
    expected = memory.sampler.per.tree.get(np.array([index]))[0] / memory.sampler.per.tree.total
    assert expected > 0.1  # (1000 + eps)^0.6 against ~1 for each transition never sampled
    draws = 20 * 4096
    hits = sum(int(((b.slots == batch.slots[0]) & (b.t == batch.t[0])).sum())
               for b in (memory.sample(4096) for _ in range(20)))
    assert abs(hits / draws - expected) < 5 * np.sqrt(expected * (1 - expected) / draws)


@pytest.mark.parametrize("slots,t,td,reason", [
    ([0, 1], [0], [1.0, 1.0], "differ in length"),
    ([0, 1], [0, 1], [1.0, np.nan], "NaN"),
    ([0, 10_000], [0, 1], [1.0, 1.0], "unknown transition"),
    ([0, 1], [0, 99], [1.0, 1.0], "unknown transition"),
    ([0, 1], [0, 1], [1.0, -0.5], "negative"),
])
def test_per_bad_priority_updates_change_nothing(slots, t, td, reason):
    memory, _ = filled("per", n_common=20, n_rare=0)
    total = memory.sampler.per.tree.total
    with pytest.raises(RequestRefused, match=reason):
        memory.update_priorities(np.array(slots), np.array(t), np.array(td))
    assert memory.sampler.per.tree.total == total


def test_uniform_memory_refuses_priority_updates():
    memory, _ = filled("uniform", n_common=5, n_rare=0)
    with pytest.raises(RequestRefused, match="keeps no TD priorities"):
        memory.update_priorities(np.array([0]), np.array([0]), np.array([1.0]))


def test_no_her_strategy_keeps_the_desired_goals():
    memory, _ = filled("uniform", n_common=5, n_rare=0,
                       shared=SharedConfig(replay_strategy="none"))
    batch = memory.sample(500)
    assert np.all(batch.g == 0)


@pytest.mark.parametrize("method", ["uniform", "cdp", "per"])
def test_checkpoint_round_trip_restores_the_buffer_and_sampler(tmp_path, method):
    # A small buffer that has wrapped: the ring position must survive too.
    memory, _ = filled(method, n_common=60, n_rare=20, seed=3, capacity_transitions=50 * 10)
    batch = memory.sample(64)  # advances the sampler's RNG (and PER's beta) before the save
    if method == "per":
        memory.update_priorities(batch.slots, batch.t, np.linspace(0.1, 5, 64))
    if method == "cdp":
        memory.refit(0)
        memory.sample(64)
    path = str(tmp_path / "replay.npz")
    assert memory.save(path, epoch=4) == 50
    restored = ReplayMemory(SPEC, reward_fn, memory.config)
    meta = restored.load(path)
    assert meta["epoch"] == 4
    for key in ("o", "ag", "g", "u", "success"):
        np.testing.assert_array_equal(getattr(restored.buffer, key), getattr(memory.buffer, key))
    assert restored.buffer.next_slot == memory.buffer.next_slot
    if method == "per":
        index = np.arange(500)
        np.testing.assert_array_equal(restored.sampler.per.tree.get(index), memory.sampler.per.tree.get(index))
        assert restored.sampler.per.beta == memory.sampler.per.beta
    if method == "cdp":
        restored.refit(5)  # the node refits after loading: same buffer, same model settings
        np.testing.assert_allclose(restored.probabilities(), memory.probabilities())
    # Same stored data and sampler state: the next batch is the same batch.
    a, b = memory.sample(32), restored.sample(32)
    np.testing.assert_array_equal(a.slots, b.slots)
    np.testing.assert_array_equal(a.o, b.o)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_checkpoint_for_another_method_or_size_is_refused(tmp_path):
    memory, _ = filled("per", n_common=30, n_rare=5)
    path = str(tmp_path / "replay.npz")
    memory.save(path, epoch=0)
    for config, reason in (
            (ReplayConfig(replay_method="cdp"), "replay_method is 'per', here 'cdp'"),
            (ReplayConfig(replay_method="per", capacity_transitions=20_000),
             "capacity_episodes is 100000, here 2000")):
        other = ReplayMemory(SPEC, reward_fn, config)
        with pytest.raises(CheckpointMismatch, match=reason):
            other.load(path)
        assert other.buffer.size == 0
    other_task = ReplayMemory(EpisodeSpec("FetchSlide-v4", 10, 4, 3, 2), reward_fn,
                              ReplayConfig(replay_method="per"))
    with pytest.raises(CheckpointMismatch, match="env_id"):
        other_task.load(path)


def test_truncated_checkpoint_arrays_are_refused(tmp_path):
    memory, _ = filled("uniform", n_common=30, n_rare=5)
    path = str(tmp_path / "replay.npz")
    memory.save(path, epoch=0)
    with np.load(path) as f:
        parts = {k: f[k] for k in f.files}
    parts["u"] = parts["u"][:-1]
    np.savez(path, **parts)
    fresh = ReplayMemory(SPEC, reward_fn, memory.config)
    with pytest.raises(CheckpointMismatch, match="u is"):
        fresh.load(path)
    assert fresh.buffer.size == 0


def test_per_clips_an_absurd_td_so_it_cannot_pin_the_maximum_priority():
    memory, _ = filled("per", n_common=20, n_rare=0)
    batch = memory.sample(8)
    memory.update_priorities(batch.slots, batch.t, np.r_[1e30, np.zeros(7)])
    bound = (SPEC.horizon + memory.config.per_eps) ** memory.config.per_alpha
    assert memory.sampler.per.max_priority == pytest.approx(bound)  # not (1e30)^0.6 = 1e18
    slot = memory.add_episode(trajectory(np.random.default_rng(1), False))
    index = slot * SPEC.horizon + np.arange(SPEC.horizon)
    assert np.all(memory.sampler.per.tree.get(index) <= bound * (1 + 1e-9))


def test_episode_log_recovers_every_episode_stored_after_the_snapshot(tmp_path):
    from cdp_core.episode_log import EpisodeLog

    path = str(tmp_path / "replay.npz")
    memory = ReplayMemory(SPEC, reward_fn, ReplayConfig(capacity_transitions=30 * 10))
    memory.attach_log(EpisodeLog(path + ".episodes", SPEC))
    rng = np.random.default_rng(4)
    for _ in range(12):
        memory.add_episode(trajectory(rng, False))
    memory.save(path, epoch=0)
    # The snapshot holds what came before; the next segment's files come with its first record.
    assert memory.log.segment_numbers() == []
    for _ in range(25):  # the ring wraps after the snapshot
        memory.add_episode(trajectory(rng, True))
    # A torn record: the process died mid-write.
    with open(memory.log.segment_path(memory.log.segment), "ab") as f:
        f.write(b"\x01" * 100)
    # kill -9 here: a new memory from the snapshot and the log holds everything.
    restarted = ReplayMemory(SPEC, reward_fn, memory.config)
    restarted.attach_log(EpisodeLog(path + ".episodes", SPEC))
    meta, logged = restarted.recover(path)
    assert meta["stored_total"] == 12 and logged == 25
    assert restarted.buffer.stored_total == memory.buffer.stored_total == 37
    for key in ("o", "ag", "g", "u", "success"):
        np.testing.assert_array_equal(getattr(restarted.buffer, key), getattr(memory.buffer, key))
    # Crash again before the next snapshot: the re-logged records are not doubled.
    again = ReplayMemory(SPEC, reward_fn, memory.config)
    again.attach_log(EpisodeLog(path + ".episodes", SPEC))
    assert again.recover(path)[1] == 25 and again.buffer.stored_total == 37
    again.save(path, epoch=1)
    assert again.log.segment_numbers() == []  # older segments dropped, no empty one made
    fresh = EpisodeLog(path + ".episodes", SPEC, fresh=True)
    assert fresh.records() == []


def test_recover_without_a_snapshot_replays_the_whole_log(tmp_path):
    from cdp_core.episode_log import EpisodeLog

    path = str(tmp_path / "replay.npz")
    memory = ReplayMemory(SPEC, reward_fn, ReplayConfig())
    memory.attach_log(EpisodeLog(path + ".episodes", SPEC))
    rng = np.random.default_rng(5)
    for _ in range(3):
        memory.add_episode(trajectory(rng, False))
    restarted = ReplayMemory(SPEC, reward_fn, ReplayConfig())
    restarted.attach_log(EpisodeLog(path + ".episodes", SPEC))
    assert restarted.recover(path) == (None, 3)
    np.testing.assert_array_equal(restarted.buffer.o[:3], memory.buffer.o[:3])


def test_episode_keys_survive_a_crash_in_the_snapshot_and_the_log(tmp_path):
    """What a restarted replay node rebuilds its duplicate filter from: the snapshot's extra
    state and the keys logged after it (a torn key line is skipped)."""
    from cdp_core.episode_log import EpisodeLog

    path = str(tmp_path / "replay.npz")
    memory = ReplayMemory(SPEC, reward_fn, ReplayConfig())
    memory.attach_log(EpisodeLog(path + ".episodes", SPEC))
    rng = np.random.default_rng(6)
    for sequence in range(3):
        memory.add_episode(trajectory(rng, False), ("env_node_0", 11, sequence))
    memory.save(path, epoch=0, extra_state=lambda: {"admission": [["env_node_0", 11, 3, []]]})
    memory.add_episode(trajectory(rng, False), ("env_node_1", 12, 0))
    memory.add_episode(trajectory(rng, False))  # no key (e.g. a test's own episode)
    memory.add_episode(trajectory(rng, False), ("env_node_1", 12, 1))
    with open(memory.log.keys_path(memory.log.segment), "a") as f:
        f.write('[6, "env_no')  # torn by a crash
    restarted = ReplayMemory(SPEC, reward_fn, ReplayConfig())
    restarted.attach_log(EpisodeLog(path + ".episodes", SPEC))
    meta, logged = restarted.recover(path)
    assert meta["extra"] == {"admission": [["env_node_0", 11, 3, []]]} and logged == 3
    assert restarted.log.keys()[-2:] == [(3, "env_node_1", 12, 0), (5, "env_node_1", 12, 1)]
    # The recovery re-logged its episodes with their keys: a second crash keeps them.
    restarted.save(path, epoch=1, extra_state=lambda: {})
    assert restarted.log.keys() == []  # the old segments and their keys are gone
    fresh = EpisodeLog(path + ".episodes", SPEC, fresh=True)  # a new run: nothing carried
    assert fresh.keys() == [] and fresh.records() == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["replay.npz"]  # no empty segment


def test_the_refit_runs_on_a_thread_of_its_own_at_the_configured_niceness():
    """A raised nice value holds for the refit's thread only (Linux's nice is per thread),
    and an error in the refit reaches the caller."""
    import os
    import threading

    from cdp_core.replay import LowPriorityWorker

    worker = LowPriorityWorker(5)
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert worker.run(lambda: os.getpriority(os.PRIO_PROCESS,
                                             threading.get_native_id())) == min(19, mine + 5)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine
    with pytest.raises(ZeroDivisionError):
        worker.run(lambda: 1 / 0)
    assert worker.run(lambda x: x + 1, 1) == 2  # still serving after an error
    with pytest.raises(ValueError, match="refit_niceness"):
        ReplayConfig(refit_niceness=20)


def test_episode_log_records_a_full_disk_refused_are_written_in_order_once_there_is_room(
        tmp_path):
    """The log on a 1 MB tmpfs, filled: each append raises, the memory stores the episode and
    the log keeps its record; once there is room the next append writes them all, in order,
    keys too, and a restarted memory recovers every episode (the old log lost them)."""
    import errno
    import os

    from cdp_core.episode_log import EpisodeLog

    disk = tmp_path / "disk"
    with tmpfs(disk, 1):
        path = str(disk / "replay.npz")
        memory = ReplayMemory(SPEC, reward_fn, ReplayConfig())
        memory.attach_log(EpisodeLog(path + ".episodes", SPEC))
        rng = np.random.default_rng(7)
        memory.add_episode(trajectory(rng, False), ("env_node_0", 1, 0))
        fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT)
        try:  # every block, the log segment's partly used last one included
            for chunk in (1 << 16, 1 << 12, 1 << 9, 1):
                try:
                    while True:
                        os.write(fd, bytes(chunk))
                except OSError as err:
                    assert err.errno == errno.ENOSPC
        finally:
            os.close(fd)
        refused = 0
        for sequence in range(1, 40):  # records of about 500 bytes: the last page fills
            try:
                memory.add_episode(trajectory(rng, True), ("env_node_0", 1, sequence))
            except OSError as err:
                assert err.errno == errno.ENOSPC
                refused += 1
        assert refused and len(memory.log.pending) == refused
        assert memory.buffer.stored_total == 40  # stored and served all the same
        os.remove(disk / "filler")
        memory.add_episode(trajectory(rng, False), ("env_node_0", 1, 40))
        assert memory.log.pending == []
        restarted = ReplayMemory(SPEC, reward_fn, ReplayConfig())
        restarted.attach_log(EpisodeLog(path + ".episodes", SPEC))
        assert restarted.recover(path) == (None, 41)
        for key in ("o", "ag", "g", "u", "success"):
            np.testing.assert_array_equal(getattr(restarted.buffer, key)[:41],
                                          getattr(memory.buffer, key)[:41])
        assert [k[3] for k in restarted.log.keys()][:41] == list(range(41))
        memory.log.close()
        restarted.log.close()
        assert not [p.name for p in disk.iterdir() if p.stat().st_size == 0]
