"""Batched HER rewards against the environment's own per-goal reward, for every supported task."""
import re

import gymnasium as gym
import numpy as np
import pytest

from cdp_core import envs
from cdp_core.rewards import GoalReward

PAPER_FAMILIES = re.compile(r"^(Fetch(Reach|Push|Slide|PickAndPlace)-v4"
                            r"|HandManipulate(Block|Egg|Pen)\w*-v1|HandReach-v3)$")
SUPPORTED = sorted(i for i in gym.registry if PAPER_FAMILIES.match(i)
                   and "Dense" not in i and "Touch" not in i)


def test_every_supported_family_is_listed():
    assert {"FetchReach-v4", "FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4",
            "HandManipulateBlock-v1", "HandManipulateEgg-v1", "HandManipulatePen-v1",
            "HandManipulatePenRotate-v1"} <= set(SUPPORTED)


@pytest.mark.parametrize("env_id", SUPPORTED)
def test_batched_reward_matches_per_goal(env_id):
    env = envs.make_env(env_id, seed=1)
    reward = envs.success_rule_of(env, env_id)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=1)
    n = 256
    ag = np.repeat(obs["achieved_goal"][None], n, axis=0).astype(np.float64)
    g = ag.copy()
    # Perturb around the achieved goal so that both outcomes occur.
    # Per-row scales spanning the success thresholds (Fetch 0.05 m; Hand 0.01 m and 0.1 rad).
    scale = 0.03
    if ag.shape[1] == 7:
        scale = np.where(np.arange(7) < 3, 0.006, 0.04)
    elif ag.shape[1] == 15:  # HandReach: five fingertips, 0.01 m
        scale = 0.002
    row_scale = rng.uniform(0.0, 2.0, size=(n, 1))
    ag += rng.normal(size=ag.shape) * scale * row_scale
    g += rng.normal(size=g.shape) * scale * row_scale
    if ag.shape[1] == 7:  # keep quaternions unit length, as the simulator's are
        ag[:, 3:] /= np.linalg.norm(ag[:, 3:], axis=1, keepdims=True)
        g[:, 3:] /= np.linalg.norm(g[:, 3:], axis=1, keepdims=True)
    batched = reward(ag, g)
    per_goal = np.array([env.unwrapped.compute_reward(ag[i], g[i], None) for i in range(n)])
    assert batched.shape == (n,) and batched.dtype == np.float32
    np.testing.assert_array_equal(batched, per_goal.astype(np.float32))
    assert 0 < (batched == 0).sum() < n, "test data should contain successes and failures"
    # Any batch shape: (episodes, steps, goal_dim).
    np.testing.assert_array_equal(reward(ag.reshape(16, 16, -1), g.reshape(16, 16, -1)),
                                  batched.reshape(16, 16))
    env.close()


def test_pen_library_batch_reward_is_the_known_wrong_one():
    """Documents why GoalReward exists: the library's batched Pen reward differs per goal."""
    env = envs.make_env("HandManipulatePen-v1", seed=0)
    rng = np.random.default_rng(3)
    obs, _ = env.reset(seed=0)
    # Positions within the threshold, so that the rotation test decides.
    scale = np.where(np.arange(7) < 3, 0.002, 0.05)
    ag = np.repeat(obs["achieved_goal"][None], 256, axis=0) + rng.normal(size=(256, 7)) * scale
    g = np.repeat(obs["achieved_goal"][None], 256, axis=0) + rng.normal(size=(256, 7)) * scale
    library = env.unwrapped.compute_reward(ag, g, None)
    ours = envs.success_rule_of(env, "HandManipulatePen-v1")(ag, g)
    per_goal = np.array([env.unwrapped.compute_reward(ag[i], g[i], None) for i in range(256)])
    np.testing.assert_array_equal(ours, per_goal)
    assert (library != per_goal).any()


def test_shape_mismatch_is_rejected():
    reward = GoalReward(kind="distance", distance_threshold=0.05)
    with pytest.raises(ValueError):
        reward(np.zeros((3, 3)), np.zeros((4, 3)))


def test_rotation_helpers_match_gymnasium_robotics():
    """The numpy-only hand rule's Euler conversions are the library's, gimbal lock included."""
    from gymnasium_robotics.utils import rotations

    from cdp_core import rewards

    rng = np.random.default_rng(0)
    q = rng.normal(size=(20000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(rewards._euler_xyz(q), rotations.quat2euler(q), atol=1e-12)
    e = rng.uniform(-3.2, 3.2, (20000, 3))
    e[:10, 1] = np.pi / 2  # gimbal lock
    np.testing.assert_allclose(rewards._quat_of_euler_xyz(e), rotations.euler2quat(e),
                               atol=1e-12)
    locked = rotations.euler2quat(e[:10])
    np.testing.assert_allclose(rewards._euler_xyz(locked), rotations.quat2euler(locked),
                               atol=1e-9)


def test_maze_success_rule_is_the_envs_own():
    env = envs.make_env("PointMaze_UMaze-v3", seed=0)
    rule = envs.success_rule_of(env, "PointMaze_UMaze-v3")
    assert rule == GoalReward(kind="distance", distance_threshold=0.45)
    base = env.unwrapped
    rng = np.random.default_rng(1)
    ag = rng.uniform(-1, 1, (500, 2))
    g = ag + rng.normal(size=(500, 2)) * 0.4
    ours = rule.success(ag, g)
    theirs = np.array([base.compute_reward(a, b, {}) > 0 for a, b in zip(ag, g)])
    np.testing.assert_array_equal(ours, theirs)
    assert 0 < ours.sum() < 500
    env.close()


def test_rules_that_cannot_judge_are_refused():
    with pytest.raises(ValueError, match="unknown success rule"):
        GoalReward(kind="fetch", distance_threshold=0.05)
    with pytest.raises(ValueError, match="distance_threshold"):
        GoalReward(kind="distance", distance_threshold=0.0)
    with pytest.raises(ValueError, match="7-D"):
        GoalReward(kind="hand", distance_threshold=0.01, rotation_threshold=0.1,
                   use_rotation=True).check_goal_dim(3)
