"""Every message fresh, on real processes: a process without the run's key records the run's
own messages and sends them again (at once, later, at 50 Hz, after a kill -9 of each node);
nothing the run collects, tests, counts or trains on changes."""
import os
import re
import signal
import subprocess
import threading
import time

import pytest

from cdp_core.auth import ensure_run_key
from cdp_core.replay import read_held
from cdp_core.training import read_csv
from cdp_bridge.convert import sample_request
from conftest import RUN_HER, assert_reach_learned, wait_until
from test_stack import (CYCLES, REACH, RUN, episodes_per_epoch, pids_of, run_namespace)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]


def result_key(r) -> tuple:
    return (r.source, r.incarnation, r.epoch, r.learner_incarnation, r.policy_sequence)


class Replayer:
    """Sends recorded messages again from a thread: `loop` at `hz`, round robin, and each
    new message of the `echo` lists once, as soon as it is seen (a copy of every genuine
    message, at once; the test's own copies come back to its subscription and are not
    copied again)."""

    def __init__(self, hz: float):
        self.hz = hz
        self.loop: list[tuple[object, object]] = []  # (publisher, message)
        self.echo: list[tuple[object, list]] = []  # (publisher, the list a subscription fills)
        self.sent = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self):
        echoed = [len(received) for _, received in self.echo]
        copied = set()
        k = 0
        while not self.stop.wait(1.0 / self.hz):
            for i, (pub, received) in enumerate(self.echo):
                for msg in received[echoed[i]:]:
                    if result_key(msg) not in copied:
                        copied.add(result_key(msg))
                        pub.publish(msg)
                        self.sent += 1
                echoed[i] = len(received)
            if self.loop:
                pub, msg = self.loop[k % len(self.loop)]
                pub.publish(msg)
                self.sent += 1
                k += 1


def answer_of(client, request, timeout: float = 90.0):
    """The answer to request, asked again every 5 s until one comes (a restarted server's
    service may still show its dead predecessor's endpoint for a while)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        future = client.call_async(request)
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        if done.wait(5.0) and future.result() is not None:
            return future.result()
        client.remove_pending_request(future)
    raise AssertionError(f"no answer from {client.srv_name} within {timeout} s")


def test_recorded_messages_sent_again_change_nothing_collected_tested_or_counted(
        processes, ros_client, tmp_path, measured):
    from cdp_msgs.msg import Episode, PolicyParams, TaskSpec, TestResult
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from cdp_msgs.srv import SampleBatch

    from cdp_bridge.auth import MessageAuth
    from cdp_bridge.convert import EPISODE_QOS, POLICY_QOS, REPORT_QOS
    from cdp_bridge.task import TASK_QOS, TASK_TOPIC

    run_dir = tmp_path / "replays"
    ns = run_namespace(run_dir)
    record = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
    policies = ros_client.subscribe(PolicyParams, f"{ns}/policy", record)
    results = ros_client.subscribe(TestResult, f"{ns}/test_results", record)
    episodes = ros_client.subscribe(Episode, f"{ns}/episodes", record)
    specs = ros_client.subscribe(TaskSpec, f"{ns}/{TASK_TOPIC}", TASK_QOS)
    node = ros_client.node
    task_pub = node.create_publisher(TaskSpec, f"{ns}/{TASK_TOPIC}", TASK_QOS)
    policy_pub = node.create_publisher(PolicyParams, f"{ns}/policy", POLICY_QOS)
    result_pub = node.create_publisher(TestResult, f"{ns}/test_results", REPORT_QOS)
    episode_pub = node.create_publisher(Episode, f"{ns}/episodes", EPISODE_QOS)
    out = tmp_path / "run.out"
    proc = processes.popen([RUN, REACH, "--run-dir", str(run_dir), "--workers", "2",
                            "--set", "learner_node.n_epochs=5"],
                           stdout=open(out, "w"), stderr=-2)
    csv = run_dir / "progress.csv"

    def epochs():
        return len(read_csv(csv)) if csv.exists() else 0

    wait_until(lambda: epochs() >= 1 and len(results) >= 2, 300,
               what="epoch 0 done and its two test results recorded")
    # The recording: the untrained actor (publication 0), epoch 0's test request and its
    # two results, the run's first episodes and the env nodes' TaskSpecs; then each new
    # result at once.
    first_policy = next(p for p in policies if p.sequence == 0)
    test_request = next(p for p in policies if p.test_epoch == 0)
    recorded_episodes = list(episodes[:20])
    recorded_keys = {(e.source, e.incarnation, e.sequence) for e in recorded_episodes}
    replay = Replayer(hz=50)
    replay.loop = ([(policy_pub, first_policy), (policy_pub, test_request)]
                   + [(result_pub, r) for r in results[:2]]
                   + [(episode_pub, e) for e in recorded_episodes[:4]]
                   + [(task_pub, spec) for spec in specs[:2]])  # harmless repeats
    replay.echo = [(result_pub, results)]
    n_before = len(episodes)
    replay.thread.start()

    # A service request of the run (made with its key here: what a recording of the
    # learner's request holds), answered once by the replay node before its kill.
    sample = node.create_client(SampleBatch, f"{ns}/sample_batch")
    run_auth = MessageAuth(ensure_run_key(str(run_dir)))
    for victim, after in (("env_node_0", 2), ("learner_node", 3), ("replay_node", 4)):
        wait_until(lambda: epochs() >= after, 400, what=f"{after} epochs")
        if victim == "replay_node":
            recorded_request = run_auth.sign(sample_request(64, RUN_HER))
            assert ros_client.call(sample, recorded_request).success
        pid = pids_of(run_dir)[victim]
        os.kill(pid, signal.SIGKILL)
        wait_until(lambda: pids_of(run_dir)[victim] != pid, 60, what=f"{victim} restarted")
        # What it recorded before the kill, sent again to the restarted node: all of it.
        replay.loop += [(policy_pub, p) for p in policies[-3:]]
        replay.loop += [(episode_pub, e) for e in episodes[-4:]
                        if (e.source, e.incarnation, e.sequence) not in recorded_keys]
        recorded_keys |= {(e.source, e.incarnation, e.sequence) for e in episodes[-4:]}
    # The recorded request sent again to the restarted replay node: refused, it was made
    # before that process started (the restarted node remembers no nonce of its predecessor).
    again = answer_of(sample, recorded_request)
    assert not again.success and "before this node started" in again.message, again.message
    assert proc.wait(timeout=700) == 0, out.read_text()[-3000:]
    replay.stop.set()
    replay.thread.join(timeout=5)
    measured(f"recorded messages sent again: {replay.sent}")
    text = out.read_text()
    for victim in ("env_node_0", "learner_node", "replay_node"):
        assert f"{victim} exited with code -9; restarting it" in text

    logs = {name: (run_dir / "logs" / f"{name}.log").read_text()
            for name in ("env_node_0", "env_node_1", "learner_node", "replay_node")}
    # Collected: no genuine episode after the replay began used a recorded (old) policy.
    # Versions up to 9 are epoch 0's; the restarted learner resumes at a later epoch's end.
    genuine = [e for e in episodes[n_before:]
               if (e.source, e.incarnation, e.sequence) not in recorded_keys]
    assert genuine and all(e.policy_version == -1 or e.policy_version >= CYCLES
                           for e in genuine), sorted({e.policy_version for e in genuine})
    assert "stale: incarnation" in logs["env_node_0"] + logs["env_node_1"]
    restarted = logs["env_node_0"].split("restart 1 of env_node_0")[1]
    assert "the learner's current policy: incarnation" in restarted, restarted[-2000:]
    # Tested: each env node ran each epoch's test once (the killed one at most once more,
    # for the test that was current when it came back), never epoch 0's again.
    for name in ("env_node_0", "env_node_1"):
        runs = re.findall(r"epoch (\d+) test: success", logs[name])
        per_epoch = {e: runs.count(e) for e in set(runs)}
        assert per_epoch.get("0") == 1, (name, per_epoch)
        assert all(n <= 2 for n in per_epoch.values()), (name, per_epoch)
    # Counted: each epoch's success is its test's two results, one per env node, to the
    # learner that finished the epoch (asked once or, if a request was lost, again).
    rows = read_csv(csv)
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3, 4]
    for row in rows:
        epoch = int(row["epoch"])
        answers = [r for r in results if r.epoch == epoch]
        last = max(r.learner_incarnation for r in answers)
        first = {}
        for r in answers:
            if r.learner_incarnation == last:
                first.setdefault(r.source, r)
        assert sorted(first) == ["env_node_0", "env_node_1"], (epoch, first)
        total = sum(r.episodes for r in first.values())
        rate = sum(r.success_rate * r.episodes for r in first.values()) / total
        assert int(row["test_episodes"]) == total == 10, row
        assert abs(float(row["test_success_rate"]) - rate) < 1e-6, (row, rate)
    assert "duplicate: 'env_node_" in logs["learner_node"]
    assert "stale: answers epoch 0" in logs["learner_node"]
    # Trained on: each epoch took its own cycles' episodes (the update-to-data ratio held).
    assert all(abs(n - CYCLES * 4) <= 4 for n in episodes_per_epoch(rows)), rows
    assert_reach_learned(rows)
    # Stored: recorded episodes sent again, also to the restarted replay node and learner,
    # were refused as duplicates; none of them is held twice.
    for name in ("replay_node", "learner_node"):
        after_restart = logs[name].split(f"restart 1 of {name}")[1]
        assert "duplicate: episode" in after_restart, (name, after_restart[-2000:])
    memory, _ = read_held(str(run_dir / "checkpoints" / "replay.npz"), "FetchReach-v4")
    o = memory.buffer.o[:memory.buffer.size].reshape(memory.buffer.size, -1)
    assert len({row.tobytes() for row in o}) == memory.buffer.size
    # Bounded log volume: the refusals of thousands of messages take a few lines, the
    # first of each kind and then a summary per 10 s of each counter (as the flood's), so
    # the bound grows with the run's wall time, which load stretches.
    wall = float(rows[-1]["wall_time_s"]) + 120  # the start, and the kills' restarts
    for name, text in logs.items():
        lines = sum(1 for line in text.splitlines() if "refused" in line)
        measured(f"{name}: {lines} log lines about refusals over {wall:.0f} s")
        assert lines <= 40 + 2 * wall / 10, (name, lines)


def test_a_flood_of_every_kind_loses_no_episode_and_logs_a_few_lines_once(processes, tmp_path,
                                                                          measured):
    """One keyless process floods the run's episodes topic as fast as it can with unsigned,
    forged, varied-name and recorded episodes, through a FetchReach run's epoch until its
    last cycles. Every episode the env node published is held by the replay node (but the
    last few, on their way when the run stopped); each node's refusals take a bounded number
    of log lines, each written once (no second copy under logs/ros)."""
    import json
    import sys

    from cdp_bridge.auth import MessageAuth

    run_dir = tmp_path / "flood"
    ns = run_namespace(run_dir)
    run_id = MessageAuth(ensure_run_key(str(run_dir))).run_id
    out = tmp_path / "run.out"
    # Under the flood a cycle takes 15-20 s instead of 1-2; two cycles of it and two after
    # (the flood ends with the epoch's last cycles).
    cycles = 4
    proc = processes.popen([RUN, REACH, "--run-dir", str(run_dir),
                            "--set", "learner_node.n_epochs=1",
                            "--set", f"learner_node.n_cycles={cycles}"],
                           stdout=open(out, "w"), stderr=-2)
    flooder = processes.popen([sys.executable, "-m", "cdp_tools.flood", ns, run_id,
                               "unsigned,forged,varied_names,recorded"],
                              stdout=subprocess.PIPE, text=True)
    # The flood ends with the epoch's last cycles: what the replay node holds at the end is
    # then what the stack kept, not the flood's backlog in its queue when it was stopped.
    learner_log = run_dir / "logs" / "learner_node.log"
    wait_until(lambda: learner_log.exists() and f"cycle {cycles - 2}/{cycles}"
               in learner_log.read_text(), 700, what="the epoch's last cycles")
    flooder.send_signal(signal.SIGINT)
    assert proc.wait(timeout=300) == 0, out.read_text()[-3000:]
    printed = flooder.communicate(timeout=60)[0].strip().splitlines()
    assert printed, "the flooder reported nothing"
    report = json.loads(printed[-1])
    measured(f"flood: {report['sent']} episodes in {report['seconds']} s "
             f"({report['per_s']}/s)")
    assert report["sent"] > 1000, report
    logs = {name: (run_dir / "logs" / f"{name}.log").read_text()
            for name in ("env_node_0", "learner_node", "replay_node")}
    published = int(re.findall(r"stopping: published (\d+) episodes", logs["env_node_0"])[-1])
    _, admission = read_held(str(run_dir / "checkpoints" / "replay.npz"), "FetchReach-v4")
    held = {src: seen.prefix for (src, _), seen in admission.seen.items()}
    measured(f"env_node_0 published {published}, the replay node holds {held}")
    # The env node stops first and the replay node goes on taking episodes meanwhile; the
    # env node may have sent up to max_policy_lag + 1 batches (4 episodes) after the epoch,
    # some of which can still be on their way when the replay node stops.
    assert 0 <= published - held["env_node_0"] <= 4, (published, held)
    assert all(not seen.above for seen in admission.seen.values())  # no gap
    assert list(held) == ["env_node_0"]  # nothing of the flood
    rows = read_csv(run_dir / "progress.csv")
    assert all(abs(n - cycles * 2) <= 2 for n in episodes_per_epoch(rows)), rows
    # Bounded volume: the first refusal of each kind, then a summary line per 10 s for
    # each of a node's two refusal counters (not the run's; the run's own but not taken).
    wall = float(rows[-1]["wall_time_s"]) + 60  # and the start
    for name, text in logs.items():
        lines = sum(1 for line in text.splitlines() if "refused" in line)
        measured(f"{name}: {text.count(chr(10))} log lines ({lines} about refusals), "
                 f"{len(text.encode())} bytes, over {wall:.0f} s")
        assert lines <= 12 + 2 * wall / 10, (name, lines)
    ros_logs = run_dir / "logs" / "ros"
    assert not ros_logs.exists() or not any(p.is_file() for p in ros_logs.rglob("*")), \
        sorted(ros_logs.rglob("*"))
