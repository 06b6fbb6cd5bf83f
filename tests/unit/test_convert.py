"""Message conversion: numpy -> message -> numpy is exact, and bad messages are refused."""
import numpy as np
import pytest

pytest.importorskip("rclpy")
cdp_msgs = pytest.importorskip("cdp_msgs.msg")

from cdp_core.ddpg import DDPGAgent, DDPGConfig  # noqa: E402
from cdp_core.episode import EpisodeArrays, EpisodeRejected  # noqa: E402
from cdp_core.policy import NumpyActor  # noqa: E402
from cdp_core.spec import EpisodeSpec  # noqa: E402
from cdp_tools.convert import (episode_from_msg, fill_episode_msg, fill_policy_msg,  # noqa: E402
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


def test_policy_round_trip_gives_the_same_actions():
    agent = DDPGAgent(SPEC, DDPGConfig(hidden_size=32))
    rng = np.random.default_rng(2)
    agent.update_normalizers(rng.normal(3, 2, (500, 25)), rng.normal(-1, 0.5, (500, 3)))
    msg = fill_policy_msg(cdp_msgs.PolicyParams(), agent.snapshot(5), test_epoch=2)
    assert msg.version == 5 and msg.test_epoch == 2
    actor = NumpyActor(snapshot_from_msg(msg))
    o, g = rng.normal(3, 2, (64, 25)).astype(np.float32), rng.normal(-1, .5, (64, 3)).astype(np.float32)
    np.testing.assert_allclose(actor.act(o, g), agent.act(o, g), atol=1e-5)


def test_policy_message_with_wrong_weight_count_is_rejected():
    agent = DDPGAgent(SPEC, DDPGConfig(hidden_size=16))
    msg = fill_policy_msg(cdp_msgs.PolicyParams(), agent.snapshot(0))
    msg.weights = msg.weights[:-3]
    with pytest.raises(ValueError, match="weights"):
        snapshot_from_msg(msg)
