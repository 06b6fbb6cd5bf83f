"""A replay method from a package (tests/plugins/cdp_test_samplers), named in a run's
config as package.module:Class with its own settings: the real replay node loads it, hands it
its method.* parameters and trains with its draws; a bad setting refuses the run before any
node starts."""
import os

import pytest

from cdp_core.training import read_csv
from conftest import ROOT

RUN = os.path.join(ROOT, "scripts", "run.sh")
REACH = os.path.join(ROOT, "config", "FetchReach-v4.yaml")
PLUGINS = os.path.join(ROOT, "tests", "plugins")
METHOD = "cdp_test_samplers.recent:RecentWindow"
pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


def plugin_env():
    return {"PYTHONPATH": PLUGINS + os.pathsep + os.environ.get("PYTHONPATH", "")}


def test_the_replay_node_trains_with_a_method_from_a_package(processes, tmp_path):
    run_dir = tmp_path / "run"
    result = processes.run(
        [RUN, REACH, "--run-dir", str(run_dir), "--set", "learner_node.n_epochs=1",
         "--set", "learner_node.tensorboard=false",
         "--set", f"replay_node.replay_method={METHOD}",
         "--set", "replay_node.method.window_episodes=4",
         "--set", "replay_node.method.announce=true"], timeout=240, env=plugin_env())
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert len(read_csv(run_dir / "progress.csv")) == 1
    log = (run_dir / "logs" / "replay_node.log").read_text()
    assert f"method {METHOD} (RecentSettings(window_episodes=4, announce=True))" in log, log
    assert "RecentWindow: first draw of 256 from the newest" in log  # its draw() served
    assert "(window 4)" in log
    config = (run_dir / "config.yaml").read_text()
    assert "method.window_episodes: 4" in config


def test_a_bad_setting_of_a_package_method_refuses_the_run(processes, tmp_path):
    result = processes.run(
        [RUN, REACH, "--run-dir", str(tmp_path / "run"),
         "--set", f"replay_node.replay_method={METHOD}",
         "--set", "replay_node.method.window_episodes=0"], timeout=60, env=plugin_env())
    assert result.returncode != 0
    assert "window_episodes must be >= 1, not 0" in result.stdout + result.stderr
    logs = tmp_path / "run" / "logs"
    assert not (logs.exists() and os.listdir(logs))  # refused before any node started
