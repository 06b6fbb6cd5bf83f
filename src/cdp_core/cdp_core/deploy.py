"""Acting safely with a trained policy on a robot: the policy node's logic, without ROS or torch
(numpy, and onnxruntime for an exported file).

- OnnxPolicy: an exported file (cdp_core.export) run by onnxruntime, with the task it carries.
- PolicyGuard: every observation checked before the policy sees it (size, finite, within the
  task's bounds, not late) and every action after (finite, within the bound); anything wrong
  gives the hold action and the reason, never a NaN or an out-of-bound command.
- GoalRun: one per-goal control run (the ReachGoal action): steps, distance, success and how
  it ended.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .spec import TaskSpec

ActFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(observations (n, obs_dim), desired goals (n, goal_dim)) -> actions (n, action_dim)."""


class OnnxPolicy:
    """An exported policy file, run by onnxruntime on the CPU: act(o, g) as NumpyActor's."""

    def __init__(self, path: str, threads: int = 1) -> None:
        import onnxruntime

        from .export import ExportError, INPUTS, OUTPUT, task_from_metadata

        options = onnxruntime.SessionOptions()
        # One thread: a control step's pass is microseconds, and a robot's computer has
        # other work; a pool of spinning threads only adds jitter.
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        try:
            self.session = onnxruntime.InferenceSession(path, options,
                                                        providers=["CPUExecutionProvider"])
        except Exception as err:  # noqa: BLE001 - onnxruntime raises its own exception types
            raise ExportError(f"{path} is no ONNX file onnxruntime can run: {err}") from err
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        self.task = task_from_metadata(meta)
        self.version = int(meta.get("policy.version", -1))
        self.metadata = meta
        names = sorted(i.name for i in self.session.get_inputs())
        if names != sorted(INPUTS) or [o.name for o in self.session.get_outputs()] != [OUTPUT]:
            raise ExportError(f"{path} has inputs {names} and outputs "
                              f"{[o.name for o in self.session.get_outputs()]}, not "
                              f"{list(INPUTS)} -> {OUTPUT}")
        self._output = [OUTPUT]

    def act(self, o: np.ndarray, g: np.ndarray) -> np.ndarray:
        return self.session.run(self._output, {"observation": np.asarray(o, np.float32),
                                               "desired_goal": np.asarray(g, np.float32)})[0]


@dataclass(frozen=True)
class Decision:
    """What to command for one observation."""

    action: np.ndarray
    """float32 (action_dim,): the policy's action, or the hold action."""
    hold: bool
    reason: str = ""
    """Why the policy did not act ("" when it did)."""
    kind: str = ""
    """The reason's kind without its measured numbers ("late", "observation size", ...): what
    logs are throttled and counts kept by. The reason itself when it holds no number."""


class PolicyGuard:
    """The checks around a policy. max_age_s: an observation older than this on arrival (or
    stamped further ahead, a clock that is off) is late; 0 checks no age."""

    def __init__(self, task: TaskSpec, act: ActFn | None, hold_action=None,
                 max_age_s: float = 0.0) -> None:
        e = task.episode
        self.task = task
        self.act = act
        hold = np.zeros(e.action_dim, np.float32) if hold_action is None or len(
            hold_action) == 0 else np.asarray(hold_action, np.float32)
        if hold.shape != (e.action_dim,):
            raise ValueError(f"hold_action has {hold.size} values; the task's actions have "
                             f"{e.action_dim}")
        if not (np.isfinite(hold).all() and np.abs(hold).max(initial=0) <= e.max_abs_action):
            raise ValueError(f"hold_action must be finite and within +-{e.max_abs_action}")
        if not max_age_s >= 0:
            raise ValueError(f"max_age_s must be >= 0, not {max_age_s}")
        self.hold_action = hold
        self.max_age_s = float(max_age_s)

    def hold(self, reason: str, kind: str = "") -> Decision:
        return Decision(self.hold_action.copy(), True, reason, kind or reason)

    def check_observation(self, observation, achieved_goal, desired_goal,
                          age_s: float = 0.0) -> str:
        """Why this observation cannot be acted on ("" when it can)."""
        return self.problem(observation, achieved_goal, desired_goal, age_s)[1]

    def problem(self, observation, achieved_goal, desired_goal,
                age_s: float = 0.0) -> tuple[str, str]:
        """(kind, reason) this observation cannot be acted on; ("", "") when it can."""
        e = self.task.episode
        if self.act is None:
            return "no policy", "no policy"
        if self.max_age_s and not -self.max_age_s <= age_s <= self.max_age_s:
            return (("late", f"observation {age_s:.3f} s old (more than {self.max_age_s:g} s)")
                    if age_s > 0 else
                    ("future", f"observation stamped {-age_s:.3f} s in the future"))
        for name, values, size, bound in (
                ("observation", observation, e.obs_dim, e.max_abs_observation),
                ("achieved_goal", achieved_goal, e.goal_dim, e.max_abs_goal),
                ("desired_goal", desired_goal, e.goal_dim, e.max_abs_goal)):
            if len(values) != size:
                return f"{name} size", f"{name} has {len(values)} values, the task {size}"
            if not np.isfinite(values).all():
                return f"{name} not finite", f"{name} is not finite"
            if math.isfinite(bound) and np.abs(values).max(initial=0) > bound:
                return f"{name} bound", f"{name} outside the task's bound +-{bound:g}"
        return "", ""

    def decide(self, observation, achieved_goal, desired_goal, age_s: float = 0.0) -> Decision:
        o = np.asarray(observation, np.float32).reshape(-1)
        ag = np.asarray(achieved_goal, np.float32).reshape(-1)
        g = np.asarray(desired_goal, np.float32).reshape(-1)
        kind, reason = self.problem(o, ag, g, age_s)
        if reason:
            return self.hold(reason, kind)
        try:
            action = np.asarray(self.act(o[None], g[None]), np.float32).reshape(-1)
        except Exception as err:  # noqa: BLE001 - a policy's failure is a hold, not a crash
            return self.hold(f"the policy failed: {err!r}", "policy failed")
        e = self.task.episode
        if action.shape != (e.action_dim,):
            return self.hold(f"the policy gave {action.size} values, the task needs "
                             f"{e.action_dim}", "policy action size")
        if not np.isfinite(action).all():
            return self.hold("the policy gave a non-finite action")
        if np.abs(action).max(initial=0) > e.max_abs_action:
            return self.hold(f"the policy's action is outside +-{e.max_abs_action:g}")
        return Decision(action, False)

    def distance(self, achieved_goal, desired_goal) -> float:
        """|achieved - desired| (the position part for the Hand rule)."""
        ag = np.asarray(achieved_goal, np.float64)
        g = np.asarray(desired_goal, np.float64)
        if self.task.success.kind == "hand":
            ag, g = ag[..., :3], g[..., :3]
        return float(np.linalg.norm(ag - g))

    def reached(self, achieved_goal, desired_goal) -> bool:
        return bool(self.task.success.success(np.asarray(achieved_goal)[None],
                                              np.asarray(desired_goal)[None])[0])


class GoalRun:
    """One ReachGoal run: the goal, its step budget, and how it ended. Every observation
    answered counts toward max_steps, held or not, so a robot whose observations are all
    refused ends the goal as "observations refused: <reason>" instead of holding forever;
    `steps` counts the commands the policy itself gave."""

    def __init__(self, guard: PolicyGuard, goal, max_steps: int, stop_on_success: bool):
        e = guard.task.episode
        goal = np.asarray(goal, np.float32).reshape(-1)
        if goal.shape != (e.goal_dim,):
            raise ValueError(f"the goal has {goal.size} values, the task's goals {e.goal_dim}")
        if not np.isfinite(goal).all():
            raise ValueError("the goal is not finite")
        if math.isfinite(e.max_abs_goal) and np.abs(goal).max(initial=0) > e.max_abs_goal:
            raise ValueError(f"the goal is outside the task's bound +-{e.max_abs_goal:g}")
        if max_steps < 0:
            raise ValueError(f"max_steps must be >= 0, not {max_steps}")
        self.guard = guard
        self.goal = goal
        self.max_steps = int(max_steps) or e.horizon
        self.stop_on_success = bool(stop_on_success)
        self.steps = 0
        self.commands = 0  # steps acted on plus steps held: what max_steps bounds
        self.last_hold = ""
        self.started = 0.0  # monotonic time the node started acting on it
        self.distance = math.nan
        self.success = False
        self.outcome = ""

    def step(self, observation, achieved_goal, age_s: float = 0.0) -> Decision:
        """The command for this observation, with the run's goal; counts the step when the
        policy acted. Sets outcome when the run is over (the hold action is then returned)."""
        if self.outcome:
            return self.guard.hold(self.outcome)
        ag = np.asarray(achieved_goal, np.float32).reshape(-1)
        if len(ag) == len(self.goal) and np.isfinite(ag).all():
            self.distance = self.guard.distance(ag, self.goal)
            self.success = self.guard.reached(ag, self.goal)
        if self.success and self.stop_on_success:
            return self.finish("reached")
        if self.commands >= self.max_steps:
            return self.finish("reached" if self.success else "step limit" if self.steps
                               else f"observations refused: {self.last_hold}")
        decision = self.guard.decide(observation, ag, self.goal, age_s)
        self.commands += 1
        if decision.hold:
            self.last_hold = decision.reason
        else:
            self.steps += 1
        return decision

    def finish(self, outcome: str) -> Decision:
        self.outcome = self.outcome or outcome
        return self.guard.hold(self.outcome)
