"""The evaluate executable: a checkpoint in, a success rate and a rendered video out."""
import ctypes
import os
import subprocess

import imageio.v2 as imageio
import pytest

from cdp_core.ddpg import DDPGAgent, DDPGConfig
from cdp_core.envs import make_env, spec_of
from cdp_core.training import checkpoint_state, save_checkpoint_file
from conftest import ROOT

pytestmark = pytest.mark.integration


def test_evaluate_renders_a_video_from_a_checkpoint(tmp_path):
    env = make_env("FetchReach-v4")
    agent = DDPGAgent(spec_of(env, "FetchReach-v4"), DDPGConfig(hidden_size=32))
    env.close()
    path = str(tmp_path / "latest.pt")
    save_checkpoint_file(checkpoint_state(agent.state_dict(), env_id="FetchReach-v4", epoch=3,
                                          version=7, best_success=0.5,
                                          totals={"episodes": 1, "env_steps": 50}), path)
    video = tmp_path / "eval.mp4"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    out = subprocess.run(["ros2", "run", "cdp_learner_node", "evaluate", path, "--episodes", "2",
                          "--video", str(video), "--size", "96", "96"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stdout + out.stderr
    # scripts/setup.sh provides OSMesa where apt-get can fetch Debian's libosmesa6
    try:
        ctypes.CDLL("libOSMesa.so.8")
        assert "MUJOCO_GL=osmesa" in out.stdout
    except OSError:
        assert "MUJOCO_GL=egl" in out.stdout
    assert "success rate" in out.stdout and "over 2 episodes" in out.stdout
    reader = imageio.get_reader(str(video), format="ffmpeg")
    frames = [frame for _, frame in zip(range(1000), reader)]
    reader.close()
    assert len(frames) == 50 and frames[0].shape == (96, 96, 3)
    assert frames[0].std() > 5  # a rendered scene, not a blank image


def test_evaluate_reports_a_missing_checkpoint(tmp_path):
    out = subprocess.run(["ros2", "run", "cdp_learner_node", "evaluate",
                          str(tmp_path / "nope.pt")], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 1 and "cannot load" in out.stderr
