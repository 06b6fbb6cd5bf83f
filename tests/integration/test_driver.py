"""A robot driver that is not ours (examples/point_mass_driver.py: rclpy, numpy and cdp_msgs
only) trains through the real replay node and learner of a run of drivers, signing what it
sends by the documented rule."""
import os
import re
import subprocess

import pytest

from cdp_core.training import read_csv
from conftest import ROOT, wait_until

pytestmark = pytest.mark.integration

RUN = os.path.join(ROOT, "scripts", "run.sh")
CONFIG = os.path.join(ROOT, "config", "examples", "point_mass.yaml")
DRIVER = os.path.join(ROOT, "examples", "point_mass_driver.py")


def test_the_standalone_driver_trains_to_90_percent(processes, tmp_path):
    source = open(DRIVER).read()
    imports = set(re.findall(r"^(?:from|import) (\w+)", source, re.M))
    assert imports <= {"__future__", "hashlib", "hmac", "secrets", "struct", "threading", "time",
                       "numpy", "rclpy", "cdp_msgs"}, imports  # nothing of cdp_core/bridge

    run_dir = tmp_path / "run"
    run = processes.popen([RUN, CONFIG, "--run-dir", str(run_dir), "--set",
                           "learner_node.n_epochs=5", "--set", "learner_node.test_episodes=20"],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # The run prints how to start its driver: the namespace and the key.
    line = ""
    for line in run.stdout:
        if "robot drivers" in line:
            break
    namespace = re.search(r"__ns:=(/cdp_[0-9a-f]+)", line).group(1)
    key_file = re.search(r"run_key_file:=(\S+)", line).group(1)
    assert key_file == str(run_dir / "run.key")
    driver_log = tmp_path / "driver.log"
    driver = processes.popen(["python", DRIVER, "--ros-args", "-r", "__node:=point_mass",
                              "-r", f"__ns:={namespace}", "-p", f"run_key_file:={key_file}",
                              "-p", "test_rollouts:=20"],
                             stdout=open(driver_log, "w"), stderr=subprocess.STDOUT)
    out, _ = run.communicate(timeout=600)
    assert run.returncode == 0, out[-3000:]
    driver.terminate()
    driver.wait(timeout=30)

    rows = read_csv(run_dir / "progress.csv")
    success = [r["test_success_rate"] for r in rows]
    assert len(rows) == 5 and max(success) >= 0.9, success
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    assert "serving PointMass2D as announced by point_mass" in replay_log
    assert "refused" not in replay_log and "rejected" not in replay_log, replay_log[-3000:]
    assert "refused" not in driver_log.read_text()  # every policy verified by the driver
    wait_until(lambda: driver.poll() is not None, 30, what="the driver stopping")
