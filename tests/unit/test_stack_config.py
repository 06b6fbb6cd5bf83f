"""cdp_core.stack.StackConfig: one description of a run, every node's parameters derived from
it once, and the run script's params files (cdp_tools.run_params) written from it."""
import os

import pytest
import yaml

from cdp_core.config import EnvNodeConfig
from cdp_core.local import LocalStack
from cdp_core.stack import ConfigError, StackConfig, env_seed, section_params, seed_of_tester
from cdp_tools.run_params import main, read_node_params

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PUSH = os.path.join(ROOT, "config", "FetchPush-v4.yaml")
REACH = os.path.join(ROOT, "config", "FetchReach-v4.yaml")
CDP = os.path.join(ROOT, "config", "methods", "cdp.yaml")
PER = os.path.join(ROOT, "config", "methods", "per.yaml")


def params_of(run_dir, node):
    return read_node_params(str(run_dir), node)


def test_overrides_reach_their_sections():
    cfg = StackConfig.load(PUSH, ["learner_node.n_cycles=3", "all.seed=7", "run.workers=3",
                                  "env_node.n_envs=4"])
    assert cfg.trainer.n_cycles == 3 and cfg.shared.seed == 7 and cfg.workers == 3
    assert cfg.episodes_per_cycle == 12
    assert cfg.env_steps_per_epoch() == 3 * 12 * 50  # Fetch horizon from the registry


def test_hand_horizon_comes_from_the_task():
    cfg = StackConfig.load(os.path.join(ROOT, "config", "paper", "HandManipulatePen-v1.yaml"))
    assert cfg.env_steps_per_epoch() == cfg.trainer.n_cycles * cfg.episodes_per_cycle * 100


def test_a_shared_value_set_once_reaches_every_node_and_the_local_stack(tmp_path):
    """replay_k is written in one place (the /** section) and is what every node and the
    in-process LocalStack use; the replay node's batches and the learner's normalizer
    statistics relabel with the same probability."""
    assert main([PUSH, str(tmp_path), "--set", "all.replay_k=8"]) == 0
    nodes = ["replay_node", "learner_node", "env_node_0", "env_node_1"]
    assert sorted(p.name[:-5] for p in (tmp_path / "params").iterdir()) == sorted(nodes)
    assert params_of(tmp_path, "replay_node")["replay_k"] == 8
    assert params_of(tmp_path, "learner_node")["replay_k"] == 8
    cfg = StackConfig.load([REACH], ["all.replay_k=8"], run_dir=str(tmp_path / "local"))
    assert cfg.shared.replay_k == 8
    stack = LocalStack(cfg)
    try:
        trainer = stack.trainer(__import__("logging").getLogger("t"))
        assert stack.memory.future_p == trainer.future_p == pytest.approx(8 / 9)
        trainer.close()
    finally:
        stack.close()


@pytest.mark.parametrize("override, reason", [
    ("replay_node.replay_k=8", "shared by every node"),
    ("learner_node.replay_strategy=none", "shared by every node"),
    ("env_node.seed=3", "shared by every node"),
    ("learner_node.batchsize=256", "did you mean batch_size?"),
    ("replay_node.density.n_component=2", "did you mean density.n_components?"),
    ("learner_node.episodes_per_cycle=4", "derived, not set"),
    ("env_node.test_rollouts=4", "derived, not set"),
    ("learner_node.max_action=2.0", "not a parameter"),
    ("all.batch_size=256", "learner_node's, set it in that section"),
    ("learner_node.batch_size=-1", "batch_size must be >= 1"),
    ("learner_node.batch_size=many", "must be an integer, not 'many'"),
    ("learner_node.batch_size=2.5", "must be an integer"),
    ("learner_node.tensorboard=2", "must be true or false"),
    ("env_node.random_eps=1.5", "random_eps in [0, 1]"),
    ("replay_node.replay_method=best", "unknown replay_method 'best'"),
    ("replay_node.density.n_components=0", "n_components must be >= 1"),
    ("all.replay_strategy=past", "replay_strategy must be one of"),
    ("all.env_id=CartPole-v1", "CartPole-v1 is not a goal env"),
    ("env_node.task.env_kwargs='[1]'", "env_kwargs must be a JSON object"),
    ("env_node.task.env_kwargs={no_such_kwarg: 1}", "cannot make FetchPush-v4 with env_kwargs"),
    ("run.worker=2", "did you mean workers?"),
    ("run.workers=0", "must be >= 1, not 0"),
    ("nobody.x=1", "NODE.PARAM=VALUE"),
    ("learner_node.n_cycles", "NODE.PARAM=VALUE"),
])
def test_a_bad_value_or_key_is_refused_before_any_node_starts(override, reason, tmp_path, capsys):
    with pytest.raises(ConfigError, match=__import__("re").escape(reason)):
        StackConfig.load(PUSH, [override])
    assert main([PUSH, str(tmp_path / "run"), "--set", override]) == 2
    assert reason in capsys.readouterr().err
    assert not (tmp_path / "run" / "params").exists()  # nothing written, nothing started


def test_a_file_with_an_unknown_key_names_the_file_and_the_closest_key(tmp_path):
    typo = tmp_path / "typo.yaml"
    typo.write_text("learner_node:\n  ros__parameters:\n    n_cylces: 3\n")
    with pytest.raises(ConfigError, match=r"learner_node.n_cylces \(.*typo.yaml\) \(did you "
                                          r"mean n_cycles\?\)"):
        StackConfig.load([PUSH, str(typo)])
    section = tmp_path / "section.yaml"
    section.write_text("replay_nodes:\n  ros__parameters:\n    replay_method: cdp\n")
    with pytest.raises(ConfigError, match="unknown section 'replay_nodes' .did you mean replay_node"):
        StackConfig.load([PUSH, str(section)])
    with pytest.raises(ConfigError, match="names no task"):
        StackConfig.load([CDP])


def test_param_files_follow_the_worker_count(tmp_path):
    assert main([PUSH, str(tmp_path), "--workers", "3", "--set", "all.seed=5"]) == 0
    names = sorted(p.name for p in (tmp_path / "params").iterdir())
    assert names == ["env_node_0.yaml", "env_node_1.yaml", "env_node_2.yaml",
                     "learner_node.yaml", "replay_node.yaml"]
    learner = params_of(tmp_path, "learner_node")
    assert learner["episodes_per_cycle"] == 3 * 8 and learner["seed"] == 5
    assert learner["run_dir"] == str(tmp_path)
    assert [params_of(tmp_path, f"env_node_{i}")["seed"] for i in range(3)] == [1005, 2005, 3005]
    assert params_of(tmp_path, "env_node_2")["test_rollouts"] == 34  # ceil(100 / 3)
    replay = params_of(tmp_path, "replay_node")
    assert replay["checkpoint_path"] == str(tmp_path / "checkpoints" / "replay.npz")
    assert main([PUSH, str(tmp_path), "--workers", "0"]) == 2


def test_every_node_gets_every_parameter_it_declares(tmp_path):
    """The params files hold each declared parameter (derived ones included), so a node's
    own defaults never decide a run."""
    assert main([PUSH, CDP, str(tmp_path)]) == 0
    assert set(params_of(tmp_path, "env_node_0")) == set(section_params("env_node"))
    assert set(params_of(tmp_path, "replay_node")) == set(section_params("replay_node"))
    assert set(params_of(tmp_path, "learner_node")) == set(section_params("learner_node")) - {
        "max_action"}


def test_seeds_derive_in_one_place():
    assert env_seed(0, 0) == 1000 and env_seed(7, 1) == 2007
    assert env_seed(7, 1, restarts=2) == 2007 + 2 * 7919
    assert seed_of_tester(1000) == 1000 + 1_000_003
    cfg = StackConfig.load(PUSH, ["all.seed=3"])
    assert [cfg.env_seed(i) for i in range(cfg.workers)] == [1003, 2003]
    assert cfg.shared.seed == 3


def test_configs_layer_the_later_wins(tmp_path):
    cfg = StackConfig.load([PUSH, CDP], ["replay_node.rank_exponent=0.5"])
    assert cfg.replay.replay_method == "cdp"
    assert cfg.replay.capacity_transitions == 1_000_000  # from the base
    assert cfg.replay.rank_exponent == 0.5
    assert main([PUSH, PER, str(tmp_path)]) == 0
    params = params_of(tmp_path, "replay_node")
    # PER's beta reaches 1 at the run's end: 15 epochs x 50 cycles x 40 batches.
    assert params["replay_method"] == "per" and params["per_beta_steps"] == 15 * 50 * 40
    merged = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert merged["replay_node"]["ros__parameters"]["replay_method"] == "per"
    assert merged["/**"]["ros__parameters"]["env_id"] == "FetchPush-v4"


def test_a_shared_value_is_a_field_of_shared_config_alone(tmp_path):
    """No node's config holds a copy of a shared value (the env node's seed is its own, derived
    from the run's); each node's parameters take them from the /** values."""
    from dataclasses import fields

    from cdp_core.config import ENV_NODE_SHARED, SharedConfig
    from cdp_core.stack import SECTIONS

    shared = {f.name for f in fields(SharedConfig)}
    for classes in SECTIONS.values():
        for cls in classes:
            copies = {f.name for f in fields(cls)} & shared
            assert copies == ({"seed"} if cls is EnvNodeConfig else set()), (cls, copies)
    params = StackConfig.load([PUSH], ["all.seed=3"]).node_params()
    for node in ("replay_node", "learner_node"):
        assert {k: params[node][k] for k in shared} == {
            "env_id": "FetchPush-v4", "seed": 3, "replay_strategy": "future", "replay_k": 4,
            "outlier_threshold": 6.0, "preload": ""}, node
    assert set(params["env_node_0"]) & shared == {*ENV_NODE_SHARED, "seed"}
    assert params["env_node_0"]["seed"] == 1003


TASK_CONFIGS = sorted(
    os.path.join(folder, name)
    for folder in (os.path.join(ROOT, "config"), os.path.join(ROOT, "config", "paper"))
    for name in os.listdir(folder) if name.endswith(".yaml"))


@pytest.mark.parametrize("path", TASK_CONFIGS, ids=os.path.basename)
def test_every_task_config_loads_with_every_method_and_names_its_task(path):
    for method in ((), (CDP,), (PER,), (os.path.join(ROOT, "config", "methods", "ddpg.yaml"),)):
        cfg = StackConfig.load([path, *method])
        assert cfg.shared.env_id == os.path.basename(path)[:-len(".yaml")]
        assert cfg.episodes_per_cycle > 0 and cfg.trainer.test_episodes >= 10


def test_preload_is_shared_checked_and_made_absolute(tmp_path, monkeypatch):
    from cdp_core.bag import BagWriter

    bag = tmp_path / "demos"
    writer = BagWriter(str(bag))
    writer.add_topic("/episodes", "cdp_msgs/msg/Episode", "string source\n")
    writer.close()
    monkeypatch.chdir(tmp_path)
    cfg = StackConfig.load([REACH], ["all.preload=demos"], check_task=False)
    params = cfg.node_params()
    assert params["replay_node"]["preload"] == params["learner_node"]["preload"] == str(bag)
    assert "preload" not in params["env_node_0"]
    listed = StackConfig.load([REACH], ["all.preload=[demos, demos]"], check_task=False)
    assert listed.node_params()["replay_node"]["preload"] == f"{bag},{bag}"  # a YAML list
    with pytest.raises(ConfigError, match=r"env_id .* must be a string"):  # lists: bags only
        StackConfig.load([REACH], ["all.env_id=[FetchReach-v4]"], check_task=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match=r"preload.*empty is not a bag"):
        StackConfig.load([REACH], ["all.preload=demos,empty"], check_task=False)
    with pytest.raises(ConfigError, match="shared by every node"):
        StackConfig.load([REACH], ["replay_node.preload=demos"], check_task=False)
    other = tmp_path / "other"
    writer = BagWriter(str(other))
    writer.add_topic("/chatter", "std_msgs/msg/String", "string data\n")
    writer.close()
    with pytest.raises(ConfigError, match="holds no cdp_msgs/msg/Episode topic"):
        StackConfig.load([REACH], ["all.preload=other"], check_task=False)
