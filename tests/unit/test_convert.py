"""Message conversion: numpy -> message -> numpy is exact, and bad messages are refused."""
import numpy as np
import pytest

import cdp_msgs.msg as cdp_msgs
from cdp_msgs.srv import RefitDensity, SampleBatch, UpdatePriorities

from cdp_core.agent import Agent, AgentConfig
from cdp_core.episode import EpisodeArrays, EpisodeRejected
from cdp_core.policy import NumpyActor, actor_for_task
from cdp_core.replay import Batch
from cdp_core.spec import EpisodeSpec
from cdp_bridge.convert import (batch_from_response, episode_from_msg, fill_episode_msg,
                               fill_policy_msg, fill_refusal, fill_sample_response,
                               snapshot_from_msg)

SPEC = EpisodeSpec("FetchPush-v4", horizon=50, obs_dim=25, goal_dim=3, action_dim=4)


def random_episode(rng):
    T = SPEC.horizon
    return EpisodeArrays(
        rng.normal(size=(T + 1, 25)).astype(np.float32), rng.normal(size=(T + 1, 3)).astype(np.float32),
        rng.normal(size=(T, 3)).astype(np.float32), rng.uniform(-1, 1, (T, 4)).astype(np.float32),
        rng.random(T) < 0.3)


def test_episode_round_trip():
    rng = np.random.default_rng(0)
    ep = random_episode(rng)
    msg = fill_episode_msg(cdp_msgs.Episode(), SPEC, ep, "env_node_0", 7, 3)
    assert msg.source == "env_node_0" and msg.sequence == 7 and msg.policy_version == 3
    back = episode_from_msg(msg, SPEC)
    for name in ("observations", "achieved_goals", "desired_goals", "actions", "is_success"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ep, name))


def test_episode_message_with_bad_content_is_rejected():
    rng = np.random.default_rng(1)
    msg = fill_episode_msg(cdp_msgs.Episode(), SPEC, random_episode(rng), "e", 0, 0)
    msg.actions = msg.actions[:-1]
    with pytest.raises(EpisodeRejected, match="actions"):
        episode_from_msg(msg, SPEC)


@pytest.mark.parametrize("shape", [{}, {"algorithm": "sac", "layer_norm": True, "activation": "gelu"},
                                   {"algorithm": "td3", "layer_norm": True, "activation": "elu"}])
def test_policy_round_trip_gives_the_same_actions(shape):
    agent = Agent(SPEC, AgentConfig(hidden_size=32, **shape))
    rng = np.random.default_rng(2)
    agent.update_normalizers(rng.normal(3, 2, (500, 25)), rng.normal(-1, 0.5, (500, 3)))
    msg = fill_policy_msg(cdp_msgs.PolicyParams(), agent.snapshot(5), test_epoch=2)
    assert msg.version == 5 and msg.test_epoch == 2
    assert (msg.activation, msg.layer_norm) == (shape.get("activation", "relu"),
                                                shape.get("layer_norm", False))
    actor = NumpyActor(snapshot_from_msg(msg))
    o, g = rng.normal(3, 2, (64, 25)).astype(np.float32), rng.normal(-1, .5, (64, 3)).astype(np.float32)
    np.testing.assert_allclose(actor.act(o, g), agent.act(o, g), atol=1e-5)


def test_policy_message_with_an_unknown_activation_or_a_wrong_layer_norm_is_rejected():
    agent = Agent(SPEC, AgentConfig(hidden_size=16, layer_norm=True))
    msg = fill_policy_msg(cdp_msgs.PolicyParams(), agent.snapshot(0))
    msg.activation = "softsign"
    with pytest.raises(ValueError, match="unknown activation 'softsign'"):
        snapshot_from_msg(msg)
    msg = fill_policy_msg(cdp_msgs.PolicyParams(), agent.snapshot(0))
    msg.layer_norm = False  # the weights then hold 2 x 3 x 16 values too many
    with pytest.raises(ValueError, match="weights"):
        snapshot_from_msg(msg)


def test_policy_message_with_wrong_weight_count_is_rejected():
    agent = Agent(SPEC, AgentConfig(hidden_size=16))
    msg = fill_policy_msg(cdp_msgs.PolicyParams(), agent.snapshot(0))
    msg.weights = msg.weights[:-3]
    with pytest.raises(ValueError, match="weights"):
        snapshot_from_msg(msg)


def test_policy_for_another_task_or_size_is_refused():
    agent = Agent(SPEC, AgentConfig(hidden_size=16))
    snapshot = snapshot_from_msg(fill_policy_msg(cdp_msgs.PolicyParams(), agent.snapshot(3)))
    assert actor_for_task(snapshot, SPEC).version == 3
    with pytest.raises(ValueError, match="policy for 'FetchPush-v4', this node runs 'FetchSlide-v4'"):
        actor_for_task(snapshot, EpisodeSpec("FetchSlide-v4", 50, 25, 3, 4))
    with pytest.raises(ValueError, match="do not fit the task"):
        actor_for_task(snapshot, EpisodeSpec("FetchPush-v4", 50, 10, 3, 4))


def sample_batch(rng, n=32, weights=True, extras=("complementary_density",)):
    return Batch(o=rng.normal(size=(n, 25)).astype(np.float32),
                 g=rng.normal(size=(n, 3)).astype(np.float32),
                 u=rng.uniform(-1, 1, (n, 4)).astype(np.float32),
                 o2=rng.normal(size=(n, 25)).astype(np.float32),
                 r=-(rng.random(n) < 0.5).astype(np.float32),
                 slots=rng.integers(0, 1000, n).astype(np.uint32),
                 t=rng.integers(0, 50, n).astype(np.uint32),
                 weights=rng.random(n).astype(np.float32) if weights else None,
                 extras={name: rng.random(n).astype(np.float32) for name in extras})


@pytest.mark.parametrize("weights,extras", [(True, ()), (False, ("complementary_density",)),
                                            (False, ()), (True, ("a", "b", "c"))])
def test_sample_batch_round_trip(weights, extras):
    batch = sample_batch(np.random.default_rng(3), weights=weights, extras=extras)
    response = fill_sample_response(SampleBatch.Response(), SPEC, batch, episodes_stored=77)
    assert response.success and response.batch_size == 32 and response.episodes_stored == 77
    back = batch_from_response(response, SPEC)
    for name in ("o", "g", "u", "o2", "r", "slots", "t"):
        np.testing.assert_array_equal(getattr(back, name), getattr(batch, name))
    if batch.weights is None:
        assert back.weights is None
    else:
        np.testing.assert_array_equal(back.weights, batch.weights)
    assert list(back.extras) == list(extras)  # in order, each its own block
    for name in extras:
        np.testing.assert_array_equal(back.extras[name], batch.extras[name])


def test_later_steps_travel_with_a_multi_step_batch_and_must_match_the_request():
    rng = np.random.default_rng(5)
    batch = sample_batch(rng)
    batch.later_o = rng.normal(size=(32, 2, 25)).astype(np.float32)
    batch.later_r = -(rng.random((32, 2)) < 0.5).astype(np.float32)
    response = fill_sample_response(SampleBatch.Response(), SPEC, batch, episodes_stored=9)
    back = batch_from_response(response, SPEC, n_step=3)
    np.testing.assert_array_equal(back.later_o, batch.later_o)
    np.testing.assert_array_equal(back.later_r, batch.later_r)
    with pytest.raises(ValueError, match="later_o has 1600 values, expected 0"):
        batch_from_response(response, SPEC)  # one-step request, multi-step answer
    with pytest.raises(ValueError, match="later_o has 1600 values, expected 2400"):
        batch_from_response(response, SPEC, n_step=4)
    plain = fill_sample_response(SampleBatch.Response(), SPEC, sample_batch(rng), 9)
    assert batch_from_response(plain, SPEC).later_o is None
    with pytest.raises(ValueError, match="later_o has 0 values, expected 1600"):
        batch_from_response(plain, SPEC, n_step=3)
    values = list(response.later_r)
    values[7] = float("nan")
    response.later_r = values
    with pytest.raises(ValueError, match="later_r contains NaN"):
        batch_from_response(response, SPEC, n_step=3)


@pytest.mark.parametrize("field,value,reason", [
    ("o", [0.0] * 10, "o has 10 values, expected 800"),
    ("r", [0.0] * 31, "r has 31 values"),
    ("weights", [1.0] * 5, "weights has 5 values, expected 0 or 32"),
    ("obs_dim", 10, "dimensions"),
    ("batch_size", 0, "empty batch"),
    ("u", None, "u contains NaN"),
    ("weights", -1.0, "negative"),
    ("extra_values", [0.5] * 31, "extra_values has 31 values, expected 1 x 32"),
    ("extra_names", ["complementary_density", "complementary_density"], "must be distinct"),
    ("extra_names", [""], "must be distinct and non-empty"),
    ("extra_names", ["a", "b"], "extra_values has 32 values, expected 2 x 32"),
    ("extra_values", float("nan"), "extra_values contains NaN"),
])
def test_unusable_sample_batch_answers_are_refused(field, value, reason):
    response = fill_sample_response(SampleBatch.Response(), SPEC,
                                    sample_batch(np.random.default_rng(4)), 10)
    if value is None:
        values = list(response.u)
        values[5] = float("inf")
        response.u = values
    elif field == "extra_values" and not isinstance(value, list):
        values = list(response.extra_values)
        values[3] = value
        response.extra_values = values
    elif value == -1.0:
        values = list(response.weights)
        values[0] = -0.5
        response.weights = values
    else:
        setattr(response, field, value)
    with pytest.raises(ValueError, match=reason):
        batch_from_response(response, SPEC)


def test_a_refused_request_of_each_service_answers_the_reason_nothing_served_and_the_buffer_size():
    sample = SampleBatch.Response(batch_size=7, episodes_stored=1)
    assert fill_refusal(sample, "why", 12, 600) is sample
    assert (sample.success, sample.message, sample.batch_size, sample.episodes_stored) == (
        False, "why", 0, 12)
    refit = fill_refusal(RefitDensity.Response(success=True), "epoch -1 is negative", 12, 600)
    assert (refit.success, refit.message, refit.stored_episodes, refit.stored_transitions) == (
        False, "epoch -1 is negative", 12, 600)
    update = fill_refusal(UpdatePriorities.Response(updated=5, success=True), "bad", 12, 600)
    assert (update.success, update.message, update.updated) == (False, "bad", 0)
