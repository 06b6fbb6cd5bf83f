"""Collecting episodes from N copies of a task with the current policy (the env node's work)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import TaskConfig
from .envs import SUCCESS_INFO_KEYS, make_env
from .episode import EpisodeArrays
from .policy import NumpyActor, exploration_actions


class PolicyLag:
    """How far an env node may run ahead of the learner: at most max_lag batches.

    Policy versions count the learner's training cycles. Batches and versions are both
    counted from the first policy this node takes of the learner incarnation it follows, so
    that a learner restored from a checkpoint (which starts at the checkpoint's version) and a
    restarted env node (which starts at batch 0) keep the configured lead. A new learner
    incarnation (or, for policies that carry none, a version going back) starts the count
    again. Batch b may start once version - first_version >= b - max_lag; before any policy,
    max_lag + 1 batches may (random actions).

    The random batches are made before the node has taken a policy, and the learner may have
    trained on them by then: a first policy that is the incarnation's publication `sequence`
    counts min(batches made, sequence) cycles as trained already: the incarnation's first
    publication is its start version and it publishes after every cycle, so it has trained
    at most `sequence` cycles, and at most as many of this node's batches as there are. (Test
    requests are publications too: the lead can then exceed max_lag by those random batches
    at most, once.) Counted from that policy's version instead, a node that took publication
    2 after two random batches waited for a third cycle the learner could not train without
    its third batch. max_lag < 0: no limit.
    """

    def __init__(self, max_lag: int):
        self.max_lag = max_lag
        self.version = -1
        self.incarnation: int | None = None
        self.first_version: int | None = None
        self.batches = 0

    def on_policy(self, version: int, incarnation: int = 0, sequence: int = 0) -> bool:
        """Take a new policy version, the incarnation's publication `sequence`; True if it
        reveals a restarted learner."""
        restarted = self.first_version is not None and (
            incarnation != self.incarnation or version < self.version)
        if restarted:
            self.batches = 0
        if self.first_version is None or restarted:
            self.first_version = version - min(self.batches, max(0, sequence))
        self.version, self.incarnation = version, incarnation
        return restarted

    def may_collect(self) -> bool:
        if self.max_lag < 0 or self.batches <= self.max_lag:
            return True
        trained = -1 if self.first_version is None else self.version - self.first_version
        return trained >= self.batches - self.max_lag

    def collected(self) -> None:
        self.batches += 1


@dataclass
class RolloutBatch:
    """N episodes collected together: arrays with a leading env axis."""

    observations: np.ndarray   # (N, T+1, obs)
    achieved_goals: np.ndarray  # (N, T+1, goal)
    desired_goals: np.ndarray  # (N, T, goal)
    actions: np.ndarray        # (N, T, act)
    is_success: np.ndarray     # (N, T)
    returns: np.ndarray        # (N,) undiscounted sum of rewards

    def episode(self, i: int) -> EpisodeArrays:
        return EpisodeArrays(self.observations[i], self.achieved_goals[i], self.desired_goals[i],
                             self.actions[i], self.is_success[i])

    @property
    def final_success(self) -> np.ndarray:
        return self.is_success[:, -1]


class RolloutWorker:
    """Steps n_envs environments in lockstep for whole episodes of horizon T.

    Each env gets its own seed (seed + i) at creation; resets continue each env's RNG stream.
    """

    def __init__(self, env_id: str, n_envs: int, seed: int, noise_eps: float = 0.2,
                 random_eps: float = 0.3, indexed_lookups: bool = True,
                 task_config: TaskConfig | None = None, render_mode: str | None = None,
                 initial_random_steps: int = 0):
        if n_envs < 1:
            raise ValueError("n_envs must be >= 1")
        if initial_random_steps < 0:
            raise ValueError("initial_random_steps must be >= 0")
        task_config = task_config or TaskConfig()
        kwargs = task_config.kwargs
        self.envs = []
        for i in range(n_envs):
            self.envs.append(make_env(env_id, seed=seed + i, indexed_lookups=indexed_lookups,
                                      env_kwargs=kwargs, render_mode=render_mode))
        self.task = task_config.task_of(self.envs[0], env_id)
        self.spec = self.task.episode
        self.noise_eps = noise_eps
        self.random_eps = random_eps
        self.max_action = self.spec.max_abs_action
        self.rng = np.random.default_rng(seed)
        self.initial_random_steps = initial_random_steps
        self.explored_steps = 0  # env steps of exploring episodes collected so far

    @property
    def n_envs(self) -> int:
        return len(self.envs)

    def collect(self, actor: NumpyActor | None, explore: bool = True,
                after_step=None) -> RolloutBatch:
        """One episode per env. actor None: uniform random actions (before any policy arrives,
        and for exploring episodes begun within the first initial_random_steps env steps).
        explore False: deterministic actions (test rollouts). after_step(): called after
        each step of all envs (e.g. to render a frame)."""
        N, s = self.n_envs, self.spec
        T = s.horizon
        if explore:
            if self.explored_steps < self.initial_random_steps:
                actor = None
            self.explored_steps += N * T
        o = np.empty((N, T + 1, s.obs_dim), np.float32)
        ag = np.empty((N, T + 1, s.goal_dim), np.float32)
        g = np.empty((N, T, s.goal_dim), np.float32)
        u = np.empty((N, T, s.action_dim), np.float32)
        success = np.zeros((N, T), bool)
        returns = np.zeros(N, np.float64)
        for i, env in enumerate(self.envs):
            obs, _ = env.reset()
            o[i, 0], ag[i, 0] = obs["observation"], obs["achieved_goal"]
            g[i, :] = obs["desired_goal"]
        told = False  # whether the env reports success itself (info is_success / success)
        for t in range(T):
            if actor is None:
                actions = self.rng.uniform(-self.max_action, self.max_action, (N, s.action_dim))
            else:
                actions = actor.act(o[:, t], g[:, t])
                if explore:
                    actions = exploration_actions(actions, self.rng, self.noise_eps,
                                                  self.random_eps, self.max_action)
            u[:, t] = actions
            for i, env in enumerate(self.envs):
                obs, reward, _, _, info = env.step(u[i, t])
                o[i, t + 1], ag[i, t + 1] = obs["observation"], obs["achieved_goal"]
                if t + 1 < T:  # a task may move its goal within an episode
                    g[i, t + 1] = obs["desired_goal"]
                key = next((k for k in SUCCESS_INFO_KEYS if k in info), None)
                if key is not None:
                    success[i, t], told = bool(info[key]), True
                returns[i] += reward
            if after_step is not None:
                after_step()
        if not told:  # the task's own rule, on the whole batch at once
            success[:] = self.task.success.success(ag[:, 1:], g)
        return RolloutBatch(o, ag, g, u, success, returns)

    def close(self) -> None:
        for env in self.envs:
            env.close()
