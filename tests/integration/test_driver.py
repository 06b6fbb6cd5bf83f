"""A robot driver that is not ours (examples/point_mass_driver.py: rclpy, numpy and cdp_msgs
only) trains through the real replay node and learner of a run of drivers, signing what it
sends by the documented rule; it stops by itself when the run ends, and cleanly (exit 0, no
traceback) on SIGTERM and Ctrl-C."""
import os
import re
import signal
import subprocess
import sys

import pytest

from cdp_core.training import read_csv
from cdp_msgs.msg import Episode
from conftest import ROOT, RosClient, wait_until

pytestmark = pytest.mark.integration

RUN = os.path.join(ROOT, "scripts", "run.sh")
CONFIG = os.path.join(ROOT, "config", "examples", "point_mass.yaml")
DRIVER = os.path.join(ROOT, "examples", "point_mass_driver.py")


def test_the_standalone_driver_trains_to_90_percent(processes, tmp_path):
    source = open(DRIVER).read()
    imports = set(re.findall(r"^(?:from|import) (\w+)", source, re.M))
    assert imports <= {"__future__", "hashlib", "hmac", "secrets", "signal", "struct",
                       "threading", "time", "numpy", "rclpy", "cdp_msgs"}, imports  # nothing
    # of cdp_core or cdp_bridge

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
    def start_driver(log):
        return processes.popen(["python", DRIVER, "--ros-args", "-r", "__node:=point_mass",
                                "-r", f"__ns:={namespace}", "-p", f"run_key_file:={key_file}",
                                "-p", "test_rollouts:=20"],
                               stdout=open(log, "w"), stderr=subprocess.STDOUT)

    # A first driver stopped by SIGTERM in the middle of training: exit 0, no traceback;
    # a new one (a new incarnation) takes over.
    first_log = tmp_path / "driver_first.log"
    first = start_driver(first_log)
    learner_log = run_dir / "logs" / "learner_node.log"
    wait_until(lambda: learner_log.exists() and "epoch 0 cycle 4/" in learner_log.read_text(),
               300, what="the learner training on the first driver's episodes")
    first.send_signal(signal.SIGTERM)
    assert first.wait(timeout=30) == 0, first_log.read_text()[-3000:]
    assert "Traceback" not in first_log.read_text(), first_log.read_text()[-3000:]

    driver_log = tmp_path / "driver.log"
    driver = start_driver(driver_log)
    out, _ = run.communicate(timeout=600)
    assert run.returncode == 0, out[-3000:]
    # The run has ended: the driver stops by itself (nothing subscribes to episodes).
    wait_until(lambda: driver.poll() is not None, 60, what="the driver stopping by itself")
    assert driver.returncode == 0, driver_log.read_text()[-3000:]
    assert "the run has ended" in driver_log.read_text()
    assert "Traceback" not in driver_log.read_text(), driver_log.read_text()[-3000:]

    rows = read_csv(run_dir / "progress.csv")
    success = [r["test_success_rate"] for r in rows]
    assert len(rows) == 5 and max(success) >= 0.9, success
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    assert "serving PointMass2D as announced by point_mass" in replay_log
    assert "refused" not in replay_log and "rejected" not in replay_log, replay_log[-3000:]
    assert "refused" not in driver_log.read_text()  # every policy verified by the driver
    assert "refused" not in first_log.read_text()


def start_alone(processes, log):
    """The driver without a run (no key): it waits for subscribers to `episodes`."""
    return processes.popen([sys.executable, DRIVER, "--ros-args", "-p", "end_after_s:=2.0"],
                           stdout=open(log, "w"), stderr=subprocess.STDOUT)


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("when", ["waiting for the run", "publishing"])
def test_the_driver_stops_cleanly_on_a_signal(processes, ros_domain, tmp_path, how, when):
    log = tmp_path / "driver.log"
    client = RosClient("fake_run", ros_domain)
    try:
        if when == "publishing":  # the replay node and the learner, as far as it can tell
            episodes = client.subscribe(Episode, "episodes")
            client.subscribe(Episode, "episodes")
        driver = start_alone(processes, log)
        if when == "publishing":
            # 2 batches of 2 before any policy (max_policy_lag 1), then it waits for one.
            wait_until(lambda: len(episodes) >= 4, 60, what="the driver's first episodes")
        else:
            wait_until(lambda: client.node.count_publishers("/task_spec") > 0, 60,
                       what="the driver started")
        driver.send_signal(how)
        assert driver.wait(timeout=30) == 0, log.read_text()[-3000:]
    finally:
        client.close()
    assert "Traceback" not in log.read_text(), log.read_text()


def test_the_driver_stops_by_itself_when_the_run_ends(processes, ros_domain, tmp_path):
    log = tmp_path / "driver.log"
    client = RosClient("fake_run", ros_domain)
    try:
        episodes = client.subscribe(Episode, "episodes")
        client.subscribe(Episode, "episodes")
        driver = start_alone(processes, log)
        wait_until(lambda: len(episodes) >= 4, 60, what="the driver's first episodes")
        assert driver.poll() is None  # the run goes on: it waits for a policy
    finally:
        client.close()  # the run's nodes leave
    assert driver.wait(timeout=30) == 0, log.read_text()[-3000:]
    text = log.read_text()
    assert "the run has ended (nothing has subscribed to episodes for 2 s)" in text, text
    assert "Traceback" not in text, text
