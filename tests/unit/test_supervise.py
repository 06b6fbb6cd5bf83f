"""The supervisor's hang rule (cdp_tools.supervise.HangDetector), without processes."""
from __future__ import annotations

from cdp_tools.supervise import HangDetector


def test_a_node_is_hung_only_after_the_timeout_without_progress():
    d = HangDetector(timeout_s=10, startup_s=30)
    d.started("env_node_0", now=0.0)
    assert d.hung(25.0) == {}  # still within the start-up allowance
    assert "30 s after its start" in d.hung(31.0)["env_node_0"]
    d.report("env_node_0", now=31.5, loop_age_s=0.2)  # a late first report counts
    assert d.hung(40.0) == {}
    # Reports keep coming but the main loop no longer steps: hung once its age passes 10 s.
    for t in range(41, 52):
        d.report("env_node_0", now=float(t), loop_age_s=t - 40.0)
    assert d.hung(50.0) == {}
    assert "no progress" in d.hung(51.5)["env_node_0"]


def test_silence_counts_from_the_last_report():
    d = HangDetector(timeout_s=5, startup_s=60)
    d.started("replay_node", now=0.0)
    d.report("replay_node", now=2.0, loop_age_s=0.0)
    assert d.hung(6.9) == {}
    assert list(d.hung(7.1)) == ["replay_node"]


def test_a_restart_gets_the_start_up_allowance_again():
    d = HangDetector(timeout_s=5, startup_s=20)
    d.started("learner_node", now=0.0)
    d.report("learner_node", now=1.0, loop_age_s=0.0)
    d.started("learner_node", now=100.0)
    assert d.hung(115.0) == {}
    assert list(d.hung(121.0)) == ["learner_node"]


def test_reports_of_other_nodes_and_bad_ages_are_ignored():
    d = HangDetector(timeout_s=5, startup_s=5)
    d.report("env_node_9", now=1.0, loop_age_s=0.0)  # another host's node
    assert d.hung(100.0) == {}
    d.started("env_node_0", now=0.0)
    d.report("env_node_0", now=4.0, loop_age_s=float("nan"))
    d.report("env_node_0", now=4.0, loop_age_s=-3.0)
    assert d.hung(8.9) == {} and list(d.hung(9.1)) == ["env_node_0"]


CHILD = """
import os, signal, sys, time
name, log, linger, deaf = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4] == "1"
crash = sys.argv[5] == "1"
def stop(*_):
    with open(log, "a") as f:
        f.write(f"{name} SIGINT {time.monotonic()}\\n")
    time.sleep(linger)
    with open(log, "a") as f:
        f.write(f"{name} exit {time.monotonic()}\\n")
    if crash:  # what a segfault in native code at the stop does
        os.kill(os.getpid(), signal.SIGSEGV)
    sys.exit(0)
signal.signal(signal.SIGINT, signal.SIG_IGN if deaf else stop)
print("ready", flush=True)
while True:
    time.sleep(0.05)
"""


def test_the_env_nodes_stop_first_and_a_node_that_stays_is_killed_and_named(tmp_path, capsys):
    """At a run's end the replay node must still be taking episodes while the env nodes
    publish their last ones, so it gets its SIGINT only once they are gone."""
    import subprocess
    import sys

    from cdp_tools.supervise import Supervisor

    log = tmp_path / "signals"
    children = {"replay_node": (0.0, False, False), "env_node_0": (0.5, False, False),
                "env_node_1": (0.3, False, True), "learner_node": (0.0, True, False)}
    supervisor = Supervisor.__new__(Supervisor)
    supervisor.procs, supervisor.run_dir = {}, str(tmp_path)
    try:
        for name, (linger, deaf, crash) in children.items():
            proc = subprocess.Popen([sys.executable, "-c", CHILD, name, str(log), str(linger),
                                     "1" if deaf else "0", "1" if crash else "0"],
                                    stdout=subprocess.PIPE, text=True)
            assert proc.stdout.readline() == "ready\n"
            supervisor.procs[name] = proc
        supervisor.stop_all(grace_s=5.0)
    finally:
        for proc in supervisor.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    events = {}
    for line in log.read_text().splitlines():
        name, what, when = line.split()
        events[name, what] = float(when)
    last_env_exit = max(events["env_node_0", "exit"], events["env_node_1", "exit"])
    assert events["replay_node", "SIGINT"] >= last_env_exit, events
    assert supervisor.procs["learner_node"].returncode == -9  # it ignored SIGINT
    err = capsys.readouterr().err
    assert "learner_node (pid" in err and "did not stop within 5 s of SIGINT; killing it" in err
    # A node whose clean-up was cut short is named (what it was writing may be cut too);
    # those that exited 0 are not.
    assert f"env_node_1 (pid {supervisor.procs['env_node_1'].pid}) ended its stop with " \
           f"signal 11 (SIGSEGV); see {tmp_path}/logs/env_node_1.log" in err, err
    assert err.count("ended its stop") == 1, err


def test_write_faults_are_said_once_then_their_staleness_at_most_a_minute_apart(capsys):
    """The console lines of a node's /diagnostics write_fault: a new fault at once, the same
    fault growing staler at most every 60 s, its end once; an unchanged report says nothing."""
    from cdp_tools.supervise import WriteFaults

    faults = WriteFaults(every_s=60.0)
    behind = "checkpoint behind: latest.pt holds epoch 0, training is at epoch {} (disk full)"
    faults.report("learner_node", "", now=0.0)
    faults.report("learner_node", behind.format(1), now=1.0)
    faults.report("learner_node", behind.format(1), now=2.0)
    faults.report("learner_node", behind.format(2), now=30.0)  # staler, but 29 s later
    faults.report("learner_node", behind.format(3), now=62.0)
    faults.report("learner_node", behind.format(3) + "; tensorboard: 2 epochs not written",
                  now=63.0)
    faults.report("learner_node", None, now=64.0)  # a report without the key: no change
    faults.report("learner_node", "", now=70.0)
    out = capsys.readouterr()
    assert out.err.splitlines() == [
        "[run] learner_node: write failing: " + behind.format(1),
        "[run] learner_node: still failing: " + behind.format(3),
        "[run] learner_node: write failing: tensorboard: 2 epochs not written"]
    assert out.out.splitlines() == [
        "[run] learner_node: written again: checkpoint behind, tensorboard"]
