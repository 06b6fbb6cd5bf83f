"""One faulty node of the run (it holds the key) among several, on real processes: its
episodes, at the task's bounds, are 11% or 20% of the data; it is held apart by both nodes and
the run learns as a clean one. With `CDP_TEST_OUTLIER=0` (screening off) the 20% case fails
(docs/testing.md)."""
import os
import threading

import numpy as np
import pytest

from cdp_core.auth import ensure_run_key
from cdp_core.replay import read_held
from cdp_core.training import read_csv
from conftest import assert_reach_learned, wait_until
from test_stack import CYCLES, REACH, RUN, episodes_per_epoch, run_namespace

pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]
EPOCHS = 3


class FaultyRobot:
    """A driver of the run with a sensor fault: it announces the task as the env nodes do and
    sends one episode per policy the learner publishes (its share of every cycle), each a copy
    of a genuine episode with every value at the edge of the task's bounds, signed."""

    def __init__(self, node, ns, auth, template, spec_msg):
        from cdp_msgs.msg import Episode, PolicyParams, TaskSpec

        from cdp_bridge.convert import EPISODE_QOS, POLICY_QOS
        from cdp_bridge.task import TASK_QOS, TASK_TOPIC

        self.auth, self.template, self.Episode = auth, template, Episode
        self.sent = 0
        self.lock = threading.Lock()
        spec = TaskSpec(**{f: getattr(spec_msg, f) for f in spec_msg.get_fields_and_field_types()})
        spec.source = "faulty_robot"
        self.task_pub = node.create_publisher(TaskSpec, f"{ns}/{TASK_TOPIC}", TASK_QOS)
        self.task_pub.publish(auth.sign(spec))
        self.pub = node.create_publisher(Episode, f"{ns}/episodes", EPISODE_QOS)
        node.create_subscription(PolicyParams, f"{ns}/policy", self.on_policy, POLICY_QOS)
        self.seen: set[tuple[int, int]] = set()

    def on_policy(self, msg):
        order = (msg.incarnation, msg.sequence)
        if msg.test_epoch >= 0 or order in self.seen:
            return
        self.seen.add(order)
        real = self.template
        faulty = self.Episode(**{f: getattr(real, f) for f in real.get_fields_and_field_types()})
        faulty.source, faulty.incarnation, faulty.sequence = "faulty_robot", 1, self.sent
        faulty.policy_version = msg.version
        faulty.observations = [99.0] * len(real.observations)
        faulty.achieved_goals = [9.9] * len(real.achieved_goals)
        faulty.desired_goals = [9.9] * len(real.desired_goals)
        faulty.actions = [0.99] * len(real.actions)
        self.pub.publish(self.auth.sign(faulty))
        self.sent += 1


@pytest.mark.parametrize("n_envs,share", [(4, "11%"), (2, "20%")])
def test_one_faulty_signed_node_among_several_is_held_apart_and_learning_goes_on(
        n_envs, share, processes, ros_client, tmp_path, measured):
    import torch
    from cdp_msgs.msg import Episode, TaskSpec
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from cdp_bridge.auth import MessageAuth
    from cdp_bridge.task import TASK_TOPIC
    from cdp_core.agent import Agent
    from cdp_core.normalizer import RunningNormalizer

    run_dir = tmp_path / "faulty"
    ns = run_namespace(run_dir)
    auth = MessageAuth(ensure_run_key(str(run_dir)))
    episodes = ros_client.subscribe(Episode, f"{ns}/episodes")
    specs = ros_client.subscribe(TaskSpec, f"{ns}/{TASK_TOPIC}", QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    threshold = os.environ.get("CDP_TEST_OUTLIER")  # to show the test fails without screening
    out = tmp_path / "run.out"
    proc = processes.popen(
        [RUN, REACH, "--run-dir", str(run_dir), "--workers", "2",
         "--set", f"learner_node.n_epochs={EPOCHS}", "--set", f"env_node.n_envs={n_envs}",
         "--set", "run.drivers=[faulty_robot]", "--set", "run.driver_episodes_per_cycle=1",
         *(["--set", f"all.outlier_threshold={threshold}"] if threshold else [])],
        stdout=open(out, "w"), stderr=-2)
    wait_until(lambda: specs and episodes, 240, what="the env nodes' TaskSpec and episodes")
    robot = FaultyRobot(ros_client.node, ns, auth, episodes[0], specs[0])
    assert proc.wait(timeout=800) == 0, out.read_text()[-3000:]
    rows = read_csv(run_dir / "progress.csv")
    measured(f"{share}: {robot.sent} faulty episodes sent beside {rows[-1]['episodes']} "
             f"trained on; test success {[r['test_success_rate'] for r in rows]}")
    assert robot.sent >= CYCLES * EPOCHS - 1
    # The pacing held: each cycle waited for its faulty episode too (counted, not trained
    # on), so each epoch trained on its cycles' genuine episodes, 2 x n_envs a cycle.
    assert all(abs(n - CYCLES * 2 * n_envs) <= 2 * n_envs for n in episodes_per_epoch(rows)), \
        rows
    logs = {name: (run_dir / "logs" / f"{name}.log").read_text()
            for name in ("replay_node", "learner_node")}
    for text in logs.values():
        assert "source 'faulty_robot' held apart" in text
        assert "episode mean 99.0 lies" in text
    memory, _ = read_held(str(run_dir / "checkpoints" / "replay.npz"), "FetchReach-v4")
    o = memory.buffer.o[:memory.buffer.size]
    stored = int((o.max(axis=(1, 2)) == np.float32(99.0)).sum())
    measured(f"{share}: faulty episodes stored {stored} (sent before screening began)")
    assert stored <= 3  # only among the first MIN_REFERENCE episodes, none after
    agent = torch.load(run_dir / "checkpoints" / "latest.pt", weights_only=True)["agent"]
    norm = RunningNormalizer(episodes[0].obs_dim)
    Agent._load_normalizer(norm, agent["obs_normalizer"])
    assert norm.std.max() < 1.0, norm.std
    assert_reach_learned(rows)
