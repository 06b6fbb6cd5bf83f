"""A full disk under a live learner node: its checkpoints/ on a small tmpfs, filled up once
latest.pt of the first epoch is written. The learner logs the cause (disk full) and the
epoch a resume would start from, its /diagnostics report says the checkpoint is behind (at
level WARN) while the disk is full, and current again (OK) once a write succeeds."""
import errno
import os
import re
import subprocess

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

from cdp_core.training import read_csv
from conftest import ROOT, RosClient, wait_until

RUN = os.path.join(ROOT, "scripts", "run.sh")
REACH = os.path.join(ROOT, "config", "FetchReach-v4.yaml")
pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]
BEHIND = re.compile(r"behind: latest\.pt holds epoch (\d+), training is at epoch (\d+) "
                    r"\(disk full: \[Errno 28\] No space left on device")


@pytest.fixture
def checkpoint_disk(tmp_path):
    """RUN_DIR/checkpoints on a 16 MB tmpfs (the rest of the run folder is not on it)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mount = tmp_path / "run" / "checkpoints"
    mount.mkdir(parents=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def fill(folder) -> None:
    fd = os.open(os.path.join(folder, "filler"), os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        for chunk in (1 << 20, 1 << 16, 1 << 12):
            try:
                while True:
                    os.write(fd, bytes(chunk))
            except OSError as err:
                assert err.errno == errno.ENOSPC, err
    finally:
        os.close(fd)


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
        fill(checkpoint_disk)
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
