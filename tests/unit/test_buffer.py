import numpy as np
import pytest

from cdp_core.buffer import EpisodeBuffer
from cdp_core.episode import EpisodeRejected, episode_from_flat
from cdp_core.spec import EpisodeSpec

SPEC = EpisodeSpec("FetchPush-v4", horizon=5, obs_dim=3, goal_dim=2, action_dim=2)


def flat_episode(value=0.0, spec=SPEC, **overrides):
    T = spec.horizon
    fields = dict(
        env_id=spec.env_id, horizon=T, obs_dim=spec.obs_dim, goal_dim=spec.goal_dim,
        action_dim=spec.action_dim,
        observations=np.full((T + 1) * spec.obs_dim, value, np.float32),
        achieved_goals=np.full((T + 1) * spec.goal_dim, value, np.float32),
        desired_goals=np.full(T * spec.goal_dim, value, np.float32),
        actions=np.full(T * spec.action_dim, value, np.float32),
        is_success=[False] * T,
    )
    fields.update(overrides)
    return fields


def test_valid_episode_reshapes():
    ep = episode_from_flat(SPEC, **flat_episode(1.5))
    assert ep.observations.shape == (6, 3) and ep.desired_goals.shape == (5, 2)
    assert ep.actions.shape == (5, 2) and ep.is_success.shape == (5,)


@pytest.mark.parametrize("override,reason", [
    ({"env_id": "FetchSlide-v4"}, "env id"),
    ({"horizon": 6}, "dimensions"),
    ({"obs_dim": 4}, "dimensions"),
    ({"observations": np.zeros(17, np.float32)}, "observations has 17"),
    ({"actions": np.zeros(11, np.float32)}, "actions has 11"),
    ({"desired_goals": np.zeros(0, np.float32)}, "desired_goals has 0"),
    ({"is_success": [True] * 4}, "is_success"),
    ({"achieved_goals": np.r_[np.full(11, 0, np.float32), np.nan]}, "NaN"),
    ({"observations": np.r_[np.full(17, 0, np.float32), np.inf]}, "NaN or Inf"),
])
def test_bad_episodes_are_rejected_with_reason(override, reason):
    with pytest.raises(EpisodeRejected, match=reason):
        episode_from_flat(SPEC, **flat_episode(**override))


def test_ring_buffer_overwrites_oldest():
    buf = EpisodeBuffer(SPEC, capacity_transitions=3 * SPEC.horizon + 2)
    assert buf.capacity == 3
    slots = [buf.store(episode_from_flat(SPEC, **flat_episode(float(i)))) for i in range(5)]
    assert slots == [0, 1, 2, 0, 1]
    assert buf.size == 3 and buf.stored_total == 5 and buf.transitions == 15
    np.testing.assert_array_equal(buf.o[:, 0, 0], [3, 4, 2])
    assert buf.trajectory_features().shape == (3, (SPEC.horizon + 1) * SPEC.goal_dim)


def test_capacity_must_hold_an_episode():
    with pytest.raises(ValueError):
        EpisodeBuffer(SPEC, capacity_transitions=4)
