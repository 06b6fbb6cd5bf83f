"""Creating the supported gymnasium-robotics tasks and reading their episode shapes."""
from __future__ import annotations

import re

from . import quiet_robotics  # noqa: F401  (before gymnasium_robotics)
import gymnasium as gym
import gymnasium_robotics  # noqa: F401  (registers the robotics envs)
import mujoco
import numpy as np
from gymnasium_robotics.utils import mujoco_utils

from .spec import EpisodeSpec

gym.register_envs(gymnasium_robotics)

# Fetch*-v4 and HandManipulate*-v1 run on the `mujoco` bindings; older ids need mujoco-py.
SUPPORTED_ID = re.compile(r"^(Fetch(Reach|Push|Slide|PickAndPlace)-v4"
                          r"|HandManipulate(Block|Egg|Pen)\w*-v1)$")


def check_env_id(env_id: str) -> None:
    """Raise ValueError unless env_id is a supported sparse-reward Fetch or Hand task."""
    if not SUPPORTED_ID.match(env_id) or env_id not in gym.registry:
        raise ValueError(
            f"unsupported env id {env_id!r}: use a Fetch*-v4 (Reach, Push, Slide, PickAndPlace) "
            "or HandManipulate{Block,Egg,Pen}*-v1 id (touch-sensor and dense variants excluded)")
    if "Dense" in env_id or "Touch" in env_id:
        raise ValueError(f"unsupported env id {env_id!r}: sparse, sensor-free tasks only")


class IndexedMujocoUtils:
    """gymnasium-robotics' mujoco_utils for one env, with its name look-ups done once.

    Every step, the tasks' observation code looks up each robot joint (15 on Fetch, 24 on
    the Hand) and several sites by name and copies them out one at a time: about 0.6 ms of
    a 2.1 ms FetchPush step on this machine, more than a quarter of an env node's CPU. Here
    the joints' qpos/qvel addresses and the sites' ids are resolved at the first call and
    reused. The values are the same arrays (tests/unit/test_envs.py compares whole
    episodes with the unmodified env). Anything else goes to mujoco_utils unchanged.
    """

    def __init__(self, model):
        self._model = model
        self._robot: tuple[object, np.ndarray, np.ndarray] | None = None
        self._joints: dict[str, tuple[int, int, int, int]] = {}
        self._sites: dict[str, int] = {}

    def __getattr__(self, name):
        return getattr(mujoco_utils, name)

    def _robot_indices(self, joint_names):
        if self._robot is None or self._robot[0] is not joint_names:
            names = [n for n in joint_names if n.startswith("robot")]
            ids = [mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
            types = self._model.jnt_type[ids] if ids else np.zeros(0, int)
            one_dof = np.isin(types, (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE))
            # Only 1-dof joints gather into the same (n,) arrays as the original's squeeze.
            if len(ids) < 2 or not one_dof.all():
                return None
            self._robot = (joint_names, self._model.jnt_qposadr[ids].copy(),
                           self._model.jnt_dofadr[ids].copy())
        return self._robot

    def robot_get_obs(self, model, data, joint_names):
        indices = self._robot_indices(joint_names) if model is self._model else None
        if indices is None:
            return mujoco_utils.robot_get_obs(model, data, joint_names)
        return data.qpos[indices[1]], data.qvel[indices[2]]

    def _joint(self, model, name):
        if name not in self._joints:
            joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            assert joint_id != -1, f"Joint with name '{name}' is not part of the model!"
            kind = model.jnt_type[joint_id]
            # The slice lengths mujoco_utils uses (a ball joint's qvel there is 4 long).
            qpos_dim, qvel_dim = ((7, 6) if kind == mujoco.mjtJoint.mjJNT_FREE else
                                  (4, 4) if kind == mujoco.mjtJoint.mjJNT_BALL else (1, 1))
            self._joints[name] = (int(model.jnt_qposadr[joint_id]), qpos_dim,
                                  int(model.jnt_dofadr[joint_id]), qvel_dim)
        return self._joints[name]

    def get_joint_qpos(self, model, data, name):
        if model is not self._model:
            return mujoco_utils.get_joint_qpos(model, data, name)
        start, n, _, _ = self._joint(model, name)
        return data.qpos[start:start + n].copy()

    def set_joint_qpos(self, model, data, name, value):
        if model is not self._model or self._joint(model, name)[1] != 1:
            return mujoco_utils.set_joint_qpos(model, data, name, value)  # checks the shape
        start = self._joint(model, name)[0]
        data.qpos[start:start + 1] = value

    def get_joint_qvel(self, model, data, name):
        if model is not self._model:
            return mujoco_utils.get_joint_qvel(model, data, name)
        _, _, start, n = self._joint(model, name)
        return data.qvel[start:start + n].copy()

    def _site(self, model, name):
        if name not in self._sites:
            site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
            assert site_id != -1, f"Site with name '{name}' is not part of the model!"
            self._sites[name] = site_id
        return self._sites[name]

    def get_site_xpos(self, model, data, name):
        if model is not self._model:
            return mujoco_utils.get_site_xpos(model, data, name)
        return data.site_xpos[self._site(model, name)]

    def get_site_xmat(self, model, data, name):
        if model is not self._model:
            return mujoco_utils.get_site_xmat(model, data, name)
        return data.site_xmat[self._site(model, name)].reshape(3, 3)


def make_env(env_id: str, seed: int | None = None, render_mode: str | None = None,
             indexed_lookups: bool = True):
    """Make a task env; the TimeLimit wrapper fixes the horizon T. indexed_lookups: resolve
    the observation code's joint and site names once (IndexedMujocoUtils; the same values)."""
    check_env_id(env_id)
    env = gym.make(env_id, render_mode=render_mode)
    base = env.unwrapped
    if indexed_lookups and getattr(base, "_utils", None) is mujoco_utils:
        base._utils = IndexedMujocoUtils(base.model)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def horizon_of(env_id: str) -> int:
    """Episode length T of a supported task, from its registration (no env is built)."""
    check_env_id(env_id)
    return int(gym.spec(env_id).max_episode_steps)


# Plausible magnitudes of observations and goals. The tasks' observation spaces are
# unbounded, so these are stated: measured under uniformly random actions (2026-12-13, 6
# episodes a task), |observation| reached 1.5-3.1 on Fetch (object angles up to pi) and
# 12.9-13.4 on Hand (joint velocities), |goal| 1.5-1.8 (Fetch positions in metres) and 1.0
# (Hand position + quaternion). The bounds leave a margin of 30x or more for what a trained
# policy does, and refuse what no simulator step produces (1e30).
MAX_ABS_OBSERVATION = {"Fetch": 100.0, "HandManipulate": 1000.0}
MAX_ABS_GOAL = {"Fetch": 10.0, "HandManipulate": 10.0}


def spec_of(env, env_id: str) -> EpisodeSpec:
    """Episode shapes and value bounds of an env made by make_env."""
    space = env.observation_space
    family = "Fetch" if env_id.startswith("Fetch") else "HandManipulate"
    return EpisodeSpec(
        env_id=env_id,
        horizon=int(env.spec.max_episode_steps),
        obs_dim=int(space["observation"].shape[0]),
        goal_dim=int(space["desired_goal"].shape[0]),
        action_dim=int(env.action_space.shape[0]),
        max_abs_action=float(np.abs(np.concatenate([env.action_space.low,
                                                    env.action_space.high])).max()),
        max_abs_observation=MAX_ABS_OBSERVATION[family],
        max_abs_goal=MAX_ABS_GOAL[family],
    )
