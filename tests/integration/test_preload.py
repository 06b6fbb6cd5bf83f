"""Seeding a replay node from a bag (preload): the bag's episodes go through the rules of
live ones, so a poisoned bag's bad episodes are refused, counted and named in the log; a
replay node killed after preloading recovers them and does not take them twice."""
import os
import signal

import numpy as np
import pytest
from cdp_msgs.msg import Episode
from cdp_msgs.srv import SampleBatch
from rclpy.serialization import serialize_message

from cdp_bridge.bag import EPISODE_TYPE, message_definition
from cdp_core.bag import BagWriter
from cdp_bridge.convert import sample_request
from conftest import RUN_HER, wait_until
from test_replay_validation import GOAL, OBS, T, episode, fetch_reach_announced, start_replay_node

pytestmark = pytest.mark.integration
__all__ = ["fetch_reach_announced"]  # the autouse TaskSpec announcement


def write_bag(path, messages):
    bag = BagWriter(str(path))
    bag.add_topic("/episodes", EPISODE_TYPE, message_definition(EPISODE_TYPE))
    for msg in messages:
        bag.write("/episodes", msg if isinstance(msg, bytes) else serialize_message(msg))
    bag.close()


def good(i):
    rng = np.random.default_rng(i)
    ag = rng.uniform(0.5, 1.5, ((T + 1) * GOAL)).astype(np.float32)
    return episode(source="env_node_0", incarnation=7, sequence=i, achieved_goals=ag.tolist(),
                   observations=rng.uniform(-1, 1, (T + 1) * OBS).astype(np.float32).tolist())


def stored(client, sample):
    """Episodes the node holds, asked until it answers: after a kill -9 the dead node's
    service lingers in discovery, so a first request may go to it alone."""
    answers = []

    def answered():
        try:
            answers.append(client.call(sample, sample_request(1, RUN_HER), timeout=2.0))
        except AssertionError:
            return False
        return True
    wait_until(answered, 60, what="a SampleBatch answer")
    return answers[-1].episodes_stored


def test_a_preloaded_bag_is_admitted_like_live_episodes(processes, ros_client, tmp_path):
    bag = tmp_path / "demos"
    nan = good(5)
    nan.observations = [float("nan")] * ((T + 1) * OBS)
    write_bag(bag, [good(i) for i in range(5)]
              + [good(0),                                    # a repeat
                 nan,                                        # NaN observations
                 episode(sequence=6, env_id="FetchPush-v4"),  # another task
                 episode(sequence=7, observations=[1e30] * ((T + 1) * OBS)),  # out of bounds
                 b"\x00\x01 not CDR"])                       # undecodable
    checkpoint = tmp_path / "replay.npz"
    params = [f"preload:={bag}", f"checkpoint_path:={checkpoint}"]
    node, log = start_replay_node(processes, tmp_path, *params)
    sample = ros_client.node.create_client(SampleBatch, "sample_batch")
    wait_until(lambda: sample.service_is_ready(), 60, what="the sample_batch service")
    assert stored(ros_client, sample) == 5
    text = log.read_text()
    assert "preload: took 5 episodes" in text and "refused 5" in text, text
    for reason in ("duplicate", "NaN", "env id", "not a decodable Episode"):
        assert reason in text, reason
    # Every kind of refusal is named with its count and its first instance in full, the
    # numbers as sent (nothing masked): five kinds here.
    (summary,) = [line for line in text.splitlines() if "preload: took 5 episodes" in line]
    assert summary.count(", first: ") == 5 and "1e+30" in summary, summary
    first = ros_client.call(sample, sample_request(64, RUN_HER))
    assert first.success and set(first.trajectory_indices) <= set(range(5))

    # Killed after preloading, restarted on its checkpoint: the episode log gives the five
    # back and the preload finds them held.
    os.kill(node.pid, signal.SIGKILL)
    node.wait(timeout=30)
    sample.destroy()
    _, log = start_replay_node(processes, tmp_path, *params, "resume:=true", name="restarted")
    sample = ros_client.node.create_client(SampleBatch, "sample_batch")
    wait_until(lambda: sample.service_is_ready(), 60, what="the restarted sample_batch service")
    assert stored(ros_client, sample) == 5
    text = log.read_text()
    assert "preload: took 0 episodes" in text and "already held" in text, text

