"""The Trainer, the one training loop, run in one process (no ROS) on FetchReach-v4: it
learns as the nodes do, resumes, and runs each replay method's feedback path."""
import contextlib
import logging
import math
import os

import numpy as np
import pytest

from cdp_core.training import DensityTdCorrelation, read_csv
from conftest import fill_disk, reach_stack, tmpfs

TASK = "FetchReach-v4"
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
LOG = logging.getLogger("test_trainer")


@contextlib.contextmanager
def trainer_of(tmp_path, method="uniform", **overrides):
    """(the Trainer of reach_stack(tmp_path, method, **overrides), its LocalStack), both
    closed on leaving."""
    stack = reach_stack(tmp_path, method, **overrides)
    try:
        trainer = stack.trainer(LOG)
        try:
            yield trainer, stack
        finally:
            trainer.close()
    finally:
        stack.close()


def train(tmp_path, method="uniform", **overrides):
    """trainer_of's pair after a whole run."""
    with trainer_of(tmp_path, method, **overrides) as (trainer, stack):
        trainer.run()
    return trainer, stack


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_trainer_learns_fetch_reach_in_process_and_resumes(tmp_path):
    trainer, stack = train(tmp_path, stop_success=0.9)
    rows = read_csv(tmp_path / "progress.csv")
    # As through the nodes (tests/integration/test_stack.py): >= 90% within 3 epochs.
    assert rows[-1]["test_success_rate"] >= 0.9, [r["test_success_rate"] for r in rows]
    assert [r["episodes"] for r in rows] == [20 * (e + 1) for e in range(len(rows))]
    assert rows[-1]["updates"] == 200 * len(rows)
    assert rows[-1]["policy_version"] == 10 * len(rows)
    # Testing is timed apart from training, and inside the epoch's time.
    assert all(0 < r["test_s"] < r["epoch_time_s"] - r["train_s"] for r in rows), rows
    assert (tmp_path / "checkpoints" / "latest.pt").exists()

    with trainer_of(tmp_path, resume=True, n_epochs=len(rows) + 1) as (resumed, stack):
        assert resumed.start_epoch == len(rows) and resumed.version == 10 * len(rows)
        resumed.run()
    after = read_csv(tmp_path / "progress.csv")
    assert [r["epoch"] for r in after] == list(range(len(rows) + 1))
    assert after[-1]["episodes"] == rows[-1]["episodes"] + 20
    assert after[-1]["test_success_rate"] >= 0.7  # restored, not restarted from scratch


@pytest.mark.parametrize("method", ["cdp", "per"])
def test_trainer_runs_each_methods_feedback(tmp_path, method, monkeypatch):
    drawn = []  # the complementary densities of the trajectories each batch drew
    add = DensityTdCorrelation.add
    monkeypatch.setattr(DensityTdCorrelation, "add", lambda self, slots, td, comp: (
        drawn.append(np.asarray(comp).copy()), add(self, slots, td, comp)))
    trainer, stack = train(tmp_path, method, n_epochs=2, n_cycles=4, n_batches=10)
    rows = read_csv(tmp_path / "progress.csv")
    if method == "cdp":
        # Refit at the end of epoch 0; epoch 1 trains on complementary densities.
        assert math.isnan(rows[0]["density_td_correlation"])
        sampler = stack.memory.sampler
        assert rows[0]["refit_time_s"] > 0 and sampler.log_normalizer is not None
        # With 8 trajectories of 153 dimensions the complementary densities drawn may all
        # tie at 1.0 (density.complementary_density): the correlation is then undefined,
        # while the ranks, broken by log density, still differ.
        assert len(drawn) == 4 * 10
        tied = np.unique(np.concatenate(drawn)).size == 1
        assert -1 <= rows[1]["density_td_correlation"] <= 1 or tied
        probs = sampler.probabilities()
        assert probs.max() > probs.min() and probs.sum() == pytest.approx(1.0)
    else:
        assert all(r["mean_importance_weight"] < 0.99 for r in rows)
        assert stack.memory.sampler.per.max_priority != 1.0  # the |TD| feedback arrived


def test_a_failed_checkpoint_write_is_logged_and_training_goes_on(tmp_path, caplog):
    (tmp_path / "checkpoints").write_text("a file where the folder should be")
    with trainer_of(tmp_path, n_epochs=2, n_cycles=2, n_batches=5) as (trainer, stack):
        with caplog.at_level(logging.ERROR, logger="test_trainer"):
            trainer.run()
    assert [r["epoch"] for r in read_csv(tmp_path / "progress.csv")] == [0, 1]
    failures = [r.getMessage() for r in caplog.records if "could not write" in r.getMessage()]
    assert len(failures) == 2 and "next epoch tries again" in failures[0]
    (tmp_path / "checkpoints").unlink()  # the disk recovers: the next save succeeds
    trainer.save_checkpoint(2, 0.5)
    assert (tmp_path / "checkpoints" / "latest.pt").exists()


@pytest.mark.parametrize("algorithm", ["td3", "sac"])
@pytest.mark.parametrize("method", ["uniform", "cdp", "per"])
def test_each_replay_method_trains_each_learner_at_an_exact_ratio(tmp_path, method, algorithm):
    # 0.3 updates per env step: 30 after each cycle's 100 steps, so 90 in epoch 0's three
    # cycles; PER's weights and CDP's densities reach the modern learners' losses too.
    trainer, stack = train(tmp_path, method, n_epochs=2, n_cycles=3, algorithm=algorithm,
                           layer_norm=True, updates_per_step=0.3, batch_size=64,
                           target_update_interval=1, polyak=0.995)
    rows = read_csv(tmp_path / "progress.csv")
    assert [r["updates"] for r in rows] == [90, 180]
    assert all(r["sample_gradients_per_step"] == pytest.approx(0.3 * 64) for r in rows)
    assert all(r["learner_cpu_s_per_step"] > 0 and r["learner_gpu_s_per_step"] == 0
               for r in rows)
    assert all(math.isfinite(r["critic_loss"]) and math.isfinite(r["actor_loss"]) for r in rows)
    if method == "per":
        assert all(r["mean_importance_weight"] < 0.99 for r in rows)
        assert stack.memory.sampler.per.max_priority != 1.0
    if method == "cdp":
        assert stack.memory.sampler.log_normalizer is not None  # refitted after epoch 0
        probs = stack.memory.sampler.probabilities()
        assert probs.max() > probs.min()
    assert trainer.agent.snapshot(0).layer_norm  # what the env nodes act with


@pytest.mark.parametrize("ratio, steps_per_cycle, expected", [
    (0.3, 100, [30, 30, 30, 30]), (0.25, 100, [25, 25, 25, 25]),
    (0.015, 100, [1, 2, 1, 2]),  # a ratio below one update per cycle: owed ones carry over
])
def test_updates_per_step_is_exact_over_cycles_and_resumes(tmp_path, ratio, steps_per_cycle,
                                                           expected):
    done = []
    with trainer_of(tmp_path, n_epochs=1, n_cycles=2, updates_per_step=ratio) as (trainer, _):
        for _ in range(4):
            trainer.totals["env_steps"] += steps_per_cycle
            n = trainer.updates_this_cycle()
            trainer.totals["updates"] += n
            done.append(n)
    assert done == expected
    assert sum(done) == math.floor(ratio * 4 * steps_per_cycle + 1e-9)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_mher_learns_fetch_reach_in_process(tmp_path):
    # MHER(lambda) over 3 steps on today's DDPG: FetchReach to 90% within 3 epochs, as the
    # one-step target does.
    with trainer_of(tmp_path, n_step=3, n_step_lambda=0.7, stop_success=0.9) as (trainer, stack):
        assert trainer.agent.config.n_step == 3
        trainer.run()
    rows = read_csv(tmp_path / "progress.csv")
    assert rows[-1]["test_success_rate"] >= 0.9, [r["test_success_rate"] for r in rows]


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["td3", "sac"])
def test_a_modern_learner_learns_fetch_reach_and_resumes_at_its_ratio(tmp_path, algorithm):
    # The recipe of config/learners (LayerNorm, per-update targets) at 0.5 updates per env
    # step, batches of 256: FetchReach to 90% within 3 epochs of 2000 steps, then a resume
    # continues the ratio and the learner's state.
    trainer, stack = train(tmp_path, algorithm=algorithm, layer_norm=True, updates_per_step=0.5,
                           target_update_interval=1, polyak=0.995, stop_success=0.9)
    rows = read_csv(tmp_path / "progress.csv")
    assert rows[-1]["test_success_rate"] >= 0.9, [r["test_success_rate"] for r in rows]
    assert rows[-1]["updates"] == 0.5 * rows[-1]["env_steps"]
    with trainer_of(tmp_path, algorithm=algorithm, layer_norm=True, updates_per_step=0.5,
                    target_update_interval=1, polyak=0.995, resume=True,
                    n_epochs=len(rows) + 1) as (resumed, stack):
        assert resumed.agent.updates == rows[-1]["updates"]
        resumed.run()
    after = read_csv(tmp_path / "progress.csv")
    assert after[-1]["updates"] == 0.5 * after[-1]["env_steps"]
    assert after[-1]["test_success_rate"] >= 0.7


def test_a_full_disk_is_named_and_the_epoch_a_resume_would_start_from(tmp_path, caplog):
    """checkpoints/ on a 16 MB tmpfs (room for latest.pt, its .tmp and best.pt), filled up
    around the checkpoint writes of epochs 0 and 2 only (the CSV lives elsewhere). The
    checkpoint a full disk held back is written after the first cycle that finds room, not
    an epoch later."""
    import torch

    disk = tmp_path / "checkpoints"
    with tmpfs(disk, 16):
        reports = {}  # epoch -> checkpoint_report() after its write
        before = {}  # epoch -> checkpoint_report() before its write
        with trainer_of(tmp_path, n_epochs=4, n_cycles=2, n_batches=5) as (trainer, _):
            save = trainer.save_checkpoint

            def save_on_a_full_disk(epoch, success):
                before[epoch] = trainer.checkpoint_report()
                if epoch in (0, 2):
                    fill_disk(disk)
                try:
                    save(epoch, success)
                finally:
                    if (disk / "filler").exists():
                        (disk / "filler").unlink()  # space again
                reports[epoch] = trainer.checkpoint_report()

            trainer.save_checkpoint = save_on_a_full_disk
            with caplog.at_level(logging.INFO, logger="test_trainer"):
                trainer.run()
        errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
        assert len(errors) == 2, errors
        for message in errors:
            assert "disk full: [Errno 28] No space left on device" in message, message
            assert "could not write the checkpoint" in message, message
            assert "next epoch tries again" in message, message
        assert errors[0].startswith("epoch 0:"), errors[0]
        assert "no checkpoint: a resume would start from scratch" in errors[0], errors[0]
        assert errors[1].startswith("epoch 2:"), errors[1]
        assert "a resume would start from epoch 2 (latest.pt holds epoch 1)" in errors[1], errors[1]
        assert reports[0].startswith(
            "behind: no checkpoint, training is at epoch 0 (disk full: "), reports
        assert reports[1] == "current: latest.pt holds epoch 1", reports
        assert reports[2].startswith(
            "behind: latest.pt holds epoch 1, training is at epoch 2 (disk full: [Errno 28] "
            "No space left on device"), reports
        assert reports[3] == "current: latest.pt holds epoch 3", reports
        # Written after epoch 1's (3's) first cycle, once there was room again.
        infos = [r.getMessage() for r in caplog.records if "current again" in r.getMessage()]
        assert [m.split(":")[0] for m in infos] == ["epoch 0", "epoch 2"], infos
        assert before[1] == "current: latest.pt holds epoch 0", before
        assert before[3] == "current: latest.pt holds epoch 2", before
        assert trainer.checkpoint_behind is None
        assert torch.load(disk / "latest.pt", weights_only=True)["epoch"] == 3
        assert not [p.name for p in disk.iterdir() if p.name.endswith(".tmp")]
        assert [r["epoch"] for r in read_csv(tmp_path / "progress.csv")] == [0, 1, 2, 3]


# torch's event writer thread dies of the full disk (its traceback is the fault, not the test's)
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_tensorboard_on_a_full_disk_is_given_up_taken_up_again_and_never_raised(tmp_path,
                                                                                caplog):
    """tensorboard/ on a tmpfs, full from epoch 1 to 6 (the event file's last page takes a
    few epochs' events, 6 epochs' are more than a page): training goes on, the failure is
    said once, a fresh event file takes up the missed epochs once there is room, and close()
    raises nothing (torch's writer fails for good, and close re-raised its error)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = tmp_path / "tensorboard"
    with tmpfs(events, 16):
        with trainer_of(tmp_path, n_epochs=9, n_cycles=1, n_batches=2, test_episodes=2,
                        tensorboard=True) as (trainer, _):
            report = trainer.report

            def report_on_a_full_disk(record):
                if record.epoch == 1:
                    fill_disk(events)
                if record.epoch == 7:
                    (events / "filler").unlink()
                report(record)

            trainer.report = report_on_a_full_disk
            with caplog.at_level(logging.INFO, logger="test_trainer"):
                trainer.run()
            assert trainer.write_faults() == []
        messages = [r.getMessage() for r in caplog.records]
        given_up = [m for m in messages if "TensorBoard events not written" in m]
        assert len(given_up) == 1 and "given up until" in given_up[0], given_up
        assert len([m for m in messages if "TensorBoard events written again" in m]) == 1
        steps = set()
        for name in os.listdir(events):
            if name.startswith("events.out.tfevents"):
                accumulator = EventAccumulator(str(events / name))
                accumulator.Reload()
                if "cdp/test_success_rate" in accumulator.Tags()["scalars"]:
                    steps |= {e.step for e in accumulator.Scalars("cdp/test_success_rate")}
        assert sorted(steps) == [100 * (epoch + 1) for epoch in range(9)], steps
        assert not [n for n in os.listdir(events) if os.path.getsize(events / n) == 0]


def test_results_a_full_disk_held_back_at_the_end_are_written_once_there_is_room(tmp_path,
                                                                                caplog):
    """The disk fills before the last epoch's report: finish_writes names what is missing
    and keeps trying; once there is room it is written (latest.pt holds the last epoch, the
    CSV every row); a disk that stays full is reported, not raised."""
    with tmpfs(tmp_path, 24):
        with trainer_of(tmp_path, n_epochs=3, n_cycles=2, n_batches=5) as (trainer, _):
            report = trainer.report

            def report_on_a_full_disk(record):
                if record.epoch == 2:
                    fill_disk(tmp_path)
                report(record)

            trainer.report = report_on_a_full_disk
            with caplog.at_level(logging.INFO, logger="test_trainer"):
                trainer.run()
                assert not trainer.finish_writes(0.3, poll_s=0.1)  # still full
                faults = trainer.write_faults()
                assert faults[0].startswith("checkpoint behind: latest.pt holds epoch 1, "
                                            "training is at epoch 2 (disk full"), faults
                (tmp_path / "filler").unlink()
                assert trainer.finish_writes(5.0, poll_s=0.1)
            assert trainer.write_faults() == []
            assert trainer.checkpoint_report() == "current: latest.pt holds epoch 2"
        import torch

        assert torch.load(tmp_path / "checkpoints" / "latest.pt",
                          weights_only=True)["epoch"] == 2
        assert [r["epoch"] for r in read_csv(tmp_path / "progress.csv")] == [0, 1, 2]
        left = [n for _, _, names in os.walk(tmp_path) for n in names if n.endswith(".tmp")]
        assert not left, left
