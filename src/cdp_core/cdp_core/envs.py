"""Creating goal tasks (any registered gymnasium goal env) and reading their TaskSpec.

Only env nodes (and the in-process loop of the benches) import this: it pulls in gymnasium,
gymnasium-robotics and MuJoCo. The replay node and the learner get the task as a TaskSpec.
"""
from __future__ import annotations

import difflib
import math

from . import quiet_robotics  # noqa: F401  (before gymnasium_robotics)
import gymnasium as gym
import gymnasium_robotics  # noqa: F401  (registers the robotics envs)
import mujoco
import numpy as np
from gymnasium_robotics.utils import mujoco_utils

from .rewards import GoalReward
from .spec import EpisodeSpec, TaskSpec

gym.register_envs(gymnasium_robotics)

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")
SUCCESS_INFO_KEYS = ("is_success", "success")


def check_env_id(env_id: str) -> None:
    """Raise ValueError unless env_id names a registered gymnasium env with a time limit."""
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
        raise ValueError(f"unknown env id {env_id!r}"
                         + (f" (did you mean {', '.join(close)}?)" if close else "")
                         + ": any registered gymnasium goal env can be trained")
    if gym.spec(env_id).max_episode_steps is None:
        raise ValueError(f"{env_id} has no registered time limit (max_episode_steps): the "
                         "stack trains on episodes of a fixed horizon")


def check_goal_env(env, env_id: str) -> None:
    """Raise ValueError with the reason unless env is a goal env the stack can train."""
    space = env.observation_space
    if not isinstance(space, gym.spaces.Dict) or not set(GOAL_KEYS) <= set(space.spaces):
        raise ValueError(f"{env_id} is not a goal env: its observation must be a dict with "
                         f"{', '.join(GOAL_KEYS)}, not {type(space).__name__}"
                         + (f" with {sorted(space.spaces)}" if isinstance(space, gym.spaces.Dict)
                            else ""))
    for key in GOAL_KEYS:
        part = space[key]
        if not isinstance(part, gym.spaces.Box) or len(part.shape) != 1:
            raise ValueError(f"{env_id}: observation[{key!r}] must be a 1-D Box, not {part}")
    if space["achieved_goal"].shape != space["desired_goal"].shape:
        raise ValueError(f"{env_id}: achieved and desired goals differ in shape")
    actions = env.action_space
    if not isinstance(actions, gym.spaces.Box) or len(actions.shape) != 1:
        raise ValueError(f"{env_id}: the action space must be a 1-D Box, not {actions}")
    bound = float(actions.high.flat[0])
    if not (np.all(actions.high == bound) and np.all(actions.low == -bound)
            and math.isfinite(bound) and bound > 0):
        raise ValueError(f"{env_id}: the action space must be [-a, a] in every dimension "
                         f"(DDPG's tanh actor), not [{actions.low}, {actions.high}]")


def make_env(env_id: str, seed: int | None = None, render_mode: str | None = None,
             indexed_lookups: bool = True, env_kwargs: dict | None = None):
    """Make a goal env; the TimeLimit wrapper fixes the horizon T. env_kwargs go to gym.make.
    indexed_lookups: resolve a robotics task's joint and site names once (IndexedMujocoUtils;
    the same values). ValueError with the reason for an env that cannot be made or trained."""
    check_env_id(env_id)
    try:
        env = gym.make(env_id, render_mode=render_mode, **(env_kwargs or {}))
    except Exception as err:  # a missing dependency or a bad keyword: say which, stop there
        raise ValueError(f"cannot make {env_id}"
                         + (f" with env_kwargs {env_kwargs}" if env_kwargs else "")
                         + f": {type(err).__name__}: {err}") from None
    try:
        check_goal_env(env, env_id)
    except ValueError:
        env.close()
        raise
    base = env.unwrapped
    if indexed_lookups and getattr(base, "_utils", None) is mujoco_utils:
        base._utils = IndexedMujocoUtils(base.model)
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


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


def horizon_of(env_id: str) -> int:
    """Episode length T of a task, from its registration (no env is built)."""
    check_env_id(env_id)
    return int(gym.spec(env_id).max_episode_steps)


# Plausible magnitudes of observations and goals of the paper's tasks. Their observation
# spaces are unbounded, so these are stated: measured under uniformly random actions
# (2026-12-13, 6 episodes a task), |observation| reached 1.5-3.1 on Fetch (object angles up
# to pi) and 12.9-13.4 on Hand (joint velocities), |goal| 1.5-1.8 (Fetch positions in metres)
# and 1.0 (Hand position + quaternion). The bounds leave a margin of 30x or more for what a
# trained policy does, and refuse what no simulator step produces (1e30). Other tasks take
# theirs from the config (`python -m cdp_core.calibrate ENV_ID` measures them).
KNOWN_BOUNDS = {"Fetch": (100.0, 10.0), "HandManipulate": (1000.0, 10.0)}
# Tasks whose goal-distance threshold is not an attribute of the env: gymnasium-robotics'
# mazes hard-code success as ||ag - g|| <= 0.45 (envs/maze/maze.py, ant_maze_v5.py).
KNOWN_DISTANCE_THRESHOLDS = {"PointMaze": 0.45, "AntMaze": 0.45}


def _family_value(table: dict, env_id: str):
    return next((v for prefix, v in table.items() if env_id.startswith(prefix)), None)


def success_rule_of(env, env_id: str, success_rule: str = "",
                    distance_threshold: float = 0.0) -> GoalReward:
    """The task's success rule: what the config states (success_rule "distance" with its
    distance_threshold), else what the env exposes (a Shadow-Hand manipulation task's
    thresholds, any env's distance_threshold), else a known task's. ValueError if none."""
    base = env.unwrapped
    if success_rule == "hand" or (not success_rule and hasattr(base, "rotation_threshold")):
        if not hasattr(base, "rotation_threshold"):
            raise ValueError(f"{env_id}: the hand rule reads the env's thresholds, which it "
                             "lacks; use success_rule: distance with a distance_threshold")
        return GoalReward(
            kind="hand",
            distance_threshold=float(distance_threshold or base.distance_threshold),
            rotation_threshold=float(base.rotation_threshold),
            use_position=base.target_position != "ignore",
            use_rotation=base.target_rotation != "ignore",
            ignore_z_rotation=bool(base.ignore_z_target_rotation))
    if success_rule not in ("", "distance"):
        raise ValueError(f"unknown success_rule {success_rule!r}: distance or hand")
    threshold = (distance_threshold or getattr(base, "distance_threshold", 0.0)
                 or _family_value(KNOWN_DISTANCE_THRESHOLDS, env_id) or 0.0)
    if not threshold:
        raise ValueError(
            f"cannot tell success on {env_id}: it exposes no distance_threshold; set the "
            "env node's success_rule: distance and distance_threshold (the goal distance at "
            "which the task counts as solved), which HER's relabelled rewards follow")
    return GoalReward(kind="distance", distance_threshold=float(threshold))


def task_of(env, env_id: str, success_rule: str = "", distance_threshold: float = 0.0,
            max_abs_observation: float = 0.0, max_abs_goal: float = 0.0) -> TaskSpec:
    """The TaskSpec of an env made by make_env. Bounds: the arguments where > 0, else the
    known ones of the paper's tasks, else none (inf: only finiteness is checked)."""
    space = env.observation_space
    known = _family_value(KNOWN_BOUNDS, env_id) or (math.inf, math.inf)
    episode = EpisodeSpec(
        env_id=env_id,
        horizon=int(env.spec.max_episode_steps),
        obs_dim=int(space["observation"].shape[0]),
        goal_dim=int(space["desired_goal"].shape[0]),
        action_dim=int(env.action_space.shape[0]),
        max_abs_action=float(env.action_space.high.flat[0]),
        max_abs_observation=float(max_abs_observation or known[0]),
        max_abs_goal=float(max_abs_goal or known[1]),
    )
    return TaskSpec(episode, success_rule_of(env, env_id, success_rule, distance_threshold))


def spec_of(env, env_id: str) -> EpisodeSpec:
    """The episode part of a task made by make_env with no overrides (tests, tools)."""
    return task_of(env, env_id).episode
