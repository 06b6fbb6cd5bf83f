"""The policy node as a robot's controller must be able to trust it, on real processes: every
lifecycle transition answered, a goal that ends by its own budget whatever the robot sends,
sequence order kept, nothing dropped unseen (counters on /diagnostics), logs throttled by
kind, and bad parameters refused in one line. The policy is an untrained FetchReach actor,
exported: what is tested is the node, not what the actor learned."""
import dataclasses
import re
import signal
import subprocess
import threading
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.action import ActionClient

from cdp_bridge.control import COMMAND_TOPIC, CONTROL_QOS, OBSERVATION_TOPIC
from cdp_core.config import PolicyNodeConfig, RunIdentityConfig, SimRobotConfig
from cdp_msgs.action import ReachGoal
from cdp_msgs.msg import GoalObservation, PolicyCommand
from conftest import task_spec_of, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]
TASK = "FetchReach-v4"
GOAL = [1.3, 0.75, 0.55]


@pytest.fixture(scope="module")
def reach_onnx(tmp_path_factory):
    """An untrained FetchReach actor (seeded), exported as the node's policy file."""
    from cdp_core.agent import Agent
    from cdp_core.config import AgentConfig
    from cdp_core.export import PolicyInfo, export_onnx

    task = task_spec_of(TASK)
    agent = Agent(task.episode, AgentConfig(hidden_size=32), seed=3)
    path = str(tmp_path_factory.mktemp("policy") / "reach.onnx")
    export_onnx(agent.snapshot(5), PolicyInfo(task, 5, 0, agent.algorithm), path)
    return path


def start_node(processes, onnx, log, *params):
    args = ["ros2", "run", "cdp_policy_node", "policy_node", "--ros-args",
            "-p", f"policy_file:={onnx}"]
    for p in params:
        args += ["-p", p]
    return processes.popen(args, stdout=open(log, "w"), stderr=subprocess.STDOUT)


class Robot:
    """An independent robot in the test process: publishes observations, collects commands,
    /diagnostics and the node's lifecycle services."""

    def __init__(self, ros_client):
        self.client = ros_client
        node = ros_client.node
        self.pub = node.create_publisher(GoalObservation, OBSERVATION_TOPIC, CONTROL_QOS)
        # A deep queue of its own (reliable, as the node publishes): the test counts every
        # command the node sent, and a queue of 4 lost one in a burst on a loaded machine.
        self.commands = ros_client.subscribe(PolicyCommand, COMMAND_TOPIC)
        self.diagnostics = ros_client.subscribe(DiagnosticArray, "/diagnostics")
        self.change = node.create_client(ChangeState, "/policy_node/change_state")
        self.state = node.create_client(GetState, "/policy_node/get_state")

    def matched(self):
        """DDS matching, and the node active (autostart configures after it subscribes)."""
        wait_until(lambda: self.pub.get_subscription_count() > 0
                   and self.client.node.count_publishers(COMMAND_TOPIC) > 0, 60,
                   what="DDS matching with the policy node")
        wait_until(lambda: self.state_label() == "active", 60, what="the node active")

    def observe(self, seq, age_s=0.0, o=None, ag=None, g=None):
        msg = GoalObservation(sequence=seq)
        now = self.client.node.get_clock().now().nanoseconds - int(age_s * 1e9)
        msg.stamp.sec, msg.stamp.nanosec = divmod(now, 1_000_000_000)
        msg.observation = [0.5] * 10 if o is None else o
        msg.achieved_goal = [1.3, 0.7, 0.5] if ag is None else ag
        msg.desired_goal = GOAL if g is None else g
        self.pub.publish(msg)

    def answered(self, seq, timeout=30):
        wait_until(lambda: any(c.sequence == seq for c in list(self.commands)), timeout,
                   what=f"the command for observation {seq}")

    def transition(self, tid=0, label=""):
        return self.client.call(self.change, ChangeState.Request(
            transition=Transition(id=tid, label=label)), timeout=10).success

    def state_label(self):
        return self.client.call(self.state, GetState.Request(), timeout=10).current_state.label

    def counters(self):
        """The policy node's newest /diagnostics values."""
        for array in reversed(list(self.diagnostics)):
            for status in array.status:
                if status.name == "/policy_node":
                    return {kv.key: kv.value for kv in status.values}
        return {}

    def settled(self, key, timeout=30):
        """Until the counter reads the same in two /diagnostics reports in a row."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            reports = len(self.diagnostics)
            before = self.counters().get(key)
            wait_until(lambda: len(self.diagnostics) >= reports + 2, 10, what="two reports")
            if before is not None and self.counters().get(key) == before:
                return
        raise AssertionError(f"{key} still changing after {timeout} s")

    def counters_when(self, predicate, timeout=30, what="the counters"):
        wait_until(lambda: (c := self.counters()) and predicate(c), timeout, what=what)
        return self.counters()


def n(counters, key):
    return int(counters.get(key, "-1"))


def test_every_lifecycle_transition_is_answered_and_an_invalid_one_refused(
        processes, reach_onnx, ros_client, tmp_path):
    log = tmp_path / "policy.log"
    node = start_node(processes, reach_onnx, log)
    robot = Robot(ros_client)
    T = Transition
    steps = [  # (transition id or label, answered success, state after)
        (T.TRANSITION_DEACTIVATE, False, "unconfigured"),
        (T.TRANSITION_ACTIVATE, False, "unconfigured"),
        (T.TRANSITION_CONFIGURE, True, "inactive"),
        (T.TRANSITION_CONFIGURE, False, "inactive"),
        (T.TRANSITION_DEACTIVATE, False, "inactive"),
        (T.TRANSITION_ACTIVATE, True, "active"),
        (T.TRANSITION_CONFIGURE, False, "active"),
        (T.TRANSITION_ACTIVATE, False, "active"),
        (T.TRANSITION_CLEANUP, False, "active"),
        ("fly", False, "active"),  # no such label
        (0, False, "active"),  # TRANSITION_CREATE: never a service's to ask
        (250, False, "active"),  # no such id
        ("deactivate", True, "inactive"),
        (T.TRANSITION_DEACTIVATE, False, "inactive"),
        (T.TRANSITION_ACTIVATE, True, "active"),
    ]
    for wanted, success, after in steps:
        answer = (robot.transition(label=wanted) if isinstance(wanted, str)
                  else robot.transition(tid=wanted))
        assert answer == success, (wanted, log.read_text()[-2000:])
        assert node.poll() is None, log.read_text()[-3000:]
        assert robot.state_label() == after, wanted
    # Still acting after every refusal.
    robot.matched()
    robot.observe(1)
    robot.answered(1)
    assert not [c for c in robot.commands if c.sequence == 1][0].hold
    text = log.read_text()
    assert "transition deactivate [4] refused: the node is unconfigured, which allows" in text
    assert "transition configure [1] refused: the node is active" in text
    assert "Traceback" not in text and "RCLError" not in text, text
    node.send_signal(signal.SIGINT)
    assert node.wait(timeout=30) == 0


def send_goal(ros_client, goal, max_steps):
    client = ActionClient(ros_client.node, ReachGoal, "reach_goal")
    assert client.wait_for_server(timeout_sec=60)
    accepted = threading.Event()
    future = client.send_goal_async(ReachGoal.Goal(desired_goal=goal, max_steps=max_steps))
    future.add_done_callback(lambda _: accepted.set())
    assert accepted.wait(30)
    handle = future.result()
    assert handle.accepted
    done = threading.Event()
    result = handle.get_result_async()
    result.add_done_callback(lambda _: done.set())
    return done, result


def feed_until(robot, done, first_seq, timeout=30.0, period=0.02, **fields):
    """Observations every period until the goal is done (or timeout): how many were sent."""
    seq, deadline = first_seq, time.monotonic() + timeout
    while not done.is_set() and time.monotonic() < deadline:
        robot.observe(seq, **fields)
        seq += 1
        done.wait(period)
    return seq - first_seq


def test_a_goal_ends_by_its_own_budget_whatever_the_robot_sends(processes, reach_onnx,
                                                                 ros_client, tmp_path):
    log = tmp_path / "policy.log"
    start_node(processes, reach_onnx, log, "autostart:=true", "answer_observations:=false",
               "max_observation_age_s:=0.5", "watchdog_s:=1.0")
    robot = Robot(ros_client)
    robot.matched()

    # Observations 3 s old (a skewed clock): every step held, and the 10 steps are spent.
    done, result = send_goal(ros_client, GOAL, 10)
    sent = feed_until(robot, done, 1, age_s=3.0)
    assert done.is_set(), f"the goal did not end after {sent} held observations"
    r = result.result().result
    # 3 s and the way here (more on a loaded machine); 10 held, the one that ends it and
    # those in flight sent (a whole stream would be 1,500 in the 30 s feed_until allows).
    assert re.match(r"observations refused: observation 3\.\d+ s old \(more than 0\.5 s\)",
                    r.outcome) and r.steps == 0, r
    assert sent < 1000, sent

    # Observations of another size: held, and the budget ends it with that reason.
    done, result = send_goal(ros_client, GOAL, 10)
    sent = feed_until(robot, done, 1000, o=[0.5] * 9)
    r = result.result().result
    assert done.is_set() and r.outcome == "observations refused: observation has 9 values, " \
                                          "the task 10", r

    # A robot that goes silent mid-goal: the watchdog ends it, with the steps taken. (An
    # observation that comes between the goal's acceptance and its start gets no command:
    # the robot sends until the goal's commands come.)
    done, result = send_goal(ros_client, GOAL, 10_000)

    def goal_commands():
        return [c for c in list(robot.commands) if c.sequence >= 2000 and not c.hold]

    seq, deadline = 2000, time.monotonic() + 30
    while len(goal_commands()) < 5 and time.monotonic() < deadline:
        robot.observe(seq)
        seq += 1
        time.sleep(0.02)
    assert len(goal_commands()) >= 5
    assert done.wait(15), "the goal of a silent robot did not end"
    r = result.result().result
    assert r.outcome == "observations stopped" and r.steps == len(goal_commands()), r

    # A goal started while the robot is already silent (the watchdog fired before it).
    done, result = send_goal(ros_client, GOAL, 10)
    assert done.wait(15), "a goal with no observation at all did not end"
    assert result.result().result.outcome == "observations stopped"
    counters = robot.counters_when(lambda c: n(c, "late_observations") >= 10)
    assert n(counters, "held_observations") >= 20, counters


def test_a_goal_ends_by_its_time_limit(processes, reach_onnx, ros_client, tmp_path):
    log = tmp_path / "policy.log"
    start_node(processes, reach_onnx, log, "autostart:=true", "answer_observations:=false",
               "max_observation_age_s:=0.0", "goal_timeout_s:=1.0")
    robot = Robot(ros_client)
    robot.matched()
    done, result = send_goal(ros_client, GOAL, 100_000)
    feed_until(robot, done, 1, timeout=20)
    assert done.is_set()
    assert result.result().result.outcome == "time limit"


def test_sequence_order_repeats_and_backwards_are_refused_a_restart_starts_anew(
        processes, reach_onnx, ros_client, tmp_path):
    log = tmp_path / "policy.log"
    start_node(processes, reach_onnx, log, "autostart:=true", "max_observation_age_s:=0.0",
               "watchdog_s:=1.0")
    robot = Robot(ros_client)
    robot.matched()
    robot.observe(5)
    robot.answered(5)
    robot.observe(3)  # backwards
    robot.observe(5)  # repeated
    robot.observe(5, o=[0.1] * 10)  # repeated with another observation
    robot.observe(6)
    robot.answered(6)
    robot.observe(0)  # a restarted robot counts from 0 again
    robot.answered(0)
    robot.observe(0)  # a repeat of 0 is a repeat
    robot.observe(1)
    robot.answered(1)
    # The robot falls silent past the watchdog and comes back counting from 1 (its 0 lost):
    # after the watchdog any sequence starts anew.
    wait_until(lambda: any(c.reason == "observations stopped" for c in robot.commands), 10,
               what="the watchdog's hold")
    robot.observe(1)
    robot.answered(1)
    wait_until(lambda: sum(c.sequence == 1 for c in robot.commands) == 2, 10,
               what="the second command for 1")
    by_seq = [c.sequence for c in robot.commands if c.reason != "observations stopped"]
    assert by_seq == [5, 6, 0, 1, 1], by_seq  # no command for any refused observation
    assert not any(c.hold for c in robot.commands if c.reason != "observations stopped")
    counters = robot.counters_when(lambda c: n(c, "refused_observations") == 4
                                   and n(c, "restarts") == 2, what="4 refused, 2 restarts")
    assert n(counters, "acted_observations") == 5 and n(counters, "dropped_observations") == 0
    text = log.read_text()
    assert "observation refused: sequence 3 is not above 5, the last acted on" in text
    assert "sequence starts anew at 0" in text


def test_nothing_dropped_unseen_every_observation_is_counted(processes, reach_onnx, ros_client,
                                                             tmp_path):
    log = tmp_path / "policy.log"
    start_node(processes, reach_onnx, log, "autostart:=true", "max_observation_age_s:=0.0",
               "watchdog_s:=0.0", "observation_queue_depth:=1")
    robot = Robot(ros_client)
    robot.matched()
    robot.observe(1)
    robot.answered(1)
    burst = 400
    for seq in range(2, burst + 2):  # far faster than the node answers, into a queue of 1
        robot.observe(seq)
    last = burst + 2
    # The last one alone, once the burst is through: its gap counts what was lost before it.
    robot.settled("received_observations")
    robot.observe(last)
    robot.answered(last)
    c = robot.counters_when(lambda c: n(c, "received_observations") + n(
        c, "dropped_observations") == last, what="every observation received or dropped")
    commands = [m for m in robot.commands if m.sequence >= 1]
    assert n(c, "acted_observations") + n(c, "held_observations") == len(commands)
    assert n(c, "received_observations") == len(commands) + n(c, "refused_observations") + n(
        c, "skipped_observations") + n(c, "inactive_observations") + n(
        c, "unanswered_observations")
    assert n(c, "dropped_observations") > 0, c  # a queue of 1 cannot take a 400 burst
    assert c["observation_queue_depth"] == "1"
    assert "observations never received before sequence" in log.read_text()


def test_late_observations_are_logged_by_kind_not_by_text(processes, reach_onnx, ros_client,
                                                          tmp_path):
    log = tmp_path / "policy.log"
    start_node(processes, reach_onnx, log, "autostart:=true", "max_observation_age_s:=0.5")
    robot = Robot(ros_client)
    robot.matched()
    started = time.monotonic()
    for seq in range(1, 41):  # each a different age: a different text, one kind
        robot.observe(seq, age_s=2.0 + seq * 0.013)
        robot.answered(seq)
    took = time.monotonic() - started
    assert all(c.hold and "s old" in c.reason for c in robot.commands)
    lines = [line for line in log.read_text().splitlines() if "hold: observation" in line]
    # The first logged, the rest counted into a line each 5 s: 40 texts, one kind.
    assert 1 <= len(lines) <= 2 + took / 5, (took, lines)


def bad_value_for(default):
    """A value of another type than the parameter's default, as -p writes it."""
    if isinstance(default, bool):
        return "3"
    if isinstance(default, (int, float)):
        return "'text'"
    if isinstance(default, list):
        return "[1, 2]" if default and isinstance(default[0], float) else "[1.5]"
    return "7"


def fields_of(cls, prefix=""):
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            yield from fields_of(type(default), f"{prefix}{f.name}.")
        else:
            yield prefix + f.name, default


def assert_one_line_refusal(out, name, value):
    text = (out.stdout + out.stderr).strip()
    assert out.returncode == 2, text
    assert "Traceback" not in text, text
    errors = [line for line in text.splitlines() if f"parameter {name}" in line]
    bare = re.compile(r"[.'\[\] ]")  # YAML's .nan is printed nan, [1, 2] as [1, 2]
    assert len(errors) == 1 and bare.sub("", value) in bare.sub("", errors[0]), (name, text)
    assert "must" in errors[0], errors[0]  # and what is allowed


POLICY_NODE_VALUES = [  # (parameter, value) refused for its value, not its type
    ("watchdog_s", "2"), ("max_observation_age_s", "-1.0"), ("control_rate_hz", ".nan"),
    ("onnx_threads", "0"), ("observation_queue_depth", "0"), ("goal_timeout_s", "-0.5"),
    ("hold_action", "[.inf]"),
]


def test_every_parameter_error_of_the_policy_node_is_one_line(processes, reach_onnx):
    cases = [(name, bad_value_for(default)) for name, default in
             [*fields_of(PolicyNodeConfig), *fields_of(RunIdentityConfig)]]
    for name, value in cases + POLICY_NODE_VALUES:
        out = processes.run(["ros2", "run", "cdp_policy_node", "policy_node", "--ros-args",
                             "-p", f"policy_file:={reach_onnx}" if name != "policy_file"
                             else "autostart:=false", "-p", f"{name}:={value}"], timeout=60)
        assert_one_line_refusal(out, name, value)


SIM_ROBOT_VALUES = [("episodes", "-1"), ("command_timeout_s", "-1.0"),
                    ("env_id", "NoSuchEnv-v0"), ("task.distance_threshold", "-0.1")]


def test_every_parameter_error_of_the_sim_robot_is_one_line(processes):
    cases = [(name, bad_value_for(default)) for name, default in fields_of(SimRobotConfig)]
    assert any(name.startswith("task.") for name, _ in cases)
    for name, value in cases + SIM_ROBOT_VALUES:
        out = processes.run(["ros2", "run", "cdp_env_node", "sim_robot", "--ros-args",
                             "-p", f"{name}:={value}"], timeout=120)
        assert_one_line_refusal(out, name, value)
