"""make_env's indexed observation look-ups give exactly the unmodified tasks' episodes."""
import gymnasium as gym
import numpy as np
import pytest

from cdp_core import envs
from cdp_core.envs import IndexedMujocoUtils, make_env


@pytest.mark.parametrize("env_id", ["FetchPush-v4", "FetchPickAndPlace-v4",
                                    "HandManipulateBlockRotateXYZ-v1"])
def test_episodes_match_the_unmodified_env(env_id):
    fast = make_env(env_id)
    plain = gym.make(env_id)
    assert isinstance(fast.unwrapped._utils, IndexedMujocoUtils)
    assert not isinstance(plain.unwrapped._utils, IndexedMujocoUtils)
    rng = np.random.default_rng(0)
    for episode in range(2):
        seed = 7 + episode
        a, _ = fast.reset(seed=seed)
        b, _ = plain.reset(seed=seed)
        for t in range(30):
            for key in b:
                assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key
            u = rng.uniform(-1, 1, plain.action_space.shape).astype(np.float32)
            a, reward_a, _, _, info_a = fast.step(u)
            b, reward_b, _, _, info_b = plain.step(u)
            assert reward_a == reward_b and info_a == info_b
    fast.close()
    plain.close()


def test_joints_and_sites_match_mujoco_utils():
    from gymnasium_robotics.utils import mujoco_utils
    env = make_env("HandManipulateEggRotate-v1", seed=1)
    base = env.unwrapped
    utils = base._utils
    env.step(env.action_space.sample())
    for joint in ("object:joint", "target:joint", "robot0:WRJ1"):
        for getter in ("get_joint_qpos", "get_joint_qvel"):
            assert np.array_equal(getattr(utils, getter)(base.model, base.data, joint),
                                  getattr(mujoco_utils, getter)(base.model, base.data, joint))
    site = mujoco_utils.MujocoModelNames(base.model).site_names[0]
    for getter in ("get_site_xpos", "get_site_xmat"):
        assert np.array_equal(getattr(utils, getter)(base.model, base.data, site),
                              getattr(mujoco_utils, getter)(base.model, base.data, site))
    with pytest.raises(AssertionError, match="not part of the model"):
        utils.get_joint_qpos(base.model, base.data, "no such joint")
    env.close()


def test_any_goal_env_by_id_and_refusals_with_reasons():
    from cdp_core.config import TaskConfig

    with pytest.raises(ValueError, match="not a goal env"):
        envs.make_env("CartPole-v1")
    with pytest.raises(ValueError, match="did you mean FetchPush-v4"):
        envs.make_env("FetchPush-v9")
    with pytest.raises(ValueError, match="cannot make PointMaze_UMaze-v3 with env_kwargs"):
        envs.make_env("PointMaze_UMaze-v3", env_kwargs={"no_such_argument": 1})
    env = envs.make_env("PointMaze_UMaze-v3", env_kwargs={"continuing_task": True}, seed=0)
    task = envs.task_of(env, "PointMaze_UMaze-v3")
    assert (task.episode.horizon, task.episode.obs_dim, task.episode.goal_dim,
            task.episode.action_dim) == (300, 4, 2, 2)
    assert task.success.kind == "distance" and task.success.distance_threshold == 0.45
    assert not task.bounded  # no stated bounds for a maze unless the config gives them
    bounded = TaskConfig(max_abs_observation=20.0, max_abs_goal=5.0).task_of(env, "PointMaze_UMaze-v3")
    assert bounded.bounded and bounded.episode.max_abs_goal == 5.0
    with pytest.raises(ValueError, match="hand rule"):
        TaskConfig(success_rule="hand").task_of(env, "PointMaze_UMaze-v3")
    env.close()
    with pytest.raises(ValueError, match="JSON"):
        TaskConfig(env_kwargs="{continuing_task: true}")
