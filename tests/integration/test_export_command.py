"""`ros2 run cdp_learner_node export`: a trained FetchReach checkpoint, exported, run by
onnxruntime alone (no torch, no stack) in a plain loop over the env, reaches the success
`evaluate` measures, episode for episode as the stack's own actor on the same seeds."""
import json
import os
import re
import sys

import pytest
from scipy.stats import fisher_exact

from cdp_core.export import (checkpoint_policy, load_checkpoint, read_onnx_metadata,
                             task_from_metadata)
from cdp_core.policy import NumpyActor
from conftest import PLAIN_LOOP, ROOT, plain_loop_successes

# One worker runs every test of the trained FetchReach (conftest.trained_reach), trained once.
pytestmark = [pytest.mark.integration, pytest.mark.xdist_group("trained_reach")]

TASK = "FetchReach-v4"
EPISODES, SEED = 40, 11


@pytest.mark.timeout(900)
def test_an_exported_reach_policy_acts_anywhere_as_it_did_in_the_stack(processes, tmp_path,
                                                                       trained_reach):
    best = str(trained_reach / "checkpoints" / "best.pt")
    onnx_path, ts_path = str(tmp_path / "reach.onnx"), str(tmp_path / "reach.pt")
    out = processes.run(["ros2", "run", "cdp_learner_node", "export", best, "--onnx", onnx_path,
                         "--torchscript", ts_path], timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    for path, kind in ((onnx_path, "onnx"), (ts_path, "torchscript")):
        line = re.search(rf"wrote {re.escape(path)} \(([0-9.]+) kB, {kind}\): FetchReach-v4 ddpg "
                         r"actor 13x128x128x128x4 relu, policy version \d+, epoch \d+; its "
                         r"actions match the stack's actor to ([0-9.e-]+) on 2048 inputs",
                         out.stdout)
        assert line, out.stdout
        assert float(line.group(2)) < 1e-4
    assert task_from_metadata(read_onnx_metadata(onnx_path)).episode.obs_dim == 10

    loop = tmp_path / "onnx_loop.py"
    loop.write_text(PLAIN_LOOP)
    deployed = processes.run([sys.executable, str(loop), onnx_path, TASK, str(EPISODES),
                              str(SEED)], timeout=300)
    assert deployed.returncode == 0, deployed.stderr
    result = json.loads(deployed.stdout.strip().splitlines()[-1])
    assert not result["torch"] and not result["cdp"]  # onnxruntime alone acted
    # The stack's own actor (the env nodes' numpy forward pass) in the same loop, same seeds:
    # the same outcome in every episode.
    snapshot, _ = checkpoint_policy(load_checkpoint(best))
    assert plain_loop_successes(TASK, NumpyActor(snapshot), EPISODES, SEED) == result["successes"]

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
    assert "is no learner checkpoint: not a torch archive" in out.stderr
    assert not (tmp_path / "x.onnx").exists()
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
