"""A live replay node rejects bad episodes and requests with reasons, and keeps serving."""
import math
import os
import subprocess

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from cdp_msgs.msg import Episode, ReplayStats  # noqa: E402
from cdp_msgs.srv import RefitDensity, SampleBatch  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from conftest import ROOT, stop_process, wait_until  # noqa: E402

pytestmark = pytest.mark.integration
T, OBS, GOAL, ACT = 50, 10, 3, 4  # FetchReach-v4


def episode(**override):
    msg = Episode(source="test", sequence=0, policy_version=-1, env_id="FetchReach-v4",
                  horizon=T, obs_dim=OBS, goal_dim=GOAL, action_dim=ACT)
    msg.observations = np.zeros((T + 1) * OBS, np.float32).tolist()
    msg.achieved_goals = np.linspace(0, 1, (T + 1) * GOAL).astype(np.float32).tolist()
    msg.desired_goals = np.full(T * GOAL, 0.5, np.float32).tolist()
    msg.actions = np.zeros(T * ACT, np.float32).tolist()
    msg.is_success = [False] * T
    for key, value in override.items():
        setattr(msg, key, value)
    return msg


@pytest.fixture
def replay_node(tmp_path):
    proc = subprocess.Popen(["ros2", "run", "cdp_replay_node", "replay_node", "--ros-args",
                             "-p", "env_id:=FetchReach-v4", "-p", "max_batch_size:=1000",
                             "-p", "stats_period_s:=0.5"],
                            stdout=open(tmp_path / "replay.log", "w"), stderr=subprocess.STDOUT,
                            cwd=ROOT)
    yield proc
    stop_process(proc)


def call(node, client, request, timeout=10.0):
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    assert future.done(), "service did not answer"
    return future.result()


def test_bad_input_is_rejected_and_the_node_keeps_serving(replay_node, tmp_path):
    rclpy.init()
    node = rclpy.create_node("replay_validation_test")
    try:
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        pub = node.create_publisher(Episode, "episodes", qos)
        stats = []
        node.create_subscription(ReplayStats, "replay_stats", stats.append, qos)
        sample = node.create_client(SampleBatch, "sample_batch")
        refit = node.create_client(RefitDensity, "refit_density")
        assert sample.wait_for_service(timeout_sec=60), "replay node did not come up"
        wait_until(lambda: (rclpy.spin_once(node, timeout_sec=0.05), pub.get_subscription_count())[1] > 0,
                   30, what="episode subscription matched")

        empty = call(node, sample, SampleBatch.Request(batch_size=8))
        assert not empty.success and "empty" in empty.message
        for size in (0, 1001):
            bad = call(node, sample, SampleBatch.Request(batch_size=size))
            assert not bad.success and "batch_size" in bad.message and len(bad.o) == 0

        nan_goals = np.zeros((T + 1) * GOAL, np.float32)
        nan_goals[7] = math.nan
        bad_episodes = [
            episode(env_id="FetchPush-v4"),
            episode(obs_dim=25),
            episode(actions=[0.0] * (T * ACT - 1)),
            episode(achieved_goals=nan_goals.tolist()),
            episode(is_success=[True] * 3),
        ]
        for i, msg in enumerate(bad_episodes):
            msg.sequence = i
            pub.publish(msg)
        good = episode(sequence=len(bad_episodes))
        pub.publish(good)

        def served():
            response = call(node, sample, SampleBatch.Request(batch_size=64))
            return response if response.success else None
        wait_until(lambda: served() is not None, 30, what="the good episode to be stored")
        batch = served()
        assert batch.batch_size == 64 and len(batch.o) == 64 * OBS and len(batch.g) == 64 * GOAL
        assert len(batch.r) == 64 and set(np.unique(batch.r)) <= {-1.0, 0.0}
        assert max(batch.time_indices) < T and set(batch.trajectory_indices) == {0}

        report = call(node, refit, RefitDensity.Request(epoch=0))
        assert report.success and report.stored_episodes == 1 and report.stored_transitions == T
        wait_until(lambda: (rclpy.spin_once(node, timeout_sec=0.1), stats)[1]
                   and stats[-1].rejected_episodes == len(bad_episodes), 10, what="stats")
        # 3 bad requests, plus "empty" answers while the good episode was in flight
        assert stats[-1].accepted_episodes == 1 and stats[-1].rejected_requests >= 3
        assert replay_node.poll() is None, "replay node died"
        log = open(tmp_path / "replay.log").read()
        for reason in ("env id", "dimensions", "actions has", "NaN", "is_success", "empty"):
            assert reason in log, reason
    finally:
        node.destroy_node()
        rclpy.shutdown()
