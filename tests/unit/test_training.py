import math

import pytest

from cdp_core.training import CsvLog, CycleGate, EpochRecord, read_csv
from conftest import tmpfs


def test_cycle_gate_keeps_the_update_to_data_ratio():
    gate = CycleGate(episodes_per_cycle=16)
    assert not gate.ready(0, 15) and gate.ready(0, 16)
    assert not gate.ready(3, 63) and gate.ready(3, 64)
    with pytest.raises(ValueError):
        CycleGate(0)


def record(epoch, success):
    return EpochRecord(epoch=epoch, test_success_rate=success, test_episodes=10, critic_loss=0.1,
                       actor_loss=0.2, mean_q=-3.0, episodes=32 * (epoch + 1),
                       env_steps=1600 * (epoch + 1), updates=40, epoch_time_s=1.5,
                       wall_time_s=1.5 * (epoch + 1), buffer_episodes=32, policy_version=50)


def test_csv_appends_and_resumes(tmp_path):
    path = str(tmp_path / "run" / "progress.csv")
    CsvLog(path).append(record(0, 0.5))
    CsvLog(path, start_epoch=1).append(record(1, math.nan))  # resumed: no second header
    rows = read_csv(path)
    assert [r["epoch"] for r in rows] == [0, 1]
    assert rows[0]["test_success_rate"] == 0.5 and math.isnan(rows[1]["test_success_rate"])
    assert "n/a" in record(1, math.nan).progress_line()


def test_csv_resume_drops_epochs_after_the_checkpoint(tmp_path):
    path = str(tmp_path / "progress.csv")
    log = CsvLog(path)
    for epoch in range(4):
        log.append(record(epoch, 0.1 * epoch))
    # The checkpoint was of epoch 1 (a crash came after epochs 2 and 3 were logged).
    CsvLog(path, start_epoch=2).append(record(2, 0.9))
    rows = read_csv(path)
    assert [r["epoch"] for r in rows] == [0, 1, 2]
    assert rows[2]["test_success_rate"] == 0.9


def test_csv_resume_of_a_file_with_older_columns(tmp_path):
    """A run started before test_s existed resumes into today's columns, NaN where unknown."""
    path = str(tmp_path / "progress.csv")
    old_columns = [c for c in EpochRecord.columns() if c != "test_s"]
    CsvLog(path).append(record(0, 0.5))
    CsvLog(path, start_epoch=1).append(record(1, 0.6))
    rows = read_csv(path)
    with open(path, "w") as f:  # as the older code wrote it
        f.write(",".join(old_columns) + "\n")
        for row in rows:
            f.write(",".join(repr(row[c]) for c in old_columns) + "\n")
    CsvLog(path, start_epoch=2).append(record(2, 0.7))
    rows = read_csv(path)
    assert [r["epoch"] for r in rows] == [0, 1, 2]
    assert [r["test_success_rate"] for r in rows] == [0.5, 0.6, 0.7]
    assert math.isnan(rows[0]["test_s"]) and math.isnan(rows[1]["test_s"])
    assert rows[2]["test_s"] == 0.0 and rows[1]["env_steps"] == 3200


def test_csv_of_a_fresh_run_refuses_an_existing_run(tmp_path):
    path = str(tmp_path / "progress.csv")
    CsvLog(path).append(record(0, 0.5))
    before = open(path).read()
    with pytest.raises(FileExistsError, match="1 epochs"):
        CsvLog(path)
    assert open(path).read() == before
    CsvLog(str(tmp_path / "empty.csv"))
    CsvLog(str(tmp_path / "empty.csv"))  # a header alone is no run: fine


def test_density_td_correlation_per_trajectory():
    import numpy as np

    from cdp_core.training import DensityTdCorrelation

    corr = DensityTdCorrelation()
    assert math.isnan(corr.pearson())
    rng = np.random.default_rng(0)
    comp = rng.random(50)
    for _ in range(20):  # batches hitting slots repeatedly; TD grows with the density
        slots = rng.integers(0, 50, 64)
        corr.add(slots, 2.0 * comp[slots] + 0.01 * rng.normal(size=64), comp[slots])
    corr.add(np.array([120]), np.array([1.0]), np.array([0.5]))  # grows the arrays
    assert corr.pearson() > 0.95
    # Exact per-trajectory means with repeated slots, against a plain loop.
    exact = DensityTdCorrelation()
    slots, td = np.array([3, 1, 3, 3, 0, 1]), np.array([1.0, -2.0, 3.0, -5.0, 4.0, 6.0])
    exact.add(slots, td, np.array([0.3, 0.1, 0.3, 0.3, 0.0, 0.1]))
    means = {k: np.mean([abs(t) for s, t in zip(slots, td) if s == k]) for k in (0, 1, 3)}
    np.testing.assert_allclose(exact.td_sum[[0, 1, 3]] / exact.count[[0, 1, 3]],
                               [means[0], means[1], means[3]])
    anti = DensityTdCorrelation()
    anti.add(np.arange(10), np.arange(10.0)[::-1], np.arange(10.0))
    assert anti.pearson() == pytest.approx(-1.0)


def test_lost_episode_stall_needs_silence_and_every_recent_env_node_waiting():
    from cdp_core.training import LostEpisodeStall

    stall = LostEpisodeStall(after_s=10, report_max_age_s=5)
    stall.arrived(0.0)
    stall.env_report("/env_node_0", 8.0, True, 3)
    assert not stall.stalled(9.0, 3, waiting_since=0.0)        # not silent long enough
    assert stall.stalled(11.0, 3, waiting_since=0.0)
    assert not stall.stalled(11.0, 3, waiting_since=5.0)       # this wait began 6 s ago
    assert not stall.stalled(11.0, 4, waiting_since=0.0)       # it has not got version 4 yet
    stall.env_report("/env_node_1", 10.5, False, 3)            # another one still collects
    assert not stall.stalled(11.0, 3, waiting_since=0.0)
    # Reports older than 5 s (a node gone) do not count; no recent report: no stall.
    assert stall.stalled(15.7, 3, waiting_since=0.0) is False  # env_node_1's is 5.2 s old, env_node_0's 7.7
    stall.env_report("/env_node_0", 15.0, True, 3)
    assert stall.stalled(15.7, 3, waiting_since=0.0)
    assert not LostEpisodeStall(after_s=0).stalled(1e9, 0, 0.0)  # 0: off


# ---- checkpoints on a full disk ------------------------------------------------------------

@pytest.fixture
def small_disk(tmp_path):
    """A 2 MB tmpfs (mounting one needs root: skipped otherwise)."""
    with tmpfs(tmp_path / "disk", 2) as mount:
        yield mount


def test_a_checkpoint_write_on_a_full_disk_raises_enospc_and_keeps_the_last_one(small_disk):
    import errno

    import torch

    from cdp_core.training import checkpoint_epoch, save_checkpoint_file, write_failure

    path = str(small_disk / "checkpoints" / "latest.pt")
    assert checkpoint_epoch(path) is None
    filler = small_disk / "filler"
    filler.write_bytes(bytes(1_000_000))
    save_checkpoint_file({"epoch": 0, "w": torch.zeros(100_000)}, path)  # 0.4 MB: fits
    with pytest.raises(OSError) as failed:  # 1.2 MB beside 1.4 MB on 2 MiB does not fit
        save_checkpoint_file({"epoch": 1, "w": torch.ones(300_000)}, path)
    err = failed.value
    assert err.errno == errno.ENOSPC and "No space left on device" in str(err), str(err)
    assert "the checkpoint needs 1.2 MB" in str(err), str(err)
    assert write_failure(err).startswith("disk full: [Errno 28] No space left on device")
    assert sorted(p.name for p in (small_disk / "checkpoints").iterdir()) == ["latest.pt"]
    assert checkpoint_epoch(path) == 0  # the last one written whole, intact
    state = torch.load(path, weights_only=True)
    assert state["epoch"] == 0 and torch.equal(state["w"], torch.zeros(100_000))
    filler.unlink()  # room again: the next write succeeds
    save_checkpoint_file({"epoch": 2, "w": torch.ones(300_000)}, path)
    assert checkpoint_epoch(path) == 2
    assert sorted(p.name for p in (small_disk / "checkpoints").iterdir()) == ["latest.pt"]


def test_write_failure_names_the_cause():
    import errno

    from cdp_core.training import write_failure

    assert write_failure(OSError(errno.EROFS, "Read-only file system", "/x")) == (
        "read-only file system: [Errno 30] Read-only file system: '/x'")
    assert write_failure(OSError(errno.ENOTDIR, "Not a directory")) == (
        "[Errno 20] Not a directory")


def test_the_run_clock_says_what_is_left_from_measured_rates():
    from cdp_core.training import RunClock, duration

    clock = RunClock(n_epochs=4, n_cycles=10, window=3)
    assert all(math.isnan(v) for v in clock.left(0, 0))
    for seconds in (100.0, 2.0, 4.0, 6.0):  # only the last 3 cycles count: 4 s a cycle
        clock.cycle_done(seconds)
    clock.test_done(5.0)
    epoch_left, run_left = clock.left(1, 4)  # epoch 1 of 0-3, 4 of 10 cycles done
    assert epoch_left == 6 * 4.0 + 5.0
    assert run_left == epoch_left + 2 * (10 * 4.0 + 5.0)
    assert clock.left(3, 10) == (5.0, 5.0)  # the last epoch's test is all that is left
    assert [duration(s) for s in (math.nan, 42.4, 750, 4 * 3600)] == ["?", "42 s", "12 min",
                                                                     "4.0 h"]


def test_epoch_stats_carries_every_column_of_the_csv():
    from cdp_msgs.msg import EpochStats

    from cdp_core.training import EpochRecord

    fields = EpochStats.get_fields_and_field_types()
    assert set(EpochRecord.columns()) <= set(fields), set(EpochRecord.columns()) - set(fields)
    assert {"n_epochs", "run_eta_s"} <= set(fields)
