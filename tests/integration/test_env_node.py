"""A live env node: publishes only once its named subscribers are there, acts with the
policies it accepts, refuses policies for another task with the reason, and runs test
rollouts when asked."""
import numpy as np
import pytest
from cdp_msgs.msg import Episode, PolicyParams
import cdp_msgs.msg as cdp_msg  # not TestResult itself: pytest would try to collect it

from cdp_core.agent import Agent, AgentConfig
from cdp_core.envs import make_env, spec_of
from cdp_bridge.convert import POLICY_QOS, fill_policy_msg
from conftest import ROOT, wait_until

pytestmark = pytest.mark.integration


def agent_for(task):
    env = make_env(task)
    agent = Agent(spec_of(env, task), AgentConfig(hidden_size=16))
    env.close()
    return agent


def test_env_node_follows_accepted_policies_and_refuses_others(processes, ros_client, tmp_path):
    episodes = ros_client.subscribe(Episode, "episodes")
    results = ros_client.subscribe(cdp_msg.TestResult, "test_results")
    policy = ros_client.node.create_publisher(PolicyParams, "policy", POLICY_QOS)
    log = tmp_path / "env.log"
    processes.popen(["ros2", "run", "cdp_env_node", "env_node", "--ros-args",
                     "-p", "env_id:=FetchReach-v4", "-p", "n_envs:=1", "-p", "test_rollouts:=3",
                     "-p", "max_policy_lag:=1", "-p", "episode_subscribers:=[cdp_test_client]"],
                    stdout=open(log, "w"), stderr=-2, cwd=ROOT)
    # Random actions before any policy: at most max_policy_lag + 1 = 2 batches, then it waits.
    wait_until(lambda: len(episodes) >= 2, 120, what="the first episodes")
    assert [e.policy_version for e in episodes[:2]] == [-1, -1]
    assert len({e.incarnation for e in episodes}) == 1 and episodes[0].incarnation > 0
    wait_until(lambda: policy.get_subscription_count() > 0, 30, what="policy subscription")

    wrong = fill_policy_msg(PolicyParams(), agent_for("FetchPush-v4").snapshot(3), sequence=0)
    policy.publish(wrong)
    wait_until(lambda: "refused PolicyParams version 3" in log.read_text(), 30,
               what="the refusal in the log")
    assert "policy for 'FetchPush-v4', this node runs 'FetchReach-v4'" in log.read_text()
    assert len(episodes) == 2  # still waiting: a refused policy is no new version

    # Versions count from the first one accepted (0, its learner's publication 0: none of
    # the random batches trained on yet): each further version lets one more batch go
    # (batch b needs version >= b - 1). The policy topic keeps the newest 2.
    agent = agent_for("FetchReach-v4")
    for version in (0, 1):  # publications 0 and 1 of this "learner"
        policy.publish(fill_policy_msg(PolicyParams(), agent.snapshot(version),
                                       sequence=version))
    wait_until(lambda: len(episodes) >= 3, 60, what="an episode with the accepted policy")
    policy.publish(fill_policy_msg(PolicyParams(), agent.snapshot(2), sequence=2))
    wait_until(lambda: len(episodes) >= 4, 60, what="one more episode per new version")
    assert {e.policy_version for e in episodes[2:]} <= {0, 1, 2}
    assert [e.sequence for e in episodes] == list(range(len(episodes)))

    test_request = fill_policy_msg(PolicyParams(), agent.snapshot(2), test_epoch=5, sequence=4)
    policy.publish(test_request)
    wait_until(lambda: results, 60, what="a TestResult")
    # The pacing held meanwhile: versions 0..2 allow batches 0..3 (version >= batch - 1).
    assert len(episodes) == 4
    assert (results[0].epoch, results[0].episodes, results[0].policy_version) == (5, 3, 2)
    assert 0.0 <= results[0].success_rate <= 1.0
    actions = np.frombuffer(episodes[-1].actions, np.float32)
    assert np.abs(actions).max() <= 1.0

    # The test request sent again (a recording) is refused as stale, not run again; so is an
    # older policy. A fresh one lets one more batch go, and no second TestResult came first
    # (the node runs a pending test before it collects).
    policy.publish(test_request)
    policy.publish(fill_policy_msg(PolicyParams(), agent.snapshot(0), sequence=1))
    wait_until(lambda: log.read_text().count("stale: incarnation 0, publication") >= 1, 30,
               what="the stale policy refused")
    policy.publish(fill_policy_msg(PolicyParams(), agent.snapshot(3), sequence=5))
    wait_until(lambda: len(episodes) >= 5, 60, what="an episode with the fresh policy")
    assert len(results) == 1 and episodes[-1].policy_version == 3


def test_env_node_resends_its_last_batches_to_a_new_subscription_of_resend_to(
        processes, ros_client, tmp_path):
    """A subscription of `resend_to` that appears after episodes went out (a restarted replay
    node) gets the kept batches, with their original sequence numbers."""
    first = ros_client.subscribe(Episode, "episodes")
    log = tmp_path / "env.log"
    processes.popen(["ros2", "run", "cdp_env_node", "env_node", "--ros-args",
                     "-p", "env_id:=FetchReach-v4", "-p", "n_envs:=1", "-p", "max_policy_lag:=1",
                     "-p", "resend_batches:=4", "-p", "episode_subscribers:=[cdp_test_client]",
                     "-p", "resend_to:=cdp_test_client"],
                    stdout=open(log, "w"), stderr=-2, cwd=ROOT)
    # No policy comes: 2 batches of random actions, then the node waits (and keeps looking).
    wait_until(lambda: len(first) >= 2, 120, what="the first episodes")
    assert [e.sequence for e in first] == [0, 1]
    assert "resending" not in log.read_text()  # the first subscription saw them live

    later = ros_client.subscribe(Episode, "episodes")  # a new gid of the same node
    wait_until(lambda: len(later) >= 2, 60, what="the resent episodes")
    assert [e.sequence for e in later] == [0, 1]
    assert [e.incarnation for e in later] == [first[0].incarnation] * 2
    assert np.array_equal(np.frombuffer(later[1].actions, np.float32),
                          np.frombuffer(first[1].actions, np.float32))
    wait_until(lambda: "resending the last 2 episodes (sequence 0-1)" in log.read_text(), 30,
               what="the resend in the log")
