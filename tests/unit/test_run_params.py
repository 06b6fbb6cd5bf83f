"""The run script's config reader (cdp_tools.run_params), which the suite also uses."""
import os

import pytest
import yaml

from cdp_tools.run_params import ConfigError, load_config, main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PUSH = os.path.join(ROOT, "config", "FetchPush-v4.yaml")
CDP = os.path.join(ROOT, "config", "methods", "cdp.yaml")
PER = os.path.join(ROOT, "config", "methods", "per.yaml")


def test_overrides_reach_their_sections():
    cfg = load_config(PUSH, ["learner_node.n_cycles=3", "all.seed=7", "run.workers=3",
                             "env_node.n_envs=4"])
    assert cfg.learner("n_cycles") == 3
    assert cfg.shared["seed"] == 7
    assert cfg.episodes_per_cycle == 12
    assert cfg.env_steps_per_epoch() == 3 * 12 * 50  # Fetch horizon from the registry


def test_hand_horizon_comes_from_the_task():
    cfg = load_config(os.path.join(ROOT, "config", "paper", "HandManipulatePen-v1.yaml"))
    assert cfg.env_steps_per_epoch() == int(cfg.learner("n_cycles")) * cfg.episodes_per_cycle * 100


@pytest.mark.parametrize("bad", ["learner_node.n_cycles", "nobody.x=1", "=3"])
def test_bad_override_is_refused(bad):
    with pytest.raises(ConfigError):
        load_config(PUSH, [bad])


def test_param_files_follow_the_worker_count(tmp_path):
    assert main([PUSH, str(tmp_path), "--workers", "3", "--set", "all.seed=5"]) == 0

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


def test_configs_layer_the_later_wins(tmp_path):
    cfg = load_config([PUSH, CDP], ["replay_node.rank_exponent=0.5"])
    assert cfg.nodes["replay_node"]["replay_method"] == "cdp"
    assert cfg.nodes["replay_node"]["capacity_transitions"] == 1_000_000  # from the base
    assert cfg.nodes["replay_node"]["rank_exponent"] == 0.5
    assert main([PUSH, PER, str(tmp_path)]) == 0
    replay = yaml.safe_load((tmp_path / "params" / "replay_node.yaml").read_text())
    params = replay["replay_node"]["ros__parameters"]
    # PER's beta reaches 1 at the run's end: 15 epochs x 50 cycles x 40 batches.
    assert params["replay_method"] == "per" and params["per_beta_steps"] == 15 * 50 * 40
    merged = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert merged["replay_node"]["ros__parameters"]["replay_method"] == "per"
    assert merged["/**"]["ros__parameters"]["env_id"] == "FetchPush-v4"


def test_a_layer_with_an_unknown_section_or_no_task_is_refused(tmp_path):
    typo = tmp_path / "typo.yaml"
    typo.write_text("replay_nodes:\n  ros__parameters:\n    replay_method: cdp\n")
    with pytest.raises(ConfigError, match="unknown sections"):
        load_config([PUSH, str(typo)])
    with pytest.raises(ConfigError, match="names no task"):
        load_config([CDP])


TASK_CONFIGS = sorted(
    os.path.join(folder, name)
    for folder in (os.path.join(ROOT, "config"), os.path.join(ROOT, "config", "paper"))
    for name in os.listdir(folder) if name.endswith(".yaml"))


@pytest.mark.parametrize("path", TASK_CONFIGS, ids=os.path.basename)
def test_every_task_config_loads_with_every_method_and_names_its_task(path):
    for method in ((), (CDP,), (PER,), (os.path.join(ROOT, "config", "methods", "ddpg.yaml"),)):
        cfg = load_config([path, *method])
        assert cfg.shared["env_id"] == os.path.basename(path)[:-len(".yaml")]
        assert cfg.episodes_per_cycle > 0 and cfg.learner("test_episodes") >= 10
