"""The Trainer, the one training loop, run in one process (no ROS) on FetchReach-v4: it
learns as the nodes do, resumes, and runs each replay method's feedback path."""
import logging
import math

import numpy as np
import pytest

from cdp_core.local import LocalStack
from cdp_core.stack import StackConfig
from cdp_core.training import DensityTdCorrelation, read_csv

TASK = "FetchReach-v4"
LOG = logging.getLogger("test_trainer")


def make(tmp_path, method="uniform", **overrides):
    # The FetchReach configs' shape: 1 env node x 2 envs, 10 cycles x 40 updates of 256.
    learner = {"n_epochs": 3, "n_cycles": 10, "n_batches": 40, "batch_size": 256,
               "test_episodes": 10, "tensorboard": False, **overrides}
    config = StackConfig.from_sections(
        {"/**": {"env_id": TASK}, "env_node": {"n_envs": 2},
         "replay_node": {"replay_method": method}, "learner_node": learner},
        run_dir=str(tmp_path))
    assert config.trainer.episodes_per_cycle == 2  # derived: 1 worker x 2 envs
    stack = LocalStack(config)
    return stack.trainer(LOG), stack


@pytest.mark.timeout(600)
def test_trainer_learns_fetch_reach_in_process_and_resumes(tmp_path):
    trainer, stack = make(tmp_path, stop_success=0.9)
    try:
        trainer.run()
    finally:
        trainer.close()
        stack.close()
    rows = read_csv(tmp_path / "progress.csv")
    # As through the nodes (tests/integration/test_stack.py): >= 90% within 3 epochs.
    assert rows[-1]["test_success_rate"] >= 0.9, [r["test_success_rate"] for r in rows]
    assert [r["episodes"] for r in rows] == [20 * (e + 1) for e in range(len(rows))]
    assert rows[-1]["updates"] == 400 * len(rows)
    assert rows[-1]["policy_version"] == 10 * len(rows)
    # Testing is timed apart from training, and inside the epoch's time.
    assert all(0 < r["test_s"] < r["epoch_time_s"] - r["train_s"] for r in rows), rows
    assert (tmp_path / "checkpoints" / "latest.pt").exists()

    resumed, stack = make(tmp_path, resume=True, n_epochs=len(rows) + 1)
    try:
        assert resumed.start_epoch == len(rows) and resumed.version == 10 * len(rows)
        resumed.run()
    finally:
        resumed.close()
        stack.close()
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
    trainer, stack = make(tmp_path, method, n_epochs=2, n_cycles=4, n_batches=10)
    try:
        trainer.run()
    finally:
        trainer.close()
        stack.close()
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
    trainer, stack = make(tmp_path, n_epochs=2, n_cycles=2, n_batches=5)
    try:
        with caplog.at_level(logging.ERROR, logger="test_trainer"):
            trainer.run()
    finally:
        trainer.close()
        stack.close()
    assert [r["epoch"] for r in read_csv(tmp_path / "progress.csv")] == [0, 1]
    failures = [r.getMessage() for r in caplog.records if "could not write" in r.getMessage()]
    assert len(failures) == 2 and "next epoch tries again" in failures[0]
    (tmp_path / "checkpoints").unlink()  # the disk recovers: the next save succeeds
    trainer.save_checkpoint(2, 0.5)
    assert (tmp_path / "checkpoints" / "latest.pt").exists()
