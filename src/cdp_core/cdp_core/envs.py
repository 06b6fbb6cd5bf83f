"""Creating the supported gymnasium-robotics tasks and reading their episode shapes."""
from __future__ import annotations

import re

import gymnasium as gym
import gymnasium_robotics  # noqa: F401  (registers the robotics envs)
import numpy as np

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


def make_env(env_id: str, seed: int | None = None, render_mode: str | None = None):
    """Make a task env; the TimeLimit wrapper fixes the horizon T."""
    check_env_id(env_id)
    env = gym.make(env_id, render_mode=render_mode)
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
