"""The project's `ros2 lifecycle` and `ros2 action` verbs against a live policy node: its state
and transitions read and driven (a transition its state does not offer refused), its ReachGoal
action listed, described, and sent a goal with feedback and a result, and canceled by Ctrl-C."""
import signal
import subprocess
import threading

import pytest

from cdp_msgs.msg import PolicyCommand  # noqa: F401  (the robot's command type, built)
from conftest import wait_until
from test_policy_node_trust import Robot, reach_onnx, start_node  # noqa: F401  (fixture)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]
GOAL = "{desired_goal: [1.3, 0.75, 0.55], max_steps: %d}"


def ros2(processes, *args, timeout=60):
    return processes.run(["ros2", *args], timeout=timeout)


def ok(out):
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


class Feeder:
    """The robot's observations at about 50 Hz in a thread, each a new sequence number."""

    def __init__(self, robot):
        self.robot, self.stop = robot, threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self):
        seq = 1
        while not self.stop.wait(0.02):
            self.robot.observe(seq)
            seq += 1

    def close(self):
        self.stop.set()
        self.thread.join(timeout=5)


def test_lifecycle_and_action_verbs_against_a_live_policy_node(processes, reach_onnx, ros_client,
                                                              tmp_path):
    log = tmp_path / "policy.log"
    start_node(processes, reach_onnx, log, "max_observation_age_s:=0.0", "watchdog_s:=0.0")
    wait_until(lambda: "/policy_node" in ros2(processes, "lifecycle", "nodes").stdout, 60,
               interval=0.5, what="the policy node among the lifecycle nodes")
    assert ok(ros2(processes, "lifecycle", "get", "/policy_node")) == "unconfigured [1]\n"
    listed = ok(ros2(processes, "lifecycle", "list", "/policy_node"))
    assert "- configure [1]\n\tStart: unconfigured\n\tGoal: configuring" in listed
    assert "activate" not in listed
    whole = ok(ros2(processes, "lifecycle", "list", "/policy_node", "-a"))
    assert "- activate [3]" in whole and "transition_success" in whole

    refused = ros2(processes, "lifecycle", "set", "/policy_node", "activate")
    assert refused.returncode == 1
    assert refused.stderr.strip() == ("Unknown transition requested, available ones are: "
                                      "configure [1], shutdown [5]")
    assert ok(ros2(processes, "lifecycle", "set", "/policy_node", "configure")) == \
        "Transitioning successful\n"
    assert ok(ros2(processes, "lifecycle", "get", "policy_node")) == "inactive [2]\n"
    assert ok(ros2(processes, "lifecycle", "set", "/policy_node", "3")) == \
        "Transitioning successful\n"  # by id
    assert ok(ros2(processes, "lifecycle", "get")) == "/policy_node: active [3]\n"
    missing = ros2(processes, "lifecycle", "get", "/no_such_node", "--timeout", "1")
    assert missing.returncode == 1 and "not a lifecycle node" in missing.stderr

    assert ok(ros2(processes, "action", "list")) == "/reach_goal\n"
    assert ok(ros2(processes, "action", "list", "-t")) == \
        "/reach_goal [cdp_msgs/action/ReachGoal]\n"
    assert ok(ros2(processes, "action", "list", "-c")) == "1\n"
    info = ok(ros2(processes, "action", "info", "/reach_goal", "-t"))
    # (Clients: a participant of an earlier test on this domain id may still be remembered.)
    assert info.startswith("Action: /reach_goal\nAction clients: ") and info.endswith(
        "Action servers: 1\n    /policy_node [cdp_msgs/action/ReachGoal]\n"), info

    robot = Robot(ros_client)
    robot.matched()
    feeder = Feeder(robot)
    try:
        sent = ok(ros2(processes, "action", "send_goal", "/reach_goal",
                       "cdp_msgs/action/ReachGoal", GOAL % 5, "--feedback"))
        assert "Waiting for an action server to become available..." in sent
        assert "Sending goal:\n     desired_goal:" in sent and "Goal accepted with ID: " in sent
        assert sent.count("Feedback:\n    distance: ") >= 1, sent
        assert "Result:\n    success: " in sent and "    steps: 5\n" in sent
        assert "    outcome: step limit" in sent or "    outcome: reached" in sent
        assert sent.rstrip().endswith("Goal finished with status: SUCCEEDED"), sent

        # A goal the node refuses (of another size): aborted, with the node's reason.
        bad = ros2(processes, "action", "send_goal", "/reach_goal", "cdp_msgs/action/ReachGoal",
                   "{desired_goal: [1.0]}")
        assert bad.returncode == 1 and "Goal finished with status: ABORTED" in bad.stdout
        assert "outcome: 'refused: the goal has 1 values, the task''s goals 3'" in bad.stdout

        # Ctrl-C cancels the goal and waits for its result.
        long_goal = processes.popen(["ros2", "action", "send_goal", "/reach_goal",
                                     "cdp_msgs/action/ReachGoal", GOAL % 1_000_000, "-f"],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        lines = []
        reader = threading.Thread(target=lambda: lines.extend(long_goal.stdout), daemon=True)
        reader.start()
        wait_until(lambda: sum(line.startswith("Feedback:") for line in lines) >= 3, 60,
                   what="the long goal's feedback")
        long_goal.send_signal(signal.SIGINT)
        assert long_goal.wait(timeout=30) == 0, long_goal.stderr.read()
        reader.join(timeout=10)
        text = "".join(lines)
        assert "Canceling goal..." in text and "    outcome: canceled" in text, text[-2000:]
        assert text.rstrip().endswith("Goal finished with status: CANCELED")
        wait_until(lambda: any(c.hold and c.reason == "canceled" for c in robot.commands), 30,
                   what="the hold action after the cancel")
    finally:
        feeder.close()
    assert ok(ros2(processes, "lifecycle", "set", "/policy_node", "deactivate")) == \
        "Transitioning successful\n"
    assert "Traceback" not in log.read_text()
