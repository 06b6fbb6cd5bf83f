"""The env node's core: RolloutWorker (episodes from N envs) and PolicyLag (pacing)."""
import numpy as np
import pytest

from cdp_core.agent import Agent, AgentConfig
from cdp_core.policy import NumpyActor
from cdp_core.rollout import PolicyLag, RolloutWorker

TASK = "FetchReach-v4"


@pytest.fixture(scope="module")
def actor():
    worker = RolloutWorker(TASK, 1, seed=0)
    agent = Agent(worker.spec, AgentConfig(hidden_size=16), seed=1)
    worker.close()
    return NumpyActor(agent.snapshot(4))


def test_episodes_are_consistent_with_the_environment():
    worker = RolloutWorker(TASK, 3, seed=5)
    try:
        batch = worker.collect(None)
        s = worker.spec
        assert batch.observations.shape == (3, s.horizon + 1, s.obs_dim)
        assert batch.achieved_goals.shape == (3, s.horizon + 1, s.goal_dim)
        assert batch.desired_goals.shape == (3, s.horizon, s.goal_dim)
        assert batch.actions.shape == (3, s.horizon, s.action_dim)
        assert np.abs(batch.actions).max() <= 1.0 and batch.actions.std() > 0.3  # uniform
        # A desired goal holds for its whole episode; each env has its own.
        assert np.all(batch.desired_goals == batch.desired_goals[:, :1])
        assert len({tuple(g) for g in batch.desired_goals[:, 0]}) == 3
        # Returns are the task's rewards of (ag_{t+1}, g): steps and goals line up.
        reward = worker.envs[0].unwrapped.compute_reward
        for i in range(3):
            r = reward(batch.achieved_goals[i, 1:], batch.desired_goals[i], None)
            assert batch.returns[i] == pytest.approx(r.sum())
            np.testing.assert_array_equal(batch.is_success[i], r == 0)
        np.testing.assert_array_equal(batch.final_success, batch.is_success[:, -1])
        ep = batch.episode(1)
        np.testing.assert_array_equal(ep.observations, batch.observations[1])
    finally:
        worker.close()


def test_same_seed_same_episodes_and_each_reset_a_new_one(actor):
    a, b, c = (RolloutWorker(TASK, 2, seed=s) for s in (7, 7, 8))
    try:
        first_a, first_b, first_c = (w.collect(actor, explore=True) for w in (a, b, c))
        np.testing.assert_array_equal(first_a.observations, first_b.observations)
        np.testing.assert_array_equal(first_a.actions, first_b.actions)
        assert not np.array_equal(first_a.desired_goals, first_c.desired_goals)
        second = a.collect(actor, explore=True)
        assert not np.array_equal(second.desired_goals, first_a.desired_goals)
    finally:
        for w in (a, b, c):
            w.close()


def test_test_rollouts_act_deterministically_and_exploration_adds_noise(actor):
    worker = RolloutWorker(TASK, 1, seed=3, noise_eps=0.2, random_eps=0.3)
    try:
        test = worker.collect(actor, explore=False)
        np.testing.assert_allclose(
            test.actions[0], actor.act(test.observations[0, :-1], test.desired_goals[0]),
            atol=1e-6)
        explored = worker.collect(actor, explore=True)
        greedy = actor.act(explored.observations[0, :-1], explored.desired_goals[0])
        assert np.abs(explored.actions[0] - greedy).mean() > 0.05
        assert np.abs(explored.actions).max() <= 1.0
    finally:
        worker.close()


def run_lag(lag: PolicyLag, versions_published: list[int]) -> int:
    """Batches collected before the node must wait, given the versions it received."""
    for v in versions_published:
        lag.on_policy(v)
    n = 0
    while lag.may_collect() and n < 1000:
        lag.collected()
        n += 1
    return n


def test_policy_lag_fresh_run():
    lag = PolicyLag(1)
    assert run_lag(lag, []) == 2           # random actions, up to max_lag + 1 batches
    assert run_lag(lag, [0]) == 0          # version 0: untrained; batch 2 needs version 1
    assert run_lag(lag, [1]) == 1
    assert run_lag(lag, [2, 3]) == 2


def test_policy_lag_holds_after_a_learner_resumes_from_a_checkpoint():
    # A fresh env node and a learner restored at version 500: the same lead as a fresh run
    # (before, version 500 >= batch - 1 let the node run 500 batches ahead).
    lag = PolicyLag(1)
    assert run_lag(lag, [500]) == 2
    assert run_lag(lag, [501]) == 1


def test_policy_lag_restarts_when_the_learner_restarts():
    lag = PolicyLag(1)
    run_lag(lag, [0])
    run_lag(lag, [1, 2, 3, 4, 5, 6])
    assert lag.on_policy(3)               # back to a checkpoint's version: a new learner
    assert lag.batches == 0
    assert run_lag(lag, []) == 2
    assert run_lag(lag, [4]) == 1
    assert not lag.on_policy(4)           # the same version again (a test request) is no restart


def test_policy_lag_off():
    assert run_lag(PolicyLag(-1), []) == 1000


def test_policy_lag_restarts_with_a_new_learner_incarnation_at_the_same_version():
    # The learner died after its checkpoint at version 20 and before publishing 21: its
    # restart publishes 20 again, and only its incarnation tells (else both sides wait).
    lag = PolicyLag(1)
    for v in range(21):
        lag.on_policy(v, incarnation=1)
        run_lag(lag, [])
    assert not lag.may_collect()
    assert lag.on_policy(20, incarnation=2)
    assert run_lag(lag, []) == 2


def test_policy_lag_counts_the_random_batches_a_learner_trained_on_before_its_first_policy():
    # The learner trained its first two cycles on this node's two random batches before the
    # node took a policy: publication 2 (version 2) is the node's first. Counted from version
    # 2, the node would wait for version 3, which needs a third batch: both would wait.
    lag = PolicyLag(1)
    assert run_lag(lag, []) == 2
    lag.on_policy(2, incarnation=1, sequence=2)
    assert lag.first_version == 0
    assert run_lag(lag, []) == 2           # batches 2 and 3, as a node that saw version 2 does
    lag.on_policy(3, incarnation=1, sequence=3)
    assert run_lag(lag, []) == 1


def test_policy_lag_a_resumed_learners_first_publication_counts_nothing_as_trained():
    # A learner restored at version 500 publishes it first (publication 0): the node's random
    # batches made before it are not yet trained on, whatever their number.
    lag = PolicyLag(1)
    assert run_lag(lag, []) == 2
    lag.on_policy(500, incarnation=7, sequence=0)
    assert lag.first_version == 500 and run_lag(lag, []) == 0
    # One cycle later (publication 1), and a node that took it first: one of its batches
    # counted as trained on, so one more batch (the lead of a node that saw 500, then 501).
    late = PolicyLag(1)
    run_lag(late, [])
    late.on_policy(501, incarnation=7, sequence=1)
    assert late.first_version == 500 and run_lag(late, []) == 1
    late.on_policy(502, incarnation=7, sequence=2)
    assert run_lag(late, []) == 1


def test_policy_lag_a_restarted_learner_counts_from_its_first_policy():
    lag = PolicyLag(1)
    run_lag(lag, [])
    lag.on_policy(0, incarnation=1, sequence=0)
    for v in range(1, 6):
        lag.on_policy(v, incarnation=1, sequence=v)
        run_lag(lag, [])
    assert lag.on_policy(5, incarnation=2, sequence=3)  # the batches made before are the old one's
    assert lag.first_version == 5 and lag.batches == 0
