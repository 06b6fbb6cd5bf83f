"""Disk faults and a killed supervisor, injected into real runs: a run folder on a full
filesystem trains to the end with its write failures logged and no partial files, and stops
with the reason when its checkpoints never fit; whatever kills the supervisor, its nodes do
not outlive it."""
import os
import signal
import subprocess

import pytest

from cdp_core.training import read_csv
from conftest import ROOT, tmpfs, wait_until

RUN = os.path.join(ROOT, "scripts", "run.sh")
REACH = os.path.join(ROOT, "config", "FetchReach-v4.yaml")
pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs: room for the logs, the CSV and the replay snapshot of a short FetchReach
    run, not for the learner's checkpoints (about 3.5 MB each)."""
    with tmpfs(tmp_path / "disk", 3) as mount:
        yield mount


def test_a_full_disk_is_logged_and_training_goes_on_to_the_end(processes, small_disk):
    """No checkpoint ever fits: the run trains every epoch without a restart, then, its
    results still unwritten after final_write_wait_s, stops with 74 and says why."""
    run_dir = small_disk / "run"
    result = processes.run([RUN, REACH, "--run-dir", str(run_dir), "--set",
                            "learner_node.n_epochs=3", "--set", "learner_node.tensorboard=false",
                            "--set", "learner_node.final_write_wait_s=2.0"],
                           timeout=480)
    assert result.returncode == 74, result.stdout[-3000:] + result.stderr[-3000:]
    assert "restarting" not in result.stdout + result.stderr
    assert "training finished, but a full disk kept its results from being written" in (
        result.stderr), result.stderr[-3000:]
    rows = read_csv(run_dir / "progress.csv")
    assert [r["epoch"] for r in rows] == [0, 1, 2]  # every epoch's row, none torn
    learner_log = (run_dir / "logs" / "learner_node.log").read_text()
    assert "could not write the checkpoint" in learner_log, learner_log[-3000:]
    assert "training goes on" in learner_log
    left = [name for _, _, files in os.walk(run_dir) for name in files
            if name.endswith(".tmp")]
    assert not left, left  # a failed write leaves no partial file
    assert "learner failed" not in learner_log and "Traceback" not in learner_log


def children_of(pid: int) -> list[int]:
    found = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            found += [int(p) for p in f.read().split()]
    return found


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGSEGV])
def test_nodes_do_not_outlive_a_killed_supervisor(processes, tmp_path, how):
    run_dir = tmp_path / "run"
    run = processes.popen([RUN, REACH, "--run-dir", str(run_dir)], stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    pids_file = run_dir / "pids"
    wait_until(lambda: pids_file.exists() and len(pids_file.read_text().split("\n")) > 3, 120,
               what="the run's three nodes started")
    nodes = [int(line.split()[1]) for line in pids_file.read_text().splitlines() if line]
    supervisors = [p for p in children_of(run.pid)
                   if "cdp_tools.supervise" in open(f"/proc/{p}/cmdline").read()]
    assert len(supervisors) == 1, children_of(run.pid)
    os.kill(supervisors[0], how)
    wait_until(lambda: not any(alive(p) for p in nodes), 20, what="every node gone")
    run.wait(30)
