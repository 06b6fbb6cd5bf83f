"""The policy node's core (cdp_core.deploy): an exported file run by onnxruntime acts as the
stack's actor; every bad observation and every bad policy output gives the hold action with
the reason, never a NaN or an out-of-bound command; a goal run counts its steps and ends as
an episode does."""
import math

import numpy as np
import pytest

from cdp_core.agent import Agent
from cdp_core.config import AgentConfig, PolicyNodeConfig
from cdp_core.deploy import GoalRun, OnnxPolicy, PolicyGuard
from cdp_core.export import ExportError, PolicyInfo, export_onnx
from cdp_core.policy import NumpyActor
from cdp_core.rewards import GoalReward
from cdp_core.spec import EpisodeSpec, TaskSpec

TASK = TaskSpec(EpisodeSpec("FetchReach-v4", 50, 10, 3, 4, 1.0, 50.0, 50.0),
                GoalReward("distance", 0.05))
O, AG, G = np.full(10, 0.5, np.float32), np.zeros(3, np.float32), np.full(3, 0.02, np.float32)


def guard(act=lambda o, g: np.full((len(o), 4), 0.5, np.float32), **kwargs) -> PolicyGuard:
    return PolicyGuard(TASK, act, **kwargs)


def test_an_exported_file_run_by_onnxruntime_acts_as_the_stacks_actor(tmp_path):
    agent = Agent(TASK.episode, AgentConfig(hidden_size=32))
    path = str(tmp_path / "reach.onnx")
    export_onnx(agent.snapshot(3), PolicyInfo(TASK, 3, 1, "ddpg"), path)
    policy = OnnxPolicy(path)
    assert policy.task == TASK and policy.version == 3
    o = np.random.default_rng(0).normal(0, 2, (64, 10)).astype(np.float32)
    g = np.random.default_rng(1).normal(0, 2, (64, 3)).astype(np.float32)
    np.testing.assert_allclose(policy.act(o, g), NumpyActor(agent.snapshot(3)).act(o, g),
                               atol=1e-5)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"no model")
    with pytest.raises(ExportError, match="no ONNX file onnxruntime can run"):
        OnnxPolicy(str(junk))


def test_a_good_observation_gets_the_policys_action():
    decision = guard().decide(O, AG, G)
    assert not decision.hold and decision.reason == ""
    np.testing.assert_array_equal(decision.action, np.full(4, 0.5, np.float32))


@pytest.mark.parametrize("change, reason", [
    (dict(o=np.full(10, np.nan)), "observation is not finite"),
    (dict(o=np.zeros(9)), "observation has 9 values, the task 10"),
    (dict(o=np.full(10, 51.0)), "observation outside the task's bound +-50"),
    (dict(ag=np.array([0.0, np.inf, 0.0])), "achieved_goal is not finite"),
    (dict(g=np.zeros(4)), "desired_goal has 4 values, the task 3"),
    (dict(g=np.full(3, -60.0)), "desired_goal outside the task's bound +-50"),
    (dict(age=0.7), "observation 0.700 s old (more than 0.5 s)"),
    (dict(age=-0.9), "observation stamped 0.900 s in the future"),
])
def test_a_bad_observation_gets_the_hold_action_and_the_reason(change, reason):
    calls = []
    g_ = guard(lambda o, g: calls.append(1) or np.zeros((1, 4), np.float32),
               hold_action=[0.0, 0.0, 0.0, -1.0], max_age_s=0.5)
    decision = g_.decide(change.get("o", O), change.get("ag", AG), change.get("g", G),
                         change.get("age", 0.1))
    assert decision.hold and decision.reason == reason
    np.testing.assert_array_equal(decision.action, [0.0, 0.0, 0.0, -1.0])
    assert calls == []  # the policy never saw it


@pytest.mark.parametrize("output, reason", [
    (np.array([[0.1, np.nan, 0.0, 0.0]]), "the policy gave a non-finite action"),
    (np.array([[0.1, 1.5, 0.0, 0.0]]), "the policy's action is outside +-1"),
    (np.zeros((1, 3)), "the policy gave 3 values, the task needs 4"),
])
def test_a_bad_policy_output_gets_the_hold_action(output, reason):
    decision = guard(lambda o, g: output).decide(O, AG, G)
    assert decision.hold and decision.reason == reason
    assert np.isfinite(decision.action).all() and (decision.action == 0).all()


def test_a_failing_policy_and_no_policy_hold():
    def broken(o, g):
        raise RuntimeError("onnxruntime fault")

    assert guard(broken).decide(O, AG, G).reason.startswith("the policy failed: RuntimeError")
    assert guard(None).decide(O, AG, G).reason == "no policy"


def test_the_hold_action_is_checked_and_sized():
    with pytest.raises(ValueError, match="hold_action has 3 values"):
        guard(hold_action=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="within"):
        guard(hold_action=[0.0, 0.0, 0.0, 2.0])
    with pytest.raises(ValueError, match="max_age_s"):
        guard(max_age_s=math.nan)
    assert PolicyNodeConfig().hold_for(4) == [0.0] * 4
    assert PolicyNodeConfig(hold_action=[0.1, 0.2]).hold_for(4) == [0.1, 0.2]
    with pytest.raises(ValueError, match="watchdog_s"):
        PolicyNodeConfig(watchdog_s=-1)


def test_a_goal_run_takes_its_steps_then_holds_and_judges_the_last_observation():
    run = GoalRun(guard(), G, max_steps=3, stop_on_success=False)
    far = np.full(3, 0.3, np.float32)
    decisions = [run.step(O, far) for _ in range(3)]
    assert [d.hold for d in decisions] == [False] * 3 and run.steps == 3 and not run.outcome
    # The observation after the last action is the one judged, as at an episode's end.
    end = run.step(O, G)
    assert end.hold and run.outcome == "reached" and run.success and run.distance == 0.0
    assert run.step(O, G).reason == "reached"  # over: only the hold action

    missed = GoalRun(guard(), G, max_steps=1, stop_on_success=False)
    missed.step(O, far)
    assert missed.step(O, far).hold and missed.outcome == "step limit" and not missed.success
    assert missed.distance == pytest.approx(np.linalg.norm(far - G))


def test_a_goal_run_stops_on_success_and_does_not_count_held_steps():
    run = GoalRun(guard(max_age_s=0.5), G, max_steps=0, stop_on_success=True)
    assert run.max_steps == 50  # 0: the task's horizon
    assert run.step(O, np.full(3, 0.3), age_s=2.0).hold and run.steps == 0
    assert not run.step(O, np.full(3, 0.3)).hold and run.steps == 1
    assert run.step(O, G + 0.01).hold and run.outcome == "reached" and run.steps == 1
    canceled = GoalRun(guard(), G, 10, False)
    assert canceled.finish("canceled").reason == "canceled"
    assert canceled.step(O, AG).hold and canceled.outcome == "canceled"


@pytest.mark.parametrize("goal, reason", [
    (np.zeros(2), "the goal has 2 values, the task's goals 3"),
    (np.array([0.0, np.nan, 0.0]), "the goal is not finite"),
    (np.array([0.0, 99.0, 0.0]), "outside the task's bound"),
])
def test_a_bad_goal_is_refused(goal, reason):
    with pytest.raises(ValueError, match=reason):
        GoalRun(guard(), goal, 10, False)


def test_the_hand_rule_measures_the_position_distance():
    hand = TaskSpec(EpisodeSpec("HandManipulateBlock-v1", 100, 61, 7, 20, 1.0, 50.0, 50.0),
                    GoalReward("hand", 0.01, 0.1, True, True, False))
    g_ = PolicyGuard(hand, lambda o, g: np.zeros((1, 20), np.float32))
    a = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    b = np.array([0.003, 0.004, 0.0, 0.0, 1.0, 0.0, 0.0])  # 5 mm away, turned half a turn
    assert g_.distance(a, b) == pytest.approx(0.005)
    assert not g_.reached(a, b) and g_.reached(a, a)
