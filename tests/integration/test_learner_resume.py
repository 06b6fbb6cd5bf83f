"""A learner node started with resume:=true holds exactly what its checkpoint holds
(networks, targets, optimizers, normalizers, policy version, totals), and refuses a
checkpoint of another task or network size with the reason."""
import numpy as np
import pytest
import rclpy
import torch

from cdp_core.agent import Agent, AgentConfig
from cdp_core.envs import make_env, spec_of
from cdp_core.training import checkpoint_state, save_checkpoint_file
from conftest import announce_task

pytestmark = pytest.mark.integration
TASK = "FetchReach-v4"


def trained_checkpoint(run_dir, env_id=TASK, hidden_size=32, epoch=4, version=123):
    env = make_env(env_id)
    spec = spec_of(env, env_id)
    env.close()
    agent = Agent(spec, AgentConfig(hidden_size=hidden_size), seed=7)
    rng = np.random.default_rng(0)
    n = 64
    agent.update_normalizers(rng.normal(2, 3, (500, spec.obs_dim)),
                             rng.normal(-1, 1, (500, spec.goal_dim)))
    for _ in range(5):  # moves the networks away from their initialisation, fills Adam's moments
        agent.update(rng.normal(size=(n, spec.obs_dim)), rng.normal(size=(n, spec.goal_dim)),
                     rng.uniform(-1, 1, (n, spec.action_dim)),
                     rng.normal(size=(n, spec.obs_dim)), -np.ones(n))
    agent.update_target()
    totals = {"episodes": 400, "env_steps": 20_000, "updates": 2000, "wall_time_s": 55.5}
    state = checkpoint_state(agent.state_dict(), env_id=env_id, epoch=epoch, version=version,
                             best_success=0.75, totals=totals)
    save_checkpoint_file(state, str(run_dir / "checkpoints" / "latest.pt"))
    return torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=True)


@pytest.fixture
def start_learner(ros_domain, ros_client):
    nodes = []
    announced = announce_task(ros_client.node)  # noqa: F841  (kept alive: the learner's task)

    def start(run_dir, **params):
        from cdp_learner_node.learner_node import LearnerNode

        args = ["--ros-args", "-p", f"env_id:={TASK}", "-p", "hidden_size:=32",
                "-p", "resume:=true", "-p", f"run_dir:={run_dir}", "-p", "tensorboard:=false"]
        for key, value in params.items():
            args += ["-p", f"{key}:={value}"]
        rclpy.init(args=args, domain_id=ros_domain)
        node = LearnerNode()
        nodes.append(node)
        node.prepare()  # waits for the announced task, builds the trainer (resumed)
        return node

    yield start
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown()


def flat_tensors(state, prefix=""):
    """Every tensor and number in a nested state dict, keyed by its path."""
    out = {}
    for key, value in state.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flat_tensors(value, path + "."))
        elif isinstance(value, list):
            out.update(flat_tensors(dict(enumerate(value)), path + "."))
        elif isinstance(value, (torch.Tensor, int, float)):
            out[path] = value
    return out


def test_resume_restores_every_part_of_the_learner(start_learner, tmp_path):
    saved = trained_checkpoint(tmp_path)
    node = start_learner(tmp_path)
    # The agent's state, less its config and spec (those come from the node's parameters).
    restored, expected = ({k: v for k, v in flat_tensors(state).items()
                           if not k.startswith(("config.", "spec."))}
                          for state in (node.trainer.agent.state_dict(), saved["agent"]))
    assert restored.keys() == expected.keys()
    groups = {k.split(".")[0] for k in expected}
    assert {"actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt",
            "obs_normalizer", "goal_normalizer"} <= groups
    for key, value in expected.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(torch.as_tensor(restored[key]), value), key
        else:
            assert restored[key] == value, key
    # Not vacuous: a fresh agent differs from the checkpoint in every group (a fresh
    # optimizer has no moments at all).
    fresh = flat_tensors(Agent(node.trainer.spec, AgentConfig(hidden_size=32), seed=7).state_dict())
    differing = {k.split(".")[0] for k, v in expected.items() if isinstance(v, torch.Tensor)
                 and (k not in fresh or not torch.equal(torch.as_tensor(fresh[k]), v))}
    assert {"actor", "critic", "actor_opt", "critic_opt", "obs_normalizer"} <= differing
    trainer = node.trainer
    assert trainer.start_epoch == 5 and trainer.version == 123 and trainer.best_success == 0.75
    assert trainer.totals == {"episodes": 400, "env_steps": 20_000, "updates": 2000,
                           "wall_time_s": 55.5}


def test_resume_refuses_a_checkpoint_of_another_task(start_learner, tmp_path):
    trained_checkpoint(tmp_path, env_id="FetchPush-v4")
    with pytest.raises(ValueError, match="is for FetchPush-v4, not FetchReach-v4"):
        start_learner(tmp_path)


def test_resume_refuses_a_checkpoint_of_another_network_size(start_learner, tmp_path):
    trained_checkpoint(tmp_path, hidden_size=64)
    with pytest.raises(ValueError, match="does not fit this learner: checkpoint actor network "
                                         "has other layer sizes .*hidden_size=64.*here 3, 32"):
        start_learner(tmp_path)


def test_learner_writes_off_lost_episodes_only_when_every_env_node_waits(start_learner,
                                                                          tmp_path):
    """The learner's side of a deadlock on episodes lost in transit: it trains on without
    them only once no episode has come for lost_episode_wait_s and every env node reporting
    on /diagnostics holds the newest policy and waits for a newer one."""
    import threading
    import time

    from cdp_msgs.msg import Episode
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from cdp_bridge.convert import fill_episode_msg
    from cdp_core.rollout import RolloutWorker

    node = start_learner(tmp_path / "stall", resume="false", episodes_per_cycle=4,
                         lost_episode_wait_s=1.0)
    worker = RolloutWorker(TASK, 2, seed=3)
    batch = worker.collect(None)
    for i in range(2):  # 2 of the cycle's 4 arrive; the other 2 were lost on the way
        node.inbox.on_episode(fill_episode_msg(Episode(), worker.spec, batch.episode(i), "env_node_0",
                                         i, -1, 99))
    worker.close()
    state = {"waiting": "true", "version": -1}  # waits, but for a policy it has not got yet

    def report():
        values = [KeyValue(key="waiting_for_policy", value=state["waiting"]),
                  KeyValue(key="policy_version", value=str(state["version"]))]
        node.inbox.on_diagnostics(DiagnosticArray(status=[DiagnosticStatus(
            name="/env_node_0", values=values)]), node.get_namespace())

    result = []
    waiter = threading.Thread(target=lambda: result.append(node.inbox.wait_for(4)), daemon=True)
    waiter.start()
    for phase in ({"waiting": "true", "version": -1}, {"waiting": "false", "version": 0}):
        state.update(phase)
        for _ in range(8):  # 2.4 s, over twice lost_episode_wait_s
            report()
            time.sleep(0.3)
        assert waiter.is_alive() and node.inbox.written_off == 0, phase
    state.update(waiting="true", version=node.trainer.version)
    deadline = time.monotonic() + 10
    while waiter.is_alive() and time.monotonic() < deadline:
        report()
        time.sleep(0.3)
    assert not waiter.is_alive(), "the learner still waits"
    assert len(result[0]) == 2 and node.inbox.written_off == 2
