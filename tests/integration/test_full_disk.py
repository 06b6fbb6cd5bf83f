"""A full disk under a live run. The learner's checkpoints/ on a small tmpfs, filled up once
latest.pt of the first epoch is written: the learner logs the cause (disk full) and the
epoch a resume would start from, its /diagnostics report says the checkpoint is behind (at
level WARN) while the disk is full, and current again (OK) once a write succeeds. The whole
run folder of a recorded run on a small tmpfs, filled mid-run: nothing restarts, the console
names the fault, and once there is room again every result is written and the bags hold
every stored episode once; a disk that stays full ends the run with the reason."""
import os
import re
import subprocess

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

from cdp_core.training import read_csv
from conftest import ROOT, RosClient, fill_disk, tmpfs, wait_until

RUN = os.path.join(ROOT, "scripts", "run.sh")
REACH = os.path.join(ROOT, "config", "FetchReach-v4.yaml")
pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]
BEHIND = re.compile(r"behind: latest\.pt holds epoch (\d+), training is at epoch (\d+) "
                    r"\(disk full: \[Errno 28\] No space left on device")


@pytest.fixture
def checkpoint_disk(tmp_path):
    """RUN_DIR/checkpoints on a 16 MB tmpfs (the rest of the run folder is not on it)."""
    with tmpfs(tmp_path / "run" / "checkpoints", 16) as mount:
        yield mount


def test_the_learner_names_a_full_disk_and_reports_its_checkpoint_behind(
        processes, ros_domain, checkpoint_disk):
    run_dir = checkpoint_disk.parent
    out_path = run_dir.parent / "run.out"
    client = RosClient("diagnostics_watch", ros_domain)
    statuses = []  # the learner's DiagnosticStatus reports, in order
    client.node.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda msg: statuses.extend(s for s in msg.status if s.name.endswith("/learner_node")),
        20)

    def checkpoint_values():
        return [(s.level, kv.value) for s in list(statuses) for kv in s.values
                if kv.key == "checkpoint"]

    try:
        run = processes.popen([RUN, REACH, "--run-dir", str(run_dir),
                               "--set", "learner_node.n_epochs=8",
                               "--set", "learner_node.n_cycles=2",
                               "--set", "learner_node.tensorboard=false"],
                              stdout=open(out_path, "w"), stderr=subprocess.STDOUT)
        wait_until(lambda: (checkpoint_disk / "latest.pt").exists(), 300,
                   what="the first epoch's latest.pt")
        fill_disk(checkpoint_disk)
        wait_until(lambda: any(BEHIND.match(v) for _, v in checkpoint_values()), 120,
                   what="the learner's /diagnostics saying the checkpoint is behind")
        behind = [(level, v) for level, v in checkpoint_values() if BEHIND.match(v)]
        assert all(level == DiagnosticStatus.WARN for level, _ in behind), behind
        held, at = map(int, BEHIND.match(behind[0][1]).groups())
        assert at > held, behind[0]
        (checkpoint_disk / "filler").unlink()  # space again: the next epoch's write succeeds
        wait_until(lambda: any(v.startswith("current: latest.pt holds epoch")
                               and int(v.split()[-1]) > at for _, v in checkpoint_values()),
                   120, what="the checkpoint current again")
        run.wait(timeout=300)
    finally:
        client.close()
    assert run.returncode == 0, out_path.read_text()[-3000:]
    last = checkpoint_values()[-1]
    assert last[0] == DiagnosticStatus.OK and last[1].startswith("current:"), last
    log = (run_dir / "logs" / "learner_node.log").read_text()
    # latest.pt's failed writes (the disk may fill between an epoch's latest.pt and its
    # best.pt, whose failure is logged too and names latest.pt as current).
    failures = [line for line in log.splitlines()
                if "could not write the checkpoint" in line and "latest.pt:" in line]
    assert failures, log[-3000:]
    assert "disk full: [Errno 28] No space left on device" in failures[0], failures[0]
    assert (f"a resume would start from epoch {held + 1} (latest.pt holds epoch {held})"
            in failures[0]), failures[0]
    assert "[ERROR]" in failures[0], failures[0]
    assert "it is current again" in log
    assert "inline_container" not in log and "Traceback" not in log
    assert not [p for p in os.listdir(checkpoint_disk) if p.endswith(".tmp")]
    assert [r["epoch"] for r in read_csv(run_dir / "progress.csv")] == list(range(8))


@pytest.fixture
def run_disk(tmp_path):
    """A 12 MB tmpfs for a whole run folder (FetchReach's checkpoints are 1.2 MB each)."""
    with tmpfs(tmp_path / "disk", 12) as mount:
        yield mount


def start_recorded_run(processes, run_dir, out_path, *settings):
    return processes.popen([RUN, REACH, "--run-dir", str(run_dir), "--record",
                            "--set", "learner_node.n_cycles=4", *settings],
                           stdout=open(out_path, "w"), stderr=subprocess.STDOUT)


def wait_for_first_checkpoint(run, run_dir, out_path) -> None:
    wait_until(lambda: (run_dir / "checkpoints" / "latest.pt").exists()
               or run.poll() is not None, 300, what="the first epoch's latest.pt")
    assert run.poll() is None, out_path.read_text()[-3000:]


def leftovers(folder) -> list[str]:
    """Partial files: temporaries, empty files (an episode-log segment, an event file)."""
    return [os.path.join(root, name) for root, _, names in os.walk(folder) for name in names
            if name.endswith(".tmp") or name.endswith(".reindex")
            or os.path.getsize(os.path.join(root, name)) == 0]


def test_a_full_disk_mid_run_restarts_nothing_and_loses_nothing(processes, run_disk, tmp_path):
    from test_recording import decoded

    from cdp_bridge.bag import run_bags
    from cdp_core.replay import read_held

    run_dir, out_path = run_disk / "run", tmp_path / "run.out"
    run = start_recorded_run(processes, run_dir, out_path, "--set", "learner_node.n_epochs=10")
    wait_for_first_checkpoint(run, run_dir, out_path)
    fill_disk(run_disk)
    # The console names each fault, from the nodes' /diagnostics (their logs are on the
    # full disk): the learner's checkpoint and the replay node's recording.
    wait_until(lambda: "learner_node: write failing: checkpoint behind" in out_path.read_text()
               and "replay_node: write failing:" in out_path.read_text()
               and "recording: stopped" in out_path.read_text(), 180,
               what="the console naming the learner's and the recording's faults")
    (run_disk / "filler").unlink()
    run.wait(timeout=400)
    out = out_path.read_text()
    assert run.returncode == 0, out[-4000:]
    assert "restarting" not in out and "stopped: the disk is full" not in out, out[-4000:]
    assert "stopped without writing" not in out, out[-4000:]  # every node's stop wrote all
    named = [line for line in out.splitlines() if "write failing: checkpoint behind" in line]
    assert "(disk full: [Errno 28] No space left on device (the checkpoint needs" in named[0]
    assert "learner_node: written again:" in out and "replay_node: written again:" in out
    rows = read_csv(run_dir / "progress.csv")
    assert [r["epoch"] for r in rows] == list(range(10))
    import torch

    assert torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=True)["epoch"] == 9
    # The bags (the cut one mended, then the one the recording resumed into), read by
    # rosbags, hold every episode the replay node stored, each once.
    bags = run_bags(str(run_dir / "bag"))
    assert len(bags) == 2, bags
    keys = [(m.source, int(m.incarnation), int(m.sequence)) for b in bags for m in decoded(b)]
    held, admission = read_held(str(run_dir / "checkpoints" / "replay.npz"), "FetchReach-v4")
    assert len(keys) == len(set(keys)) == held.buffer.stored_total > 0
    assert all(admission.holds(*key) for key in keys)
    assert not leftovers(run_dir), leftovers(run_dir)


def test_a_disk_that_stays_full_ends_the_run_with_the_reason(processes, run_disk, tmp_path):
    run_dir, out_path = run_disk / "run", tmp_path / "run.out"
    run = start_recorded_run(processes, run_dir, out_path, "--set", "learner_node.n_epochs=4",
                             "--set", "learner_node.final_write_wait_s=5.0")
    wait_for_first_checkpoint(run, run_dir, out_path)
    fill_disk(run_disk)
    run.wait(timeout=400)
    out = out_path.read_text()
    assert run.returncode == 74, out[-4000:]  # EXIT_UNSAVED: not a crash, not a success
    assert "restarting" not in out, out[-4000:]
    ended = [line for line in out.splitlines() if "training finished, but a full disk" in line]
    assert ended and "checkpoint behind: latest.pt holds epoch" in ended[0], out[-4000:]
    assert "disk full: [Errno 28]" in ended[0], ended
    # The replay node's stop could not write what it held either, and the console says so.
    assert "replay_node (pid" in out and "stopped without writing all it held: the disk is " \
        "full" in out, out[-3000:]
    import torch

    held = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=True)["epoch"]
    assert 0 <= held < 3  # intact, whatever epoch the disk filled after
    assert [r["epoch"] for r in read_csv(run_dir / "progress.csv")] == list(
        range(len(read_csv(run_dir / "progress.csv"))))  # whole rows, in order
    assert not [p for p in leftovers(run_dir) if p.endswith(".tmp")], leftovers(run_dir)


def test_a_node_that_cannot_start_on_a_full_disk_waits_for_room_uncounted(processes,
                                                                          run_disk, tmp_path):
    """The learner killed (-9) while the disk is full: its restart cannot write its
    incarnation, exits 75, and is started again only once there is room, not counted as a
    failure (with --max-restarts 1 a second counted failure would end the run)."""
    import signal

    from test_stack import pids_of

    run_dir, out_path = run_disk / "run", tmp_path / "run.out"
    run = start_recorded_run(processes, run_dir, out_path, "--set", "learner_node.n_epochs=6",
                             "--max-restarts", "1")
    wait_for_first_checkpoint(run, run_dir, out_path)
    fill_disk(run_disk)
    os.kill(pids_of(run_dir)["learner_node"], signal.SIGKILL)
    wait_until(lambda: "learner_node stopped: the disk is full" in out_path.read_text(), 120,
               what="the restarted learner stopping for the full disk")
    import time

    time.sleep(8)  # 40 of the supervisor's looks for room: none restarts it, the run waits
    out = out_path.read_text()
    assert run.poll() is None, out[-3000:]
    assert out.count("learner_node stopped: the disk is full") == 1, out[-3000:]
    (run_disk / "filler").unlink()
    run.wait(timeout=400)
    out = out_path.read_text()
    assert run.returncode == 0, out[-4000:]
    assert "has room again" in out and "starting learner_node" in out, out[-3000:]
    assert [r["epoch"] for r in read_csv(run_dir / "progress.csv")] == list(range(6))
    import torch

    assert torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=True)["epoch"] == 5
