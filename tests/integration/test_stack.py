"""The whole stack as users run it: real node processes started by scripts/run.sh."""
import os
import re
import signal
import subprocess

import pytest

from cdp_core.training import read_csv
from conftest import ROOT, stop_process, wait_until

RUN = os.path.join(ROOT, "scripts", "run.sh")
REACH = os.path.join(ROOT, "config", "FetchReach-v4.yaml")
pytestmark = pytest.mark.integration


def run_script(run_dir, *args, timeout=600):
    return subprocess.run([RUN, REACH, "--run-dir", str(run_dir), *args], capture_output=True,
                          text=True, timeout=timeout)


def pids_of(run_dir):
    path = os.path.join(run_dir, "pids")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return {name: int(pid) for name, pid in (line.split() for line in f if line.strip())}


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it has exited though.
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(")")[-1].split()[0] != "Z"


def test_fetch_reach_trains_to_90_percent_and_resumes(tmp_path):
    run_dir = tmp_path / "reach"
    first = run_script(run_dir, "--set", "learner_node.n_epochs=2")
    assert first.returncode == 0, first.stdout + first.stderr
    assert "training finished" in first.stdout
    rows = read_csv(run_dir / "progress.csv")
    assert [r["epoch"] for r in rows] == [0, 1]
    assert (run_dir / "checkpoints" / "latest.pt").exists()
    assert rows[-1]["env_steps"] == 2 * 10 * 2 * 50  # epochs x cycles x episodes x T
    assert all(not alive(pid) for pid in pids_of(run_dir).values())

    replay_checkpoint = run_dir / "checkpoints" / "replay.npz"
    assert replay_checkpoint.exists()
    saved = rows[-1]["buffer_episodes"]

    # Resume: continues at epoch 2 with the saved networks and replay buffer, until 90%.
    second = run_script(run_dir, "--resume", "--set", "learner_node.n_epochs=10",
                        "--set", "learner_node.stop_success=0.9")
    assert second.returncode == 0, second.stdout + second.stderr
    replay_log = (run_dir / "logs" / "replay_node.log").read_text()
    restored = re.search(r"resume: (\d+) episodes from .*replay.npz \(saved at epoch 1\)",
                         replay_log)
    assert restored, replay_log[-2000:]
    assert int(restored.group(1)) >= saved  # saved at the epoch-1 refit, after that row's count
    rows = read_csv(run_dir / "progress.csv")
    assert rows[2]["buffer_episodes"] > int(restored.group(1))  # kept, then grew
    assert [r["epoch"] for r in rows] == list(range(len(rows)))
    assert len(rows) >= 3 and rows[2]["env_steps"] > rows[1]["env_steps"]
    assert rows[-1]["test_success_rate"] >= 0.9, [r["test_success_rate"] for r in rows]
    assert rows[-1]["test_episodes"] >= 10


def test_run_script_stops_every_node_when_one_dies(tmp_path):
    run_dir = tmp_path / "dies"
    proc = subprocess.Popen([RUN, REACH, "--run-dir", str(run_dir),
                             "--set", "learner_node.n_epochs=1000"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_until(lambda: len(pids_of(run_dir)) == 3, 120, what="three nodes started")
        csv_path = run_dir / "progress.csv"
        wait_until(lambda: csv_path.exists() and len(read_csv(csv_path)) >= 1, 180,
                   what="a first epoch")
        pids = pids_of(run_dir)
        os.kill(pids["env_node_0"], signal.SIGKILL)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode != 0
        assert "env_node_0 exited" in out
        wait_until(lambda: not any(alive(p) for p in pids.values()), 15, what="all nodes gone")
    finally:
        stop_process(proc)


def test_run_script_refuses_a_used_run_folder_without_resume(tmp_path):
    run_dir = tmp_path / "used"
    run_dir.mkdir()
    (run_dir / "progress.csv").write_text("epoch,test_success_rate\n0,0.5\n")
    out = run_script(run_dir, timeout=60)
    assert out.returncode == 2
    assert "add --resume" in out.stderr
    assert (run_dir / "progress.csv").read_text() == "epoch,test_success_rate\n0,0.5\n"
