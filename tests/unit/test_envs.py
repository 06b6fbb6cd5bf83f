"""make_env's indexed observation look-ups give exactly the unmodified tasks' episodes."""
import gymnasium as gym
import numpy as np
import pytest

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
