"""The task as a message: a replay node and a learner with no gymnasium or MuJoCo serve the
task an env node announces, and refuse (once, with the reason) a publisher whose TaskSpec
differs, and its episodes."""
import numpy as np
import pytest
from cdp_msgs.msg import Episode, ReplayStats

from cdp_core.training import read_csv
from conftest import announce_task, reach_nodes_by_hand, task_spec_of, wait_until

pytestmark = pytest.mark.integration

BLOCKED = ("gymnasium", "gymnasium_robotics", "mujoco")


def simulator_blocker(tmp_path):
    """A PYTHONPATH entry under which importing the simulator fails loudly."""
    root = tmp_path / "no_simulator"
    for name in BLOCKED:
        (root / name).mkdir(parents=True)
        (root / name / "__init__.py").write_text(
            f"raise ImportError('{name} is made unimportable by this test')\n")
    return str(root)


def test_replay_and_learner_without_the_simulator_serve_the_announced_task(
        processes, ros_client, tmp_path):
    import os

    blocked_env = {"PYTHONPATH": simulator_blocker(tmp_path) + ":" + os.environ["PYTHONPATH"]}
    learner, logs = reach_nodes_by_hand(
        processes, tmp_path, replay_params=["stats_period_s:=0.5"], learning_env=blocked_env,
        learner_params=["n_epochs:=3", "n_cycles:=10", "n_batches:=20", "batch_size:=256",
                        "hidden_size:=128"],
        before_env=lambda logs: wait_until(
            lambda: "waiting for a TaskSpec" in logs["learner"].read_text(), 60,
            what="the learner waiting for its task"))

    stats = ros_client.subscribe(ReplayStats, "replay_stats")
    # An epoch in the CSV, not the file alone: the learner writes its header as soon as it
    # has the task, which can be before the replay node has heard the env node's TaskSpec
    # (a rogue spec sent then is the first the replay node hears, and is served).
    progress = tmp_path / "run" / "progress.csv"
    wait_until(lambda: progress.exists() and len(read_csv(progress)) >= 1, 180,
               what="the learner's first epoch")
    # A second publisher announces FetchReach with another observation length, then sends a
    # well-formed FetchReach episode: both refused, the refusal logged once.
    other = task_spec_of()
    import dataclasses
    other = dataclasses.replace(other, episode=dataclasses.replace(other.episode, obs_dim=11))
    pub_task = announce_task(ros_client.node, other, source="rogue_driver")  # noqa: F841
    T, OBS, GOAL, ACT = 50, 10, 3, 4
    rogue = Episode(source="rogue_driver", sequence=0, policy_version=-1,
                    env_id="FetchReach-v4", horizon=T, obs_dim=OBS, goal_dim=GOAL,
                    action_dim=ACT, observations=np.zeros((T + 1) * OBS, np.float32).tolist(),
                    achieved_goals=np.full((T + 1) * GOAL, 0.5, np.float32).tolist(),
                    desired_goals=np.full(T * GOAL, 0.5, np.float32).tolist(),
                    actions=np.zeros(T * ACT, np.float32).tolist(), is_success=[True] * T)
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    pub = ros_client.node.create_publisher(Episode, "episodes", QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE))
    wait_until(lambda: pub.get_subscription_count() >= 2, 30, what="episode subscriptions")
    wait_until(lambda: "refused the TaskSpec of 'rogue_driver'" in logs["replay"].read_text(),
               30, what="the replay node refusing the rogue TaskSpec")
    for sequence in range(3):
        rogue.sequence = sequence
        pub.publish(rogue)
    wait_until(lambda: any("rogue_driver" in s.last_rejection for s in stats), 30,
               what="the rogue episodes refused")
    assert learner.wait(timeout=300) == 0, logs["learner"].read_text()[-3000:]

    rows = read_csv(tmp_path / "run" / "progress.csv")
    assert len(rows) == 3 and max(r["test_success_rate"] for r in rows) > 0.5, rows
    for name in ("replay", "learner"):
        text = logs[name].read_text()
        assert "serving FetchReach-v4 as announced by env_node" in text
        assert "Traceback" not in text and "ImportError" not in text
        refusals = [line for line in text.splitlines() if "refused the TaskSpec" in line]
        assert len(refusals) == 1, refusals  # once, not per episode
        assert "episode.obs_dim: 10 vs 11" in refusals[0]
    last = stats[-1]
    assert "rogue_driver" in last.last_rejection and "differs" in last.last_rejection
    # The rogue's episodes never reached the buffer: everything stored came from env_node.
    assert last.rejected_episodes == 3


def test_learner_with_other_her_settings_is_refused_batches_with_the_reason(
        processes, ros_client, tmp_path):
    """Nodes started by hand, the learner with replay_k 8 against the replay node's 4: the
    replay node serves it no batch, and both logs name the field with both values."""
    learner, logs = reach_nodes_by_hand(
        processes, tmp_path, replay_params=["stats_period_s:=0.5"],
        learner_params=["replay_k:=8", "n_epochs:=1", "n_cycles:=2", "n_batches:=4",
                        "batch_size:=64", "test_episodes:=2"],
        env_args=["-p", "test_rollouts:=2"])
    stats = ros_client.subscribe(ReplayStats, "replay_stats")
    reason = "replay_k: 4 here, 8 the learner's"
    wait_until(lambda: reason in logs["learner"].read_text(), 180,
               what="the learner told why its batches are refused")
    wait_until(lambda: any(reason in s.last_rejection for s in stats), 30,
               what="the replay node reporting the refusal")
    replay_log = logs["replay"].read_text()
    assert "HER settings differ" in replay_log and reason in replay_log
    # Refused, not trained on: no epoch was finished and the learner is still waiting.
    assert learner.poll() is None
    assert read_csv(tmp_path / "run" / "progress.csv") == []
    assert "Traceback" not in logs["learner"].read_text() + replay_log
