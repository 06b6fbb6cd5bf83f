"""`ros2 run cdp_learner_node export`: a trained FetchReach checkpoint, exported, run by
onnxruntime alone (no torch, no stack) in a plain loop over the env, reaches the success
`evaluate` measures, episode for episode as the stack's own actor on the same seeds."""
import os
import re
import runpy
import sys

import numpy as np
import pytest
from scipy.stats import fisher_exact

from cdp_core.export import read_onnx_metadata, task_from_metadata
from cdp_core.local import LocalStack
from cdp_core.policy import NumpyActor
from cdp_core.stack import StackConfig
from cdp_core.training import read_csv
from conftest import ROOT

pytestmark = pytest.mark.integration

TASK = "FetchReach-v4"
EPISODES, SEED = 40, 11

# The deployment side: onnxruntime, numpy and the simulator, nothing of the stack or torch.
ONNX_LOOP = '''
import json, sys
import gymnasium as gym
import gymnasium_robotics
import numpy as np
import onnxruntime

def run(env_id, act, episodes, seed):
    gym.register_envs(gymnasium_robotics)
    env = gym.make(env_id)
    successes = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            a = act(obs["observation"][None].astype(np.float32),
                    obs["desired_goal"][None].astype(np.float32))[0]
            obs, _, terminated, truncated, info = env.step(a)
            done = terminated or truncated
        successes.append(bool(info["is_success"]))
    env.close()
    return successes

if __name__ == "__main__":
    path, env_id, episodes, seed = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    act = lambda o, g: session.run(["action"], {"observation": o, "desired_goal": g})[0]
    successes = run(env_id, act, episodes, seed)
    print(json.dumps({"successes": successes, "torch": "torch" in sys.modules,
                      "cdp": any(m.startswith("cdp_") for m in sys.modules)}))
'''


def train_reach(run_dir) -> None:
    """FetchReach to 90% in one process (the configs' shape, as tests/unit/test_trainer.py)."""
    import logging

    config = StackConfig.from_sections(
        {"/**": {"env_id": TASK}, "env_node": {"n_envs": 2},
         "learner_node": {"n_epochs": 4, "n_cycles": 10, "n_batches": 40, "batch_size": 256,
                          "test_episodes": 10, "tensorboard": False, "stop_success": 0.9}},
        run_dir=str(run_dir))
    stack = LocalStack(config)
    trainer = stack.trainer(logging.getLogger("test_export"))
    try:
        trainer.run()
    finally:
        trainer.close()
        stack.close()


@pytest.mark.timeout(900)
def test_an_exported_reach_policy_acts_anywhere_as_it_did_in_the_stack(processes, tmp_path):
    train_reach(tmp_path)
    rows = read_csv(tmp_path / "progress.csv")
    assert rows[-1]["test_success_rate"] >= 0.9, [r["test_success_rate"] for r in rows]
    best = str(tmp_path / "checkpoints" / "best.pt")
    onnx_path, ts_path = str(tmp_path / "reach.onnx"), str(tmp_path / "reach.pt")
    out = processes.run(["ros2", "run", "cdp_learner_node", "export", best, "--onnx", onnx_path,
                         "--torchscript", ts_path], timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    for path, kind in ((onnx_path, "onnx"), (ts_path, "torchscript")):
        line = re.search(rf"wrote {re.escape(path)} \(([0-9.]+) kB, {kind}\): FetchReach-v4 ddpg "
                         r"actor 13x256x256x256x4 relu, policy version \d+, epoch \d+; its "
                         r"actions match the stack's actor to ([0-9.e-]+) on 2048 inputs",
                         out.stdout)
        assert line, out.stdout
        assert float(line.group(2)) < 1e-4
    assert task_from_metadata(read_onnx_metadata(onnx_path)).episode.obs_dim == 10

    loop = tmp_path / "onnx_loop.py"
    loop.write_text(ONNX_LOOP)
    deployed = processes.run([sys.executable, str(loop), onnx_path, TASK, str(EPISODES),
                              str(SEED)], timeout=300)
    assert deployed.returncode == 0, deployed.stderr
    import json

    result = json.loads(deployed.stdout.strip().splitlines()[-1])
    assert not result["torch"] and not result["cdp"]  # onnxruntime alone acted
    # The stack's own actor (the env nodes' numpy forward pass) in the same loop, same seeds:
    # the same outcome in every episode.
    from cdp_core.export import checkpoint_policy, load_checkpoint

    snapshot, _ = checkpoint_policy(load_checkpoint(best))
    same_loop = runpy.run_path(str(loop))["run"]
    assert same_loop(TASK, NumpyActor(snapshot).act, EPISODES, SEED) == result["successes"]

    evaluated = processes.run(["ros2", "run", "cdp_learner_node", "evaluate", best,
                               "--episodes", str(EPISODES), "--seed", str(SEED)],
                              timeout=300, cwd=ROOT)
    assert evaluated.returncode == 0, evaluated.stderr
    rate = float(re.search(r"success rate ([0-9.]+) over", evaluated.stdout).group(1))
    wins = sum(result["successes"])
    # evaluate draws its goals from its own seeding: equal within binomial noise.
    _, p = fisher_exact([[wins, EPISODES - wins],
                         [round(rate * EPISODES), EPISODES - round(rate * EPISODES)]])
    assert p > 0.01 and wins / EPISODES >= 0.8, (wins, rate)


def test_export_refuses_what_it_cannot_export_and_takes_an_old_checkpoints_task(processes,
                                                                                 tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x80\x02 not a checkpoint")
    out = processes.run(["ros2", "run", "cdp_learner_node", "export", str(junk), "--onnx",
                         str(tmp_path / "x.onnx")], timeout=120, cwd=ROOT)
    assert out.returncode == 1 and "export: refused:" in out.stderr
    assert "is no readable checkpoint" in out.stderr and not (tmp_path / "x.onnx").exists()
    usage = processes.run(["ros2", "run", "cdp_learner_node", "export", str(junk)], timeout=120,
                          cwd=ROOT)
    assert usage.returncode == 2 and "--onnx FILE" in usage.stderr

    # A checkpoint from before checkpoints kept their task: the task comes from the env.
    from cdp_core.agent import Agent
    from cdp_core.config import AgentConfig
    from cdp_core.envs import make_env, spec_of
    from cdp_core.training import checkpoint_state, save_checkpoint_file

    env = make_env(TASK)
    agent = Agent(spec_of(env, TASK), AgentConfig(hidden_size=16))
    env.close()
    old = str(tmp_path / "old.pt")
    save_checkpoint_file(checkpoint_state(agent.state_dict(), env_id=TASK, epoch=2, version=5,
                                          best_success=0.2, totals={}), old)
    path = str(tmp_path / "old.onnx")
    out = processes.run(["ros2", "run", "cdp_learner_node", "export", old, "--onnx", path],
                        timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    task = task_from_metadata(read_onnx_metadata(path))
    assert (task.task_id, task.episode.obs_dim, task.success.kind) == (TASK, 10, "distance")
    assert task.success.distance_threshold == pytest.approx(0.05)
    # The weights as float32, and a graph and metadata of a few kB beside them.
    weights = 4 * agent.snapshot(5).weights.size
    assert weights < os.path.getsize(path) < weights + 64_000
