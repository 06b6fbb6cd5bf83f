"""MHER(lambda) through the nodes: a learner with n_step 3 asks the replay node for each
transition's next two steps over SampleBatch and trains on them; the replay node serves them
from its own episodes and refuses an n_step longer than the episodes, with the reason."""
import numpy as np
import pytest

from cdp_core.her import HerSettings
from cdp_core.training import read_csv
from cdp_bridge.convert import batch_from_response, sample_request
from conftest import reach_nodes_by_hand, task_spec_of

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]


def test_a_multi_step_learner_trains_on_later_steps_served_by_the_replay_node(
        processes, ros_client, tmp_path):
    from cdp_msgs.srv import SampleBatch

    learner, logs = reach_nodes_by_hand(
        processes, tmp_path, ("n_cycles:=10", "n_batches:=20", "batch_size:=128",
                              "n_step:=3", "n_step_lambda:=0.7"))
    assert learner.wait(timeout=300) == 0, logs["learner"].read_text()[-3000:]
    rows = read_csv(tmp_path / "run" / "progress.csv")
    assert [r["epoch"] for r in rows] == [0, 1] and rows[-1]["updates"] == 400, rows
    assert "SampleBatch unusable" not in logs["learner"].read_text()

    spec = task_spec_of().episode
    client = ros_client.node.create_client(SampleBatch, "sample_batch")
    her = HerSettings("future", 4)
    answer = ros_client.call(client, sample_request(64, her, n_step=3))
    assert answer.success, answer.message
    batch = batch_from_response(answer, spec, n_step=3)
    assert batch.later_o.shape == (64, 2, spec.obs_dim) and batch.later_r.shape == (64, 2)
    # Each later step continues the transition: the gripper moves at most a few cm a step
    # (the first 3 observation values are its position), and a step past the episode's end
    # repeats o_T.
    step = np.abs(batch.later_o[:, 0, :3] - batch.o2[:, :3]).max(axis=1)
    inside = batch.t + 1 <= spec.horizon - 1
    assert inside.any() and (step[inside] < 0.1).all(), step[inside].max()
    np.testing.assert_array_equal(batch.later_o[~inside, 0], batch.o2[~inside])
    assert set(np.unique(batch.later_r)) <= {-1.0, 0.0}
    too_long = ros_client.call(client, sample_request(8, her, n_step=spec.horizon + 1))
    assert not too_long.success and "n_step must be in 1..16" in too_long.message
