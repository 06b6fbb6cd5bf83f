"""MHER(lambda): multi-step relabelled returns. The later steps a batch carries, the
lambda-weighted target the agent computes from them (checked against the formula written out
by hand), cut at the episode's end, and their round trip through SampleBatch."""
import numpy as np
import pytest
import torch

from cdp_core.agent import Agent
from cdp_core.config import AgentConfig
from cdp_core.episode import EpisodeArrays
from cdp_core.her import MAX_N_STEP, LaterSteps, check_n_step, later_steps
from cdp_core.replay import ReplayConfig, ReplayMemory, RequestRefused
from cdp_core.spec import EpisodeSpec

T = 10
SPEC = EpisodeSpec("FetchPush-v4", horizon=T, obs_dim=2, goal_dim=1, action_dim=1)


def reward_fn(ag2, g):
    return -(np.abs(ag2 - g)[..., 0] > 0.5).astype(np.float32)


def counting_buffer(episodes: int = 3):
    """o[e, s] = (s, e) and ag[e, s] = s: every gathered value names its step."""
    steps = np.arange(T + 1, dtype=np.float32)
    o = np.stack([np.stack([steps, np.full(T + 1, e, np.float32)], 1) for e in range(episodes)])
    ag = np.tile(steps[None, :, None], (episodes, 1, 1))
    return o, ag


def test_later_steps_are_the_next_observations_and_rewards_and_repeat_the_last_step():
    o, ag = counting_buffer()
    slots, t = np.array([0, 2, 1, 1]), np.array([0, 3, T - 2, T - 1])
    goals = np.array([[2.0], [9.0], [9.0], [5.0]], np.float32)
    later_o, later_r = later_steps(o, ag, slots, t, goals, 4, reward_fn)
    assert later_o.shape == (4, 3, 2) and later_r.shape == (4, 3)
    # o_{t+k+1} for k = 1..3, the episode's last observation (o_T) repeated past its end.
    np.testing.assert_array_equal(later_o[:, :, 0], [[2, 3, 4], [5, 6, 7], [10, 10, 10],
                                                     [10, 10, 10]])
    np.testing.assert_array_equal(later_o[:, :, 1], np.repeat(slots[:, None], 3, 1))
    # r(ag_{t+k+1}, g) under each transition's own goal.
    np.testing.assert_array_equal(later_r, [[0, -1, -1], [-1, -1, -1], [-1, -1, -1],
                                            [-1, -1, -1]])
    valid = LaterSteps.of(later_o, later_r, t, T).valid
    np.testing.assert_array_equal(valid, [[1, 1, 1], [1, 1, 1], [1, 0, 0], [0, 0, 0]])


def test_n_step_is_bounded_by_the_horizon_and_the_limit():
    check_n_step(1, 50)
    check_n_step(MAX_N_STEP, 50)
    for bad, horizon in ((0, 50), (MAX_N_STEP + 1, 50), (6, 5)):
        with pytest.raises(ValueError, match="n_step"):
            check_n_step(bad, horizon)
    with pytest.raises(ValueError, match="n_step"):
        AgentConfig(n_step=0)
    with pytest.raises(ValueError, match="n_step_lambda"):
        AgentConfig(n_step=3, n_step_lambda=0.0)


def test_the_replay_memory_serves_later_steps_from_its_own_episodes():
    rng = np.random.default_rng(0)
    memory = ReplayMemory(SPEC, reward_fn, ReplayConfig(max_batch_size=512))
    for _ in range(5):
        memory.add_episode(EpisodeArrays(rng.normal(size=(T + 1, 2)).astype(np.float32),
                                         rng.normal(size=(T + 1, 1)).astype(np.float32),
                                         rng.normal(size=(T, 1)).astype(np.float32),
                                         rng.normal(size=(T, 1)).astype(np.float32),
                                         np.zeros(T, bool)))
    one = memory.sample(64)
    assert one.later_o is None and one.later_r is None
    batch = memory.sample(256, n_step=3)
    b = memory.buffer
    for k in (1, 2):
        after = np.minimum(batch.t + k, T - 1) + 1
        np.testing.assert_array_equal(batch.later_o[:, k - 1], b.o[batch.slots, after])
        np.testing.assert_array_equal(batch.later_r[:, k - 1],
                                      reward_fn(b.ag[batch.slots, after], batch.g))
    with pytest.raises(RequestRefused, match="n_step"):
        memory.sample(8, n_step=T + 1)


def agent(n_step: int, lam: float) -> Agent:
    a = Agent(SPEC, AgentConfig(n_step=n_step, n_step_lambda=lam, gamma=0.9), seed=3)
    rng = np.random.default_rng(1)
    a.update_normalizers(rng.normal(size=(1, 20, 2)), rng.normal(size=(1, 20, 1)))
    return a


def test_the_target_is_the_lambda_weighted_mean_of_the_n_step_returns_cut_at_the_end():
    n_step, lam, gamma, n = 3, 0.5, 0.9, 6
    a = agent(n_step, lam)
    rng = np.random.default_rng(2)
    o2, g = rng.normal(size=(n, 2)), rng.normal(size=(n, 1))
    r = -rng.integers(0, 2, n).astype(np.float32)
    later_o = rng.normal(size=(n, n_step - 1, 2))
    later_r = -rng.integers(0, 2, (n, n_step - 1)).astype(np.float32)
    t = np.array([0, 4, T - 3, T - 2, T - 1, 1])
    later = LaterSteps.of(later_o, later_r, t, T)

    def value(obs):  # V_targ of DDPG at the normalized (obs, g)
        with torch.no_grad():
            x = torch.as_tensor(a._normalized(obs, g), dtype=torch.float32)
            return a.critic_target(x, a.actor_target(x)).numpy().reshape(-1)

    v = [value(o2)] + [value(later_o[:, k]) for k in range(n_step - 1)]
    expected = []
    for i in range(n):
        returns = [r[i] + gamma * v[0][i]]  # y_1
        ret = r[i]
        for k in range(1, n_step):
            if t[i] + k <= T - 1:  # step t+k inside the episode
                ret += gamma ** k * later_r[i, k - 1]
                returns.append(ret + gamma ** (k + 1) * v[k][i])
            else:
                returns.append(returns[-1])
        w = [lam ** j for j in range(n_step)]
        expected.append(np.clip(np.dot(w, returns) / sum(w), -1 / (1 - gamma), 0))
    x2 = torch.as_tensor(a._normalized(o2, g), dtype=torch.float32)
    x_later = torch.as_tensor(a._normalized(later_o.reshape(-1, 2), np.repeat(g, 2, 0)),
                              dtype=torch.float32).reshape(n, 2, -1)
    got = a._targets(x2, torch.as_tensor(r), (x_later, torch.as_tensor(later_r),
                                              torch.as_tensor(later.valid, dtype=torch.float32)))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5, atol=1e-6)
    # The last step of an episode has no later step: its target is the one-step target.
    one_step = a._targets(x2, torch.as_tensor(r))
    assert got[4] == pytest.approx(float(one_step[4]), abs=1e-6)
    assert not np.allclose(got.numpy()[:2], one_step.numpy()[:2])


@pytest.mark.parametrize("algorithm", ["ddpg", "td3", "sac"])
def test_every_learner_updates_with_later_steps_and_checks_their_shapes(algorithm):
    a = Agent(SPEC, AgentConfig(algorithm=algorithm, n_step=3), seed=0)
    rng = np.random.default_rng(0)
    n = 16
    o, g, o2 = rng.normal(size=(n, 2)), rng.normal(size=(n, 1)), rng.normal(size=(n, 2))
    u, r = rng.uniform(-1, 1, (n, 1)), -np.ones(n, np.float32)
    t = rng.integers(0, T, n)
    later = LaterSteps.of(rng.normal(size=(n, 2, 2)), -np.ones((n, 2), np.float32), t, T)
    info = a.update(o, g, u, o2, r, None, later)
    assert np.isfinite(info.critic_loss) and info.td_errors.shape == (n,)
    short = LaterSteps.of(rng.normal(size=(n, 1, 2)), -np.ones((n, 1), np.float32), t, T)
    with pytest.raises(ValueError, match="later steps"):
        a.update(o, g, u, o2, r, None, short)
