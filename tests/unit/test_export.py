"""Exported actors (cdp_core.export): ONNX run by onnxruntime and TorchScript give the stack's
own actor's actions to float32 rounding, for every learner and actor shape; the task travels
in the metadata; what cannot be exported is refused with the reason."""
import dataclasses
import math

import numpy as np
import onnxruntime
import pytest
import torch

from cdp_core.agent import Agent
from cdp_core.config import AgentConfig
from cdp_core.export import (TOLERANCE, ExportError, PolicyInfo, check_inputs, checkpoint_info,
                             checkpoint_policy, export_onnx, export_torchscript, load_checkpoint,
                             load_torchscript,
                             max_difference, metadata, onnx_actions, read_onnx_metadata,
                             task_from_metadata)
from cdp_core.policy import NumpyActor
from cdp_core.rewards import GoalReward
from cdp_core.spec import EpisodeSpec, TaskSpec
from cdp_core.training import checkpoint_state, save_checkpoint_file

SPEC = EpisodeSpec("FetchPush-v4", 50, 25, 3, 4, 1.0, 50.0, 50.0)
TASK = TaskSpec(SPEC, GoalReward("distance", 0.05))
HAND = TaskSpec(EpisodeSpec("HandManipulateBlock-v1", 100, 61, 7, 20, 1.0, math.inf, math.inf),
                GoalReward("hand", 0.01, 0.1, True, True, False))

LEARNERS = {
    "ddpg": AgentConfig(hidden_size=64),
    "td3-layernorm": AgentConfig(algorithm="td3", hidden_size=64, layer_norm=True),
    "sac-layernorm": AgentConfig(algorithm="sac", hidden_size=64, layer_norm=True),
    **{f"ddpg-{a}": AgentConfig(hidden_size=32, hidden_layers=2, activation=a)
       for a in ("gelu", "elu", "silu", "tanh")},
}


def trained_agent(config: AgentConfig, spec: EpisodeSpec = SPEC, seed: int = 0) -> Agent:
    """An agent with non-trivial normalizers and weights moved off their initial values."""
    agent = Agent(spec, config, seed=seed)
    rng = np.random.default_rng(seed)
    agent.update_normalizers(rng.normal(3.0, 2.0, (4, 51, spec.obs_dim)).astype(np.float32),
                             rng.normal(-1.0, 0.5, (4, 50, spec.goal_dim)).astype(np.float32))
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(seed)))
    return agent


def info_for(agent: Agent, task: TaskSpec = TASK) -> PolicyInfo:
    return PolicyInfo(task=task, version=17, epoch=4, algorithm=agent.algorithm,
                      test_success=0.75)


@pytest.mark.parametrize("learner", list(LEARNERS))
def test_the_exported_actor_acts_as_the_stacks_actor(learner, tmp_path):
    agent = trained_agent(LEARNERS[learner])
    snapshot = agent.snapshot(17)
    onnx_path, ts_path = str(tmp_path / "policy.onnx"), str(tmp_path / "policy.pt")
    export_onnx(snapshot, info_for(agent), onnx_path)
    export_torchscript(snapshot, info_for(agent), ts_path)
    o, g = check_inputs(snapshot, n=1000, seed=3)
    clipped = np.abs((o - snapshot.obs_mean) / snapshot.obs_std) > snapshot.clip_obs
    assert 0.05 < clipped.mean() < 0.6  # the inputs exercise the clipping, and not only it
    numpy_actions = NumpyActor(snapshot).act(o, g)
    torch_actions = agent.act(o, g)  # the learner's own torch actor, deterministic
    exported = onnx_actions(onnx_path, o, g)
    module, ts_meta = load_torchscript(ts_path)
    with torch.no_grad():
        scripted = module(torch.from_numpy(o), torch.from_numpy(g)).numpy()
    assert ts_meta == metadata(snapshot, info_for(agent))
    assert exported.dtype == np.float32 and exported.shape == (1000, 4)
    assert max_difference(numpy_actions, exported) < TOLERANCE
    assert max_difference(torch_actions, exported) < TOLERANCE
    assert max_difference(numpy_actions, scripted) < TOLERANCE
    assert np.abs(exported).max() <= snapshot.max_action
    assert np.abs(exported).max() > 0.5  # not a constant or saturated-at-zero policy
    # The comparison can fail: a normalizer off by 1% moves actions far beyond the tolerance.
    skewed = dataclasses.replace(snapshot, obs_std=snapshot.obs_std * 1.01)
    assert max_difference(NumpyActor(skewed).act(o, g), exported) > 100 * TOLERANCE
    # Any batch size, one row included.
    assert max_difference(numpy_actions[:1], onnx_actions(onnx_path, o[:1], g[:1])) < TOLERANCE


def test_the_onnx_file_has_the_named_inputs_and_output_and_carries_the_task(tmp_path):
    agent = trained_agent(LEARNERS["td3-layernorm"])
    snapshot = agent.snapshot(17)
    path = str(tmp_path / "policy.onnx")
    export_onnx(snapshot, info_for(agent), path)
    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    inputs = {i.name: (i.type, i.shape[1]) for i in session.get_inputs()}
    assert inputs == {"observation": ("tensor(float)", 25), "desired_goal": ("tensor(float)", 3)}
    (output,) = session.get_outputs()
    assert (output.name, output.type, output.shape[1]) == ("action", "tensor(float)", 4)
    meta = read_onnx_metadata(path)
    # onnxruntime reads the same metadata that the onnx package does (the policy node has
    # only onnxruntime).
    assert dict(session.get_modelmeta().custom_metadata_map) == meta
    assert meta == metadata(snapshot, info_for(agent))
    assert task_from_metadata(meta) == TASK
    assert (meta["policy.algorithm"], meta["policy.version"], meta["policy.epoch"]) == (
        "td3", "17", "4")
    assert meta["policy.layer_sizes"] == "28,64,64,64,4" and meta["policy.layer_norm"] == "true"
    assert float(meta["policy.max_action"]) == 1.0 and float(meta["policy.test_success"]) == 0.75


def test_a_hand_task_and_unbounded_observations_travel_exactly(tmp_path):
    spec = HAND.episode
    agent = trained_agent(AgentConfig(hidden_size=32), spec)
    path = str(tmp_path / "hand.onnx")
    export_onnx(agent.snapshot(1), info_for(agent, HAND), path)
    assert task_from_metadata(read_onnx_metadata(path)) == HAND
    o, g = check_inputs(agent.snapshot(1), n=200)
    assert max_difference(NumpyActor(agent.snapshot(1)).act(o, g),
                          onnx_actions(path, o, g)) < TOLERANCE


def test_a_checkpoint_exports_with_the_task_it_keeps(tmp_path):
    agent = trained_agent(LEARNERS["sac-layernorm"])
    path = str(tmp_path / "best.pt")
    save_checkpoint_file(checkpoint_state(agent.state_dict(), env_id=SPEC.env_id, epoch=4,
                                          version=17, best_success=0.75, totals={},
                                          task=TASK.as_dict()), path)
    state = load_checkpoint(path)
    snapshot, algorithm = checkpoint_policy(state)
    assert algorithm == "sac"
    np.testing.assert_array_equal(snapshot.weights, agent.snapshot(17).weights)
    assert checkpoint_info(state, algorithm) == info_for(agent)


def test_what_cannot_be_exported_is_refused_with_the_reason(tmp_path):
    agent = trained_agent(LEARNERS["ddpg"])
    snapshot = agent.snapshot(1)
    out = str(tmp_path / "x.onnx")
    broken = dataclasses.replace(snapshot, weights=snapshot.weights.copy())
    broken.weights[5] = np.nan
    with pytest.raises(ExportError, match="weights contains non-finite values"):
        export_onnx(broken, info_for(agent), out)
    other = TaskSpec(dataclasses.replace(SPEC, obs_dim=10), TASK.success)
    with pytest.raises(ExportError, match=r"do not fit the task's \(obs 10"):
        export_onnx(snapshot, info_for(agent, other), out)
    elsewhere = TaskSpec(dataclasses.replace(SPEC, env_id="FetchSlide-v4"), TASK.success)
    with pytest.raises(ExportError, match="the actor is for 'FetchPush-v4'"):
        export_torchscript(snapshot, info_for(agent, elsewhere), out)
    assert not (tmp_path / "x.onnx").exists() and not (tmp_path / "x.onnx.tmp").exists()

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ExportError, match="is no learner checkpoint: not a torch archive"):
        load_checkpoint(str(junk))
    with pytest.raises(ExportError, match="no checkpoint at"):
        load_checkpoint(str(tmp_path / "absent.pt"))
    torch.save({"agent": {}}, tmp_path / "partial.pt")
    with pytest.raises(ExportError, match="lacks env_id, epoch, version"):
        load_checkpoint(str(tmp_path / "partial.pt"))
    old = checkpoint_state(agent.state_dict(), env_id=SPEC.env_id, epoch=1, version=1,
                           best_success=0.1, totals={})
    with pytest.raises(ExportError, match="keeps no task"):
        checkpoint_info(old, "ddpg")
    bad_weights = {**old, "agent": {**old["agent"], "actor": {}}}
    with pytest.raises(ExportError, match="cannot be rebuilt"):
        checkpoint_policy(bad_weights)


def test_metadata_of_another_format_is_refused():
    with pytest.raises(ExportError, match="not a CDP policy file"):
        task_from_metadata({"format": "something else"})
    meta = metadata(trained_agent(LEARNERS["ddpg"]).snapshot(1), info_for(Agent(SPEC)))
    with pytest.raises(ExportError, match="not a valid task"):
        task_from_metadata({**meta, "task.success.kind": "nearby"})
