"""The run script's config reader (scripts/run_params.py), which the suite also uses."""
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "scripts"))

from run_params import ConfigError, load_config, main  # noqa: E402

PUSH = os.path.join(ROOT, "config", "FetchPush-v4.yaml")


def test_overrides_reach_their_sections():
    cfg = load_config(PUSH, ["learner_node.n_cycles=3", "all.seed=7", "run.workers=3",
                             "env_node.n_envs=4"])
    assert cfg.learner("n_cycles", None) == 3
    assert cfg.shared["seed"] == 7
    assert cfg.episodes_per_cycle == 12
    assert cfg.env_steps_per_epoch() == 3 * 12 * 50  # Fetch horizon from the registry


def test_hand_horizon_comes_from_the_task():
    cfg = load_config(os.path.join(ROOT, "config", "paper", "HandManipulatePen-v1.yaml"))
    assert cfg.env_steps_per_epoch() == int(cfg.learner("n_cycles", 50)) * cfg.episodes_per_cycle * 100


@pytest.mark.parametrize("bad", ["learner_node.n_cycles", "nobody.x=1", "=3"])
def test_bad_override_is_refused(bad):
    with pytest.raises(ConfigError):
        load_config(PUSH, [bad])


def test_param_files_follow_the_worker_count(tmp_path):
    assert main([PUSH, str(tmp_path), "--workers", "3", "--set", "all.seed=5"]) == 0
    import yaml

    names = sorted(p.name for p in (tmp_path / "params").iterdir())
    assert names == ["env_node_0.yaml", "env_node_1.yaml", "env_node_2.yaml",
                     "learner_node.yaml", "replay_node.yaml"]
    learner = yaml.safe_load((tmp_path / "params" / "learner_node.yaml").read_text())
    params = learner["learner_node"]["ros__parameters"]
    assert params["episodes_per_cycle"] == 3 * 8 and params["seed"] == 5
    env2 = yaml.safe_load((tmp_path / "params" / "env_node_2.yaml").read_text())
    assert env2["env_node_2"]["ros__parameters"]["seed"] == 5 + 3000
    replay = yaml.safe_load((tmp_path / "params" / "replay_node.yaml").read_text())
    assert replay["replay_node"]["ros__parameters"]["checkpoint_path"] == str(
        tmp_path / "checkpoints" / "replay.npz")
    assert main([PUSH, str(tmp_path), "--workers", "0"]) == 2
