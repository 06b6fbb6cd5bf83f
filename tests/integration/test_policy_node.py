"""The policy node on real processes: a trained FetchReach checkpoint, exported, drives the sim
robot (a gymnasium env behind the node's topics) per message, episode for episode as the
stack's own actor, and per goal through the ReachGoal action; bad observations get the hold
action, a watchdog holds when observations stop, the lifecycle gates acting; the node's process
holds neither torch nor MuJoCo."""
import json
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.action import ActionClient
from scipy.stats import fisher_exact
from std_srvs.srv import Trigger

from cdp_bridge.control import COMMAND_TOPIC, CONTROL_QOS, OBSERVATION_TOPIC
from cdp_core.export import checkpoint_info, checkpoint_policy, export_onnx, load_checkpoint
from cdp_core.policy import NumpyActor
from cdp_msgs.action import ReachGoal
from cdp_msgs.msg import GoalObservation, PolicyCommand
from conftest import ROOT, plain_loop_successes, wait_until

# One worker runs every test of the trained FetchReach (conftest.trained_reach), trained once.
pytestmark = [pytest.mark.integration, pytest.mark.timeout(600),
              pytest.mark.xdist_group("trained_reach")]
TASK = "FetchReach-v4"


@pytest.fixture(scope="module")
def reach_policy(trained_reach, tmp_path_factory):
    """(the exported ONNX file, the stack's numpy actor of the same checkpoint)."""
    state = load_checkpoint(str(trained_reach / "checkpoints" / "best.pt"))
    snapshot, algorithm = checkpoint_policy(state)
    path = str(tmp_path_factory.mktemp("policy") / "reach.onnx")
    export_onnx(snapshot, checkpoint_info(state, algorithm), path)
    return path, NumpyActor(snapshot)


def policy_node(processes, onnx, log, *params):
    args = ["ros2", "run", "cdp_policy_node", "policy_node", "--ros-args",
            "-p", f"policy_file:={onnx}"]
    for p in params:
        args += ["-p", p]
    return processes.popen(args, stdout=open(log, "w"), stderr=subprocess.STDOUT)


def sim_robot(processes, *params, timeout=300, background=False, log=None):
    args = ["ros2", "run", "cdp_env_node", "sim_robot", "--ros-args", "-p", f"env_id:={TASK}"]
    for p in params:
        args += ["-p", p]
    if background:
        return processes.popen(args, stdout=open(log, "w"), stderr=subprocess.STDOUT)
    out = processes.run(args, timeout=timeout)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


def libraries_of(pid: int) -> str:
    with open(f"/proc/{pid}/maps") as f:
        return f.read()


def node_pid(launcher: subprocess.Popen) -> int:
    """The policy node's python process (ros2 run may sit above it)."""
    for _ in range(200):
        children = subprocess.run(["pgrep", "-f", "-g", str(launcher.pid), "lib/cdp_policy_node"],
                                  capture_output=True, text=True).stdout.split()
        if children:
            return int(children[-1])
        time.sleep(0.05)
    return launcher.pid


def test_per_message_the_exported_policy_drives_the_sim_robot_as_the_stacks_actor(
        processes, reach_policy, tmp_path, measured):
    onnx, actor = reach_policy
    # Stamps unchecked here (their check has its own test below): a loaded machine's stall
    # would turn an observation late, its hold change the trajectory, and the comparison
    # with the plain loop would test the machine instead of the node.
    node = policy_node(processes, onnx, tmp_path / "policy.log", "autostart:=true",
                       "max_observation_age_s:=0.0")
    # Every step waits for its command (a generous timeout: the loaded test machine must not
    # turn a late answer into a hold), as fast as they come.
    episodes = sim_robot(processes, "episodes:=30", "seed:=11", "realtime:=false",
                         "command_timeout_s:=5.0")
    assert [e["seed"] for e in episodes] == list(range(11, 41))
    assert all(e["steps"] == 50 and e["missed"] == e["refused"] == e["held"] == 0
               for e in episodes), episodes
    # The stack's own numpy actor in a plain gymnasium loop on the same seeds: the same outcome
    # in every episode.
    expected = plain_loop_successes(TASK, actor, 30, 11)
    assert [e["success"] for e in episodes] == expected
    assert sum(expected) >= 24
    measured(f"per message: {sum(expected)}/30 episodes successful, as the plain loop")

    # At the env's own control rate (25 Hz, realtime), with its 40 ms command timeout: the
    # node answers at that pace, every step refused and held by none. How many steps get
    # their command within 40 ms is the machine's as much as the node's (0 to 5 of 200 beside
    # a training run, 28 once beside the rest of the suite), a figure for bench_policy_node,
    # which measures the rate held; here a node that answered late or not at all misses all.
    timed = sim_robot(processes, "episodes:=4", "seed:=11")
    assert all(e["steps"] == 50 and e["refused"] == e["held"] == 0 for e in timed), timed
    missed = sum(e["missed"] for e in timed)
    measured(f"at 25 Hz: {missed} of 200 steps without a timely command")
    assert missed < 200, timed

    maps = libraries_of(node_pid(node))
    assert "onnxruntime" in maps and "libtorch" not in maps and "mujoco" not in maps
    node.send_signal(signal.SIGTERM)
    assert node.wait(timeout=30) == 0
    log = (tmp_path / "policy.log").read_text()
    assert "Traceback" not in log, log
    assert "latency from observation received to command published p50" in log, log


def test_per_goal_the_reach_goal_action_drives_the_sim_robot_with_feedback_and_cancel(
        processes, reach_policy, ros_client, tmp_path, measured):
    onnx, actor = reach_policy
    policy_node(processes, onnx, tmp_path / "policy.log", "autostart:=true",
                "answer_observations:=false", "max_observation_age_s:=0.0")
    robot = sim_robot(processes, "episodes:=0", "seed:=11", "realtime:=false",
                      "command_timeout_s:=0.5", background=True, log=tmp_path / "robot.log")
    observations = ros_client.subscribe(GoalObservation, OBSERVATION_TOPIC, CONTROL_QOS)
    commands = ros_client.subscribe(PolicyCommand, COMMAND_TOPIC, CONTROL_QOS)
    client = ActionClient(ros_client.node, ReachGoal, "reach_goal")
    # The action's feedback topic, read directly: rclpy's ActionClient drops a goal's feedback
    # callback once its result is in, so feedback taken after the result (seen under load)
    # never reaches `feedback_callback`.
    published = ros_client.subscribe(ReachGoal.Impl.FeedbackMessage,
                                     "/reach_goal/_action/feedback")
    reset = ros_client.node.create_client(Trigger, "/sim_robot/reset")
    assert client.wait_for_server(timeout_sec=60)
    wait_until(lambda: observations, 60, what="the sim robot's observations")

    def send(goal, max_steps, timeout=120.0):
        feedback = []
        request = ReachGoal.Goal(desired_goal=[float(v) for v in goal], max_steps=max_steps)
        accepted = threading.Event()
        future = client.send_goal_async(request, feedback_callback=feedback.append)
        future.add_done_callback(lambda _: accepted.set())
        assert accepted.wait(30)
        handle = future.result()
        return handle, feedback

    def result_of(handle, timeout=120.0):
        done = threading.Event()
        future = handle.get_result_async()
        future.add_done_callback(lambda _: done.set())
        assert done.wait(timeout), "no ReachGoal result"
        return future.result()

    successes = []
    for episode in range(1, 21):  # the sim robot's episode i starts from seed 11 + i
        before = np.asarray(observations[-1].desired_goal)
        assert ros_client.call(reset, Trigger.Request()).success
        wait_until(lambda: not np.array_equal(observations[-1].desired_goal, before), 30,
                   what="the new episode's goal")
        handle, feedback = send(observations[-1].desired_goal, 50)
        assert handle.accepted
        answer = result_of(handle)
        result = answer.result
        assert result.steps == 50 and result.outcome in ("reached", "step limit"), result
        assert result.success == (result.outcome == "reached")
        # A feedback per step, the last at step 50 (before the result: the 51st observation
        # ends the run). Feedback and result travel on different topics, and the server's
        # feedback writer keeps the last 10 (rclpy's action QoS): a slow reader may miss some.
        goal_id = bytes(handle.goal_id.uuid)

        def steps_fed_back():
            return [m.feedback.steps for m in list(published)
                    if bytes(m.goal_id.uuid) == goal_id]
        wait_until(lambda: steps_fed_back()[-1:] == [50], 30, what="the goal's last feedback")
        steps = steps_fed_back()
        assert steps == sorted(set(steps)) and steps[0] >= 1 and len(steps) >= 10, steps
        assert feedback  # the client's callback had it while the goal ran
        successes.append(result.success)
    wins = sum(successes)
    expected = sum(plain_loop_successes(TASK, actor, 20, 12))
    measured(f"per goal: {wins}/20 goals reached (the plain loop on the same seeds: "
             f"{expected}/20)")
    # The robot held in place for a few steps between a reset and the goal: not the very same
    # trajectories, the same success within binomial noise.
    assert fisher_exact([[wins, 20 - wins], [expected, 20 - expected]])[1] > 0.01
    assert wins >= 15

    # Cancel: a long goal stops, and the hold action goes out.
    handle, feedback = send(observations[-1].desired_goal, 100_000)
    wait_until(lambda: len(feedback) >= 5, 60, what="feedback of the long goal")
    done = threading.Event()
    handle.cancel_goal_async().add_done_callback(lambda _: done.set())
    assert done.wait(30)
    assert result_of(handle).result.outcome == "canceled"
    wait_until(lambda: any(c.hold and c.reason == "canceled" for c in commands), 30,
               what="the hold action after the cancel")

    # A goal of the wrong size is refused with the reason.
    handle, _ = send([0.1, 0.2], 10)
    refused = result_of(handle).result
    assert refused.outcome == "refused: the goal has 2 values, the task's goals 3"
    robot.send_signal(signal.SIGINT)
    assert robot.wait(timeout=30) == 0


def test_a_sim_robot_started_before_the_policy_node_acts_waits_for_its_first_command(
        processes, reach_policy, ros_client, tmp_path):
    """Matching on the robot's side says nothing of the node's lifecycle: observations sent
    before activation get no command. The counted episodes start at the first answer."""
    onnx, actor = reach_policy
    log = tmp_path / "policy.log"
    policy_node(processes, onnx, log)  # unconfigured until told
    robot = sim_robot(processes, "episodes:=2", "seed:=11", "realtime:=false",
                      "command_timeout_s:=5.0", background=True, log=tmp_path / "robot.log")
    wait_until(lambda: "observations are coming in; not active" in log.read_text(), 120,
               what="the robot's observations reaching the inactive node")
    change = ros_client.node.create_client(ChangeState, "/policy_node/change_state")
    for tid in (Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE):
        assert ros_client.call(change, ChangeState.Request(transition=Transition(id=tid))).success
    assert robot.wait(timeout=120) == 0
    out = (tmp_path / "robot.log").read_text()
    episodes = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert [e["seed"] for e in episodes] == [11, 12], out
    assert all(e["steps"] == 50 and e["missed"] == e["refused"] == e["held"] == 0
               for e in episodes), episodes
    assert [e["success"] for e in episodes] == plain_loop_successes(TASK, actor, 2, 11)


def test_bad_observations_the_watchdog_and_the_lifecycle(processes, reach_policy, ros_client,
                                                         tmp_path):
    onnx, _ = reach_policy
    log = tmp_path / "policy.log"
    # An age limit well above what a loaded machine takes from publication to callback, so
    # that only the stale cases (a minute off) are late.
    node = policy_node(processes, onnx, log, "max_observation_age_s:=5.0", "watchdog_s:=1.0")
    pub = ros_client.node.create_publisher(GoalObservation, OBSERVATION_TOPIC, CONTROL_QOS)
    commands = ros_client.subscribe(PolicyCommand, COMMAND_TOPIC, CONTROL_QOS)
    change = ros_client.node.create_client(ChangeState, "/policy_node/change_state")
    state = ros_client.node.create_client(GetState, "/policy_node/get_state")

    def transition(tid):
        return ros_client.call(change, ChangeState.Request(
            transition=Transition(id=tid))).success

    assert ros_client.call(state, GetState.Request()).current_state.label == "unconfigured"
    assert transition(Transition.TRANSITION_CONFIGURE)
    assert transition(Transition.TRANSITION_ACTIVATE)
    wait_until(lambda: pub.get_subscription_count() > 0 and ros_client.node.count_publishers(
        COMMAND_TOPIC) > 0, 30, what="DDS matching with the policy node")

    def observe(seq, o=None, ag=None, g=None, age_s=0.0):
        msg = GoalObservation(sequence=seq)
        now = ros_client.node.get_clock().now().nanoseconds - int(age_s * 1e9)
        msg.stamp.sec, msg.stamp.nanosec = divmod(now, 1_000_000_000)
        msg.observation = [0.5] * 10 if o is None else o
        msg.achieved_goal = [1.3, 0.7, 0.5] if ag is None else ag
        msg.desired_goal = [1.3, 0.75, 0.55] if g is None else g
        pub.publish(msg)

    cases = {
        1: ({}, ""),
        2: ({"o": [0.5] * 9 + [float("nan")]}, "observation is not finite"),
        3: ({"o": [0.5] * 9}, "observation has 9 values, the task 10"),
        4: ({"g": [1e6, 0.0, 0.0]}, "desired_goal outside the task's bound"),
        5: ({"age_s": 60.0}, "s old (more than 5 s)"),
        6: ({"age_s": -60.0}, "s in the future"),
        7: ({"ag": [float("inf"), 0.0, 0.0]}, "achieved_goal is not finite"),
    }
    for seq, (fields, _) in cases.items():  # one a control step, as a robot sends them
        observe(seq, **fields)
        wait_until(lambda: any(c.sequence == seq for c in commands), 30,
                   what=f"the command for observation {seq}")
    by_seq = {c.sequence: c for c in commands}
    for seq, (_, reason) in cases.items():
        command = by_seq[seq]
        action = np.asarray(command.action)
        assert np.isfinite(action).all() and np.abs(action).max() <= 1.0
        assert command.hold == bool(reason) and reason in command.reason, (seq, command)
        if reason:
            assert (action == 0).all()
    assert by_seq[1].policy_version >= 0 and np.abs(by_seq[1].action).max() > 0

    # Observations stop: the watchdog sends the hold action once.
    wait_until(lambda: any(c.reason == "observations stopped" for c in commands), 10,
               what="the watchdog's hold action")
    # Deactivated: the hold action, and no command for what arrives meanwhile.
    assert transition(Transition.TRANSITION_DEACTIVATE)
    wait_until(lambda: any(c.reason == "deactivated" for c in commands), 10,
               what="the hold action on deactivation")
    observe(20)
    assert transition(Transition.TRANSITION_ACTIVATE)
    observe(21)
    wait_until(lambda: any(c.sequence == 21 for c in commands), 30, what="the command for 21")
    assert not any(c.sequence == 20 for c in commands)
    text = log.read_text()
    assert "hold: observation is not finite" in text and "no observation for 1 s" in text
    node.send_signal(signal.SIGINT)
    assert node.wait(timeout=30) == 0

    # A policy file that cannot be loaded: configure fails with the reason.
    bad = policy_node(processes, str(tmp_path / "absent.onnx"), tmp_path / "bad.log",
                      "autostart:=true")
    assert bad.wait(timeout=60) == 1
    assert "configure failed:" in (tmp_path / "bad.log").read_text()


def test_following_a_live_run_it_acts_with_the_runs_newest_signed_policy(processes, tmp_path):
    from cdp_core.auth import load_run_key, namespace_of

    run_dir = tmp_path / "run"
    run = processes.popen([os.path.join(ROOT, "scripts", "run.sh"),
                           os.path.join(ROOT, "config", "FetchReach-v4.yaml"), "--run-dir",
                           str(run_dir), "--set", "learner_node.n_epochs=3",
                           "--set", "learner_node.tensorboard=false"],
                          stdout=open(tmp_path / "run.out", "w"), stderr=subprocess.STDOUT)
    learner_log = run_dir / "logs" / "learner_node.log"
    wait_until(lambda: learner_log.exists() and "epoch 0 cycle 2/" in learner_log.read_text(),
               300, what="the run's learner publishing policies")
    key = str(run_dir / "run.key")
    namespace = namespace_of(load_run_key(key))
    log = tmp_path / "policy.log"
    node = processes.popen(["ros2", "run", "cdp_policy_node", "policy_node", "--ros-args",
                            "-r", f"__ns:={namespace}", "-p", f"run_key_file:={key}",
                            "-p", f"follow_task:={TASK}", "-p", "autostart:=true",
                            "-p", "max_observation_age_s:=0.0"],
                           stdout=open(log, "w"), stderr=subprocess.STDOUT)
    wait_until(lambda: "acting with the run's policy version" in log.read_text(), 120,
               what="the policy node taking the run's policy")
    out = processes.run(["ros2", "run", "cdp_env_node", "sim_robot", "--ros-args", "-r",
                         f"__ns:={namespace}", "-p", f"env_id:={TASK}", "-p", "episodes:=2",
                         "-p", "realtime:=false", "-p", "command_timeout_s:=5.0"], timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    episodes = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert len(episodes) == 2
    assert all(e["missed"] == e["held"] == e["refused"] == 0 for e in episodes), episodes
    text = log.read_text()
    assert "the learner's current policy:" in text  # confirmed over the signed challenge
    # The policy topic keeps the run's last two policies, so the older one may arrive after
    # the learner's answer named the current one: it is refused as stale, and nothing else is.
    refusals = [line for line in text.splitlines() if "refused" in line]
    assert all("stale:" in line for line in refusals), text[-3000:]
    node.send_signal(signal.SIGTERM)
    assert node.wait(timeout=30) == 0
    run.send_signal(signal.SIGINT)
    run.wait(timeout=120)
