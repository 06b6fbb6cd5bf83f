"""The evaluate executable: a checkpoint in, a success rate and a rendered video out."""
import ctypes
import re

import imageio.v2 as imageio
import numpy as np
import pytest

from cdp_msgs.msg import Episode
from cdp_msgs.msg import TaskSpec as TaskSpecMsg
from rclpy.serialization import deserialize_message

from cdp_bridge.task import task_from_msg
from cdp_core.bag import read_messages
from cdp_core.agent import Agent, AgentConfig
from cdp_core.envs import make_env, spec_of
from cdp_core.policy import NumpyActor
from cdp_core.rollout import RolloutWorker
from cdp_core.training import checkpoint_state, save_checkpoint_file
from conftest import ROOT

pytestmark = pytest.mark.integration


def test_evaluate_renders_a_video_from_a_checkpoint(processes, tmp_path):
    env = make_env("FetchReach-v4")
    agent = Agent(spec_of(env, "FetchReach-v4"), AgentConfig(hidden_size=32))
    env.close()
    path = str(tmp_path / "latest.pt")
    save_checkpoint_file(checkpoint_state(agent.state_dict(), env_id="FetchReach-v4", epoch=3,
                                          version=7, best_success=0.5,
                                          totals={"episodes": 1, "env_steps": 50}), path)
    video = tmp_path / "eval.mp4"
    processes_env = {k: v for k, v in processes.env().items() if k not in ("MUJOCO_GL", "DISPLAY")}
    out = processes.run(["ros2", "run", "cdp_learner_node", "evaluate", path, "--episodes", "4",
                         "--seed", "11", "--video", str(video), "--size", "96", "96"],
                        timeout=300, cwd=ROOT, env=processes_env)
    assert out.returncode == 0, out.stdout + out.stderr
    # scripts/setup.sh provides OSMesa where apt-get can fetch Debian's libosmesa6
    try:
        ctypes.CDLL("libOSMesa.so.8")
        assert "MUJOCO_GL=osmesa" in out.stdout
    except OSError:
        assert "MUJOCO_GL=egl" in out.stdout
    found = re.search(r"FetchReach-v4: checkpoint epoch 3 \(policy version 7\): success rate "
                      r"([0-9.]+) over 4 episodes, mean return (-?[0-9.]+)", out.stdout)
    assert found, out.stdout
    # The same checkpoint and seed through the env node's rollout code give the same figures.
    worker = RolloutWorker("FetchReach-v4", 1, seed=11)
    actor = NumpyActor(agent.snapshot(7))
    batches = [worker.collect(actor, explore=False) for _ in range(4)]
    worker.close()
    assert float(found.group(1)) == pytest.approx(np.mean([b.final_success[0] for b in batches]))
    assert float(found.group(2)) == pytest.approx(np.mean([b.returns[0] for b in batches]),
                                                  abs=0.05)
    reader = imageio.get_reader(str(video), format="ffmpeg")
    frames = [frame for _, frame in zip(range(1000), reader)]
    reader.close()
    assert len(frames) == 50 and frames[0].shape == (96, 96, 3)  # --video-episodes 1
    assert frames[0].std() > 5  # a rendered scene, not a blank image


def test_evaluate_reports_a_missing_checkpoint(processes, tmp_path):
    out = processes.run(["ros2", "run", "cdp_learner_node", "evaluate",
                         str(tmp_path / "nope.pt")], timeout=120, cwd=ROOT)
    assert out.returncode == 1 and "cannot use" in out.stderr and "no checkpoint at" in out.stderr


def test_evaluate_runs_the_task_as_the_run_made_it(processes, tmp_path):
    """A run's env_kwargs and success rule (PointMaze: a continuing task with a fixed target,
    success told by info['success']) reach evaluate through the run's params file."""
    import yaml

    from cdp_core.config import TaskConfig

    task = TaskConfig(env_kwargs='{"continuing_task": true, "reset_target": false}',
                      max_abs_observation=29.0, max_abs_goal=14.0)
    worker = RolloutWorker("PointMaze_UMaze-v3", 1, seed=5, noise_eps=0.0, random_eps=0.0,
                           task_config=task)
    agent = Agent(worker.spec, AgentConfig(hidden_size=32))
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "params").mkdir()
    path = str(run_dir / "checkpoints" / "latest.pt")
    save_checkpoint_file(checkpoint_state(agent.state_dict(), env_id="PointMaze_UMaze-v3",
                                          epoch=0, version=1, best_success=0.0,
                                          totals={"episodes": 1, "env_steps": 1}), path)
    (run_dir / "params" / "env_node_0.yaml").write_text(yaml.safe_dump({"env_node_0": {
        "ros__parameters": {"seed": 1000, **{f"task.{k}": v for k, v in vars(task).items()}}}}))
    video = tmp_path / "maze.mp4"
    out = processes.run(["ros2", "run", "cdp_learner_node", "evaluate", path, "--episodes", "2",
                         "--seed", "5", "--bag", str(tmp_path / "demos"), "--video", str(video),
                         "--video-episodes", "1", "--size", "64", "48"], timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "task parameters from" in out.stdout and "env_node_0.yaml" in out.stdout
    # A maze renders through the robot env it wraps; the frames take the asked size.
    assert "no MuJoCo renderer" not in out.stderr, out.stderr
    reader = imageio.get_reader(str(video), format="ffmpeg")
    frames = [frame for _, frame in zip(range(1000), reader)]
    reader.close()
    assert len(frames) == worker.spec.horizon and frames[0].shape == (48, 64, 3)
    assert frames[0].std() > 5
    found = re.search(r"success rate ([0-9.]+) over 2 episodes, mean return (-?[0-9.]+)",
                      out.stdout)
    batches = [worker.collect(NumpyActor(agent.snapshot(1)), explore=False) for _ in range(2)]
    worker.close()
    assert float(found.group(1)) == pytest.approx(np.mean([b.final_success[0] for b in batches]))
    assert float(found.group(2)) == pytest.approx(np.mean([b.returns[0] for b in batches]),
                                                  abs=0.05)
    # The episodes as a bag, with the task they ran under: demonstrations to preload.
    recorded = list(read_messages(str(tmp_path / "demos")))
    assert [m[1] for m in recorded] == ["cdp_msgs/msg/TaskSpec"] + ["cdp_msgs/msg/Episode"] * 2
    assert task_from_msg(deserialize_message(recorded[0][2], TaskSpecMsg)) == worker.task
    first = deserialize_message(recorded[1][2], Episode)
    np.testing.assert_array_equal(np.asarray(first.actions, np.float32).reshape(-1, 2),
                                  batches[0].actions[0])
    (run_dir / "params" / "env_node_0.yaml").write_text(yaml.safe_dump({"env_node_0": {
        "ros__parameters": {"task.env_kwargs": "{not json"}}}))
    bad = processes.run(["ros2", "run", "cdp_learner_node", "evaluate", path], timeout=120,
                        cwd=ROOT)
    assert bad.returncode == 1 and "cannot use the params file" in bad.stderr, bad.stderr
