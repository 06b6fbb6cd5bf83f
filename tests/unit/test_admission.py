"""What an episode must be to be taken in: inside the task's bounds, and seen only once."""
import numpy as np
import pytest

from cdp_core.envs import make_env, spec_of
from cdp_core.episode import EpisodeAdmission, EpisodeRejected, SeenSequences, episode_from_flat
from cdp_core.rollout import RolloutWorker
from cdp_core.spec import EpisodeSpec
from test_buffer import flat_episode

SPEC = EpisodeSpec("FetchPush-v4", horizon=5, obs_dim=3, goal_dim=2, action_dim=2,
                   max_abs_action=1.0, max_abs_observation=100.0, max_abs_goal=10.0)


@pytest.mark.parametrize("field,value,reason", [
    ("observations", 1e30, r"observations holds 1e\+30, outside this task's bound \|x\| <= 100"),
    ("observations", -3.4e38, "observations holds 3.4e"),
    ("achieved_goals", 1e30, "achieved_goals holds 1e"),
    ("desired_goals", -11.0, "desired_goals holds 11"),
    ("actions", 5.0, r"actions holds 5.0, outside this task's bound \|x\| <= 1.0"),
    ("actions", 1.001, r"actions holds 1\.001, "),  # as sent, not rounded to 1
    ("observations", 100.1, r"observations holds 100\.1, "),
])
def test_finite_but_absurd_values_are_refused(field, value, reason):
    n = len(flat_episode(spec=SPEC)[field])
    values = np.zeros(n, np.float32)
    values[n // 2] = value
    with pytest.raises(EpisodeRejected, match=reason):
        episode_from_flat(SPEC, **flat_episode(spec=SPEC, **{field: values}))


def test_values_at_the_bounds_are_kept():
    ep = episode_from_flat(SPEC, **flat_episode(spec=SPEC, actions=np.full(10, -1.0, np.float32),
                                                 observations=np.full(18, 99.0, np.float32),
                                                 desired_goals=np.full(10, 10.0, np.float32)))
    assert ep.actions.min() == -1.0


@pytest.mark.parametrize("task", ["FetchReach-v4", "FetchPickAndPlace-v4",
                                  "HandManipulateBlockRotateXYZ-v1"])
def test_every_task_has_bounds_and_its_own_episodes_pass(task):
    env = make_env(task)
    spec = spec_of(env, task)
    env.close()
    assert spec.max_abs_action == 1.0
    assert 10 <= spec.max_abs_observation < 1e4 and 1 < spec.max_abs_goal < 1e3
    worker = RolloutWorker(task, 1, seed=2, random_eps=1.0)
    batch = worker.collect(None)
    worker.close()
    ep = batch.episode(0)
    fields = dict(env_id=task, horizon=spec.horizon, obs_dim=spec.obs_dim,
                  goal_dim=spec.goal_dim, action_dim=spec.action_dim,
                  observations=ep.observations, achieved_goals=ep.achieved_goals,
                  desired_goals=ep.desired_goals, actions=ep.actions, is_success=ep.is_success)
    episode_from_flat(spec, **fields)  # the simulator's own episodes are never refused


def test_seen_sequences_in_order_out_of_order_and_after_a_gap():
    seen = SeenSequences(max_pending=3)
    for s in (0, 1, 3, 2):
        assert s not in seen
        seen.add(s)
    assert seen.prefix == 4 and not seen.above and all(s in seen for s in range(4))
    for s in (5, 6, 7, 8):  # 4 never comes: the pending set is cut at 3
        seen.add(s)
    assert 4 in seen and seen.prefix == 9 and not seen.above


def admit(admission, source="env_node_0", incarnation=1, sequence=0, value=0.0):
    return admission.admit(source, incarnation, sequence, **flat_episode(value, spec=SPEC))


def test_duplicates_refused_restarts_recognised_gaps_noted():
    admission = EpisodeAdmission(SPEC)
    assert admit(admission, sequence=0)[1] == ""
    assert admit(admission, sequence=1)[1] == ""
    with pytest.raises(EpisodeRejected, match="duplicate: episode 1 of 'env_node_0'"):
        admit(admission, sequence=1)
    with pytest.raises(EpisodeRejected, match="duplicate: episode 0"):
        admit(admission, sequence=0)
    _, note = admit(admission, sequence=4)
    assert "episodes 2..3 of 'env_node_0' have not arrived" in note
    assert admit(admission, sequence=2)[1] == ""  # late, not lost: taken
    # The same name restarted: sequence 0 again, a new incarnation, not a duplicate.
    _, note = admit(admission, incarnation=2, sequence=0)
    assert "new incarnation 2 of 'env_node_0'" in note
    # Another source has its own sequence space.
    assert admit(admission, source="env_node_1", sequence=0)[1] == ""


def test_an_invalid_episode_is_not_counted_as_seen():
    admission = EpisodeAdmission(SPEC)
    with pytest.raises(EpisodeRejected, match="outside"):
        admit(admission, sequence=0, value=1e30)
    admit(admission, sequence=0)  # the valid episode with that sequence is still taken


def test_seen_state_round_trips_and_merges():
    admission = EpisodeAdmission(SPEC)
    for sequence in (0, 1, 2, 5, 7):
        admit(admission, sequence=sequence)
    admit(admission, source="env_node_1", incarnation=9, sequence=0)
    state = admission.state()
    restarted = EpisodeAdmission(SPEC)
    restarted.restore(state)
    for sequence in (0, 1, 2, 5, 7):
        with pytest.raises(EpisodeRejected, match="duplicate"):
            admit(restarted, sequence=sequence)
    with pytest.raises(EpisodeRejected, match="duplicate"):
        admit(restarted, source="env_node_1", incarnation=9, sequence=0)
    admit(restarted, sequence=3)  # never seen: taken
    # Marks (from an episode log) and a restore merge: the union is seen.
    merged = EpisodeAdmission(SPEC)
    merged.mark("env_node_0", 1, 4)
    merged.mark("env_node_0", 1, 4)  # idempotent
    merged.restore(state)
    assert merged.seen[("env_node_0", 1)].state() == [3, [4, 5, 7]]
    merged.mark("env_node_0", 1, 3)
    assert merged.seen[("env_node_0", 1)].state() == [6, [7]]
