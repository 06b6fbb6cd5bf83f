"""A test request or a test result lost on the way (on a busy domain a flood can push a
policy out of an env node's queue) costs a few seconds, not the epoch's test: the learner
asks again, an env node that answered already sends its result again, and each epoch's
success is counted from one result per env node. Real processes; the env node's policy and
test-result topics are remapped through this test, which drops what it is told to."""
import re

import pytest

from cdp_core.training import read_csv
from conftest import reach_nodes_by_hand

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]


def test_a_lost_test_request_and_a_lost_result_are_asked_for_again(
        processes, ros_client, tmp_path):
    from cdp_msgs.msg import PolicyParams, TestResult

    from cdp_bridge.convert import POLICY_QOS, REPORT_QOS, REPORT_SUBSCRIPTION_QOS

    node = ros_client.node
    policy_relay = node.create_publisher(PolicyParams, "policy_relay", POLICY_QOS)
    result_relay = node.create_publisher(TestResult, "test_results", REPORT_QOS)
    dropped, forwarded = [], []

    def relay_policy(msg):
        if msg.test_epoch == 0 and not any(isinstance(d, PolicyParams) for d in dropped):
            dropped.append(msg)  # epoch 0's first test request never reaches the env node
            return
        policy_relay.publish(msg)

    def relay_result(msg):
        if msg.epoch == 1 and not any(isinstance(d, TestResult) for d in dropped):
            dropped.append(msg)  # epoch 1's first result never reaches the learner
            return
        forwarded.append(msg)
        result_relay.publish(msg)

    node.create_subscription(PolicyParams, "policy", relay_policy, POLICY_QOS)
    node.create_subscription(TestResult, "test_results_relay", relay_result,
                             REPORT_SUBSCRIPTION_QOS)

    learner, logs = reach_nodes_by_hand(
        processes, tmp_path, ("n_cycles:=5", "n_batches:=10", "batch_size:=64",
                              "test_ask_again_s:=3.0"),
        ("-r", "policy:=policy_relay", "-r", "test_results:=test_results_relay"))
    assert learner.wait(timeout=300) == 0, logs["learner"].read_text()[-3000:]

    learner_log, env_log = logs["learner"].read_text(), logs["env"].read_text()
    assert [type(d).__name__ for d in dropped] == ["PolicyParams", "TestResult"], dropped
    assert re.search(r"epoch 0: 0 of 10 test episodes after \d+ s \(from no env node\): "
                     r"asking again", learner_log), learner_log[-3000:]
    assert re.search(r"epoch 1: 0 of 10 test episodes after \d+ s", learner_log)
    assert "test results incomplete" not in learner_log
    # The env node ran each epoch's test once and answered epoch 1's again from memory.
    assert [int(e) for e in re.findall(r"epoch (\d+) test: success", env_log)] == [0, 1]
    assert re.search(r"epoch 1 test asked again \(publication \d+\): its result sent again",
                     env_log), env_log[-3000:]
    # Counted once each, the same result that was dropped and sent again.
    rows = read_csv(tmp_path / "run" / "progress.csv")
    assert [(r["epoch"], r["test_episodes"]) for r in rows] == [(0, 10), (1, 10)], rows
    epoch_1 = [r for r in forwarded if r.epoch == 1]
    assert epoch_1 and all(r.success_rate == dropped[1].success_rate for r in epoch_1)
    assert [r["test_success_rate"] for r in rows][1] == pytest.approx(dropped[1].success_rate)
