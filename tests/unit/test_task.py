"""The TaskSpec as data: validation, differences, its message round trip, calibration."""
import dataclasses
import math

import pytest

from cdp_core import calibrate
from cdp_core.rewards import GoalReward
from cdp_core.spec import EpisodeSpec, TaskSpec

REACH = TaskSpec(EpisodeSpec("FetchReach-v4", 50, 10, 3, 4, 1.0, 100.0, 10.0),
                 GoalReward("distance", 0.05))


def test_a_task_spec_refuses_what_cannot_describe_a_task():
    e = REACH.episode
    for bad, reason in ((dataclasses.replace(e, horizon=0), "horizon"),
                        (dataclasses.replace(e, max_abs_action=math.inf), "max_abs_action"),
                        (dataclasses.replace(e, max_abs_goal=math.nan), "max_abs_goal"),
                        (dataclasses.replace(e, goal_dim=3), None)):
        if reason is None:
            with pytest.raises(ValueError, match="7-D"):
                TaskSpec(bad, GoalReward("hand", 0.01, 0.1, use_rotation=True))
        else:
            with pytest.raises(ValueError, match=reason):
                TaskSpec(bad, REACH.success)
    unbounded = TaskSpec(dataclasses.replace(e, max_abs_observation=math.inf), REACH.success)
    assert REACH.bounded and not unbounded.bounded


def test_differences_name_each_field():
    other = TaskSpec(dataclasses.replace(REACH.episode, obs_dim=11), GoalReward("distance", 0.1))
    assert REACH.differences(REACH) == []
    assert REACH.differences(other) == ["episode.obs_dim: 10 vs 11",
                                        "success.distance_threshold: 0.05 vs 0.1"]


def test_the_message_round_trip_is_exact_and_bad_messages_are_refused():
    from cdp_bridge.task import fill_task_msg, task_from_msg
    from cdp_msgs.msg import TaskSpec as TaskSpecMsg

    hand = TaskSpec(EpisodeSpec("HandManipulatePen-v1", 100, 61, 7, 20, 1.0, 1000.0, 10.0),
                    GoalReward("hand", 0.05, 0.1, use_position=False, use_rotation=True,
                               ignore_z_rotation=True))
    for task in (REACH, hand):
        msg = fill_task_msg(TaskSpecMsg(), task, "env_node_0")
        assert msg.source == "env_node_0" and task_from_msg(msg) == task
    msg = fill_task_msg(TaskSpecMsg(), REACH, "x")
    msg.success_rule = "nearby"
    with pytest.raises(ValueError, match="unknown success rule"):
        task_from_msg(msg)
    msg = fill_task_msg(TaskSpecMsg(), REACH, "x")
    msg.max_abs_goal = math.nan
    with pytest.raises(ValueError, match="NaN"):
        task_from_msg(msg)


def test_calibration_measures_random_play_and_prints_config_lines(capsys):
    top_obs, top_goal = calibrate.measure("FetchReach-v4", episodes=1)
    assert 0.1 < top_obs < 100 and 0.1 < top_goal < 10
    text = calibrate.snippet("FetchReach-v4", 3.14159, 1.5, 10.0, 1)
    assert "task.max_abs_observation: 31.0" in text and "task.max_abs_goal: 15.0" in text
    assert calibrate.main(["CartPole-v1"]) == 2
    assert "not a goal env" in capsys.readouterr().err
