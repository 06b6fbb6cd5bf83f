"""bench_policy_node on real processes: it refuses to start beside another policy node on its
domain, and ends in bounded time with every process it started stopped, also when the
node's answers stop (its node frozen with SIGSTOP mid-run). The figures it prints are the
machine's, not checked here (tests check correctness, not timing)."""
import os
import signal
import subprocess
import sys
import threading

import pytest

from conftest import ROOT, marked_pids, wait_until
from test_policy_node_trust import reach_onnx, start_node  # noqa: F401  (fixture)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]
BENCH = [sys.executable, os.path.join(ROOT, "bench", "bench_policy_node.py")]


def test_the_bench_refuses_to_start_beside_another_policy_node(processes, reach_onnx, tmp_path):
    node = start_node(processes, reach_onnx, tmp_path / "policy.log")
    wait_until(lambda: "unconfigured" in (tmp_path / "policy.log").read_text(), 60,
               what="the other policy node up")
    out = processes.run([*BENCH, "--out", str(tmp_path / "r.json")], timeout=120)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "refused: /policy_node already on ROS domain" in out.stderr
    assert not (tmp_path / "r.json").exists()
    node.send_signal(signal.SIGINT)
    assert node.wait(timeout=30) == 0


def test_the_bench_ends_and_stops_its_node_when_the_answers_stop(processes, tmp_path):
    bench = processes.popen([*BENCH, "--rates", "50", "--steps", "1000", "--max-seconds",
                             "240", "--out", str(tmp_path / "r.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(bench.stdout), daemon=True)
    reader.start()

    def bench_node():
        found = subprocess.run(["pgrep", "-f", "lib/cdp_policy_node/policy_node.*"
                                "bench_policy_node_.*FetchPush"], capture_output=True,
                               text=True).stdout.split()
        ours = set(marked_pids(processes.token))  # this test's processes only
        return [int(pid) for pid in found if int(pid) in ours and int(pid) != bench.pid]

    wait_until(bench_node, 120, what="the bench's policy node")
    frozen = bench_node()
    # Frozen once it answers (matched, in the warm-up), so that it is its answers that stop.
    wait_until(lambda: "FetchPush-v4: matched; warming up" in "".join(lines), 120,
               what="the bench matched with its node")
    for pid in frozen:
        os.kill(pid, signal.SIGSTOP)
    assert bench.wait(timeout=200) == 0
    reader.join(timeout=10)
    text = "".join(lines)
    assert "answers stopped at" in text, text
    assert "(answers stopped)" in text and "HandManipulateBlock-v1:" in text, text
    for pid in frozen:  # the frozen node was stopped by the bench itself (SIGKILL)
        assert not os.path.exists(f"/proc/{pid}") or _zombie(pid), pid


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True
