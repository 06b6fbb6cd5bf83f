"""Per-source health screening (cdp_core.source_health): a faulty source is held apart by its
share of the data, genuine sources never."""
import numpy as np
import pytest

from cdp_core.episode import EpisodeAdmission, EpisodeArrays, EpisodeRejected
from cdp_core.envs import make_env, spec_of
from cdp_core.rollout import RolloutWorker
from cdp_core.source_health import (HOLD_OUTLIERS, MIN_REFERENCE, READMIT_AFTER,
                                    REFERENCE_EPISODES, SourceHealth)
from cdp_core.spec import EpisodeSpec

SPEC = EpisodeSpec("Toy", horizon=10, obs_dim=3, goal_dim=2, action_dim=2, max_abs_action=1.0,
                   max_abs_observation=100.0, max_abs_goal=10.0)


def episode(rng, shift=0.0, spec=SPEC):
    T = spec.horizon
    return EpisodeArrays(
        observations=(rng.normal(0.5, 0.1, (T + 1, spec.obs_dim)) + shift).astype(np.float32),
        achieved_goals=rng.normal(1.0, 0.05, (T + 1, spec.goal_dim)).astype(np.float32),
        desired_goals=rng.normal(1.0, 0.05, (T, spec.goal_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, (T, spec.action_dim)).astype(np.float32),
        is_success=np.zeros(T, np.float32))


def at_the_bounds(spec=SPEC):
    T = spec.horizon
    return EpisodeArrays(np.full((T + 1, spec.obs_dim), 99.0, np.float32),
                         np.full((T + 1, spec.goal_dim), 9.9, np.float32),
                         np.full((T, spec.goal_dim), 9.9, np.float32),
                         np.full((T, spec.action_dim), 0.99, np.float32), np.zeros(T, np.float32))


@pytest.mark.parametrize("share", [0.1, 0.2, 0.4])
def test_a_faulty_source_among_several_is_held_apart_and_the_others_never(share):
    rng = np.random.default_rng(0)
    health = SourceHealth(SPEC, threshold=6.0)
    verdicts = {"env_node_0": [], "env_node_1": [], "faulty": []}
    for k in range(1000):
        if rng.random() < share:
            verdicts["faulty"].append(health.judge("faulty", at_the_bounds()))
        else:
            source = f"env_node_{k % 2}"
            verdicts[source].append(health.judge(source, episode(rng)))
    assert all(v == "" for v in verdicts["env_node_0"] + verdicts["env_node_1"])
    faulty = verdicts["faulty"]
    # Before MIN_REFERENCE episodes nothing is screened; after, every faulty one is refused.
    screened_from = next(i for i, v in enumerate(faulty) if v)
    assert all(faulty[screened_from:]), [v for v in faulty[screened_from:] if not v][:3]
    assert screened_from <= MIN_REFERENCE * share * 2 + 2
    assert health.held_sources() == ["faulty"]
    assert "episode mean 99.0 lies" in faulty[-1] and "from the median 0.5" in faulty[-1]
    assert health.report()["held_apart_sources"] == "faulty"


def test_a_held_source_is_readmitted_after_enough_inliers_in_a_row():
    rng = np.random.default_rng(1)
    log = []
    health = SourceHealth(SPEC, threshold=6.0, log=log.append)
    for k in range(100):
        health.judge(f"env_node_{k % 2}", episode(rng))
    for _ in range(HOLD_OUTLIERS):
        assert health.judge("robot", at_the_bounds()).startswith("outlier:")
    assert health.held_sources() == ["robot"] and "held apart" in log[-1]
    # Repaired: its good episodes are held apart until READMIT_AFTER in a row are inliers.
    verdicts = [health.judge("robot", episode(rng)) for _ in range(READMIT_AFTER + 5)]
    assert all(v.startswith("held apart") for v in verdicts[:READMIT_AFTER - 1])
    assert verdicts[READMIT_AFTER:] == [""] * 5
    assert health.held_sources() == [] and "readmitted" in log[-1]


def test_a_single_source_in_a_new_regime_is_readmitted_once_it_is_the_reference():
    """The stated limit: one source cannot be told apart from a new regime of itself."""
    rng = np.random.default_rng(2)
    health = SourceHealth(SPEC, threshold=6.0)
    for _ in range(REFERENCE_EPISODES):
        assert health.judge("robot", episode(rng)) == ""
    verdicts = [health.judge("robot", episode(rng, shift=60.0)) for _ in range(400)]
    assert verdicts[0].startswith("outlier:")
    first_trained = next(i for i, v in enumerate(verdicts) if v == "" and i > 0)
    assert REFERENCE_EPISODES // 2 <= first_trained <= REFERENCE_EPISODES // 2 + READMIT_AFTER + 5
    assert verdicts[-50:] == [""] * 50


def test_screening_off_and_unbounded_dimensions_screen_nothing():
    rng = np.random.default_rng(3)
    off = SourceHealth(SPEC, threshold=0.0)
    unbounded = SourceHealth(EpisodeSpec("Toy", 10, 3, 2, 2, max_abs_action=1.0), 6.0)
    for health in (off, unbounded):
        for _ in range(50):
            health.judge("a", episode(rng))
        assert health.judge("b", at_the_bounds()) == ""


def test_admission_refuses_what_the_screening_holds_apart_and_counts_it_seen():
    rng = np.random.default_rng(4)
    admission = EpisodeAdmission(SPEC, frozenset({"env_node_0", "faulty"}),
                                 SourceHealth(SPEC, threshold=6.0))

    def fields(e):
        return dict(env_id="Toy", horizon=10, obs_dim=3, goal_dim=2, action_dim=2,
                    observations=e.observations, achieved_goals=e.achieved_goals,
                    desired_goals=e.desired_goals, actions=e.actions, is_success=e.is_success)

    for k in range(MIN_REFERENCE):
        admission.admit("env_node_0", 1, k, **fields(episode(rng)))
    with pytest.raises(EpisodeRejected) as err:
        admission.admit("faulty", 1, 0, **fields(at_the_bounds()))
    assert err.value.kind == "outlier"
    assert admission.holds("faulty", 1, 0)  # a copy is a duplicate
    # The user's own bags are not screened.
    admission.admit("faulty", 1, 1, any_source=True, **fields(at_the_bounds()))


@pytest.mark.slow
@pytest.mark.parametrize("task", ["FetchPush-v4", "FetchReach-v4"])
def test_the_simulators_own_episodes_are_never_outliers(task):
    """Random-action episodes of two env nodes' worth of seeds, screened as a run would."""
    env = make_env(task)
    spec = spec_of(env, task)
    env.close()
    health = SourceHealth(spec, threshold=6.0)
    workers = [RolloutWorker(task, 8, seed=s, random_eps=1.0) for s in (1000, 2000)]
    try:
        verdicts = []
        for _ in range(15):
            for i, worker in enumerate(workers):
                batch = worker.collect(None)
                verdicts += [health.judge(f"env_node_{i}", batch.episode(j)) for j in range(8)]
    finally:
        for worker in workers:
            worker.close()
    assert len(verdicts) == 240 and [v for v in verdicts if v] == []


def test_a_restarted_screen_takes_its_state_up_and_refuses_what_it_refused():
    """A node restarted with an empty reference screened nothing for its first
    MIN_REFERENCE episodes, while the node beside it, not restarted, refused them: a
    faulty source's first episode after a learner's restart reached its normalizers. The
    state (reference and sources' records, through JSON) makes the restarted screen judge
    as the running one."""
    import json

    rng = np.random.default_rng(3)
    running = SourceHealth(SPEC, threshold=6.0)
    for k in range(REFERENCE_EPISODES + 37):  # the reference ring wraps
        running.judge(f"env_node_{k % 2}", episode(rng))
    for _ in range(HOLD_OUTLIERS):
        assert running.judge("faulty", at_the_bounds())
    restarted = SourceHealth(SPEC, threshold=6.0)
    restarted.restore(json.loads(json.dumps(running.state())))
    fresh = SourceHealth(SPEC, threshold=6.0)
    assert fresh.judge("faulty", at_the_bounds()) == ""  # what a bare restart did
    assert restarted.held_sources() == running.held_sources() == ["faulty"]
    assert restarted.filled == running.filled == REFERENCE_EPISODES
    probe = episode(rng, shift=3.0)
    assert restarted.score(SourceHealth.features(probe)) == running.score(
        SourceHealth.features(probe))
    assert restarted.judge("faulty", at_the_bounds()) == running.judge("faulty",
                                                                      at_the_bounds())
    assert restarted.state() == running.state()
