"""The task as a message: env nodes announce their TaskSpec; the replay node and the learner
take theirs from the announcement (cdp_msgs/TaskSpec) instead of building the simulator.

TaskListener is the receiving side: it waits for the first valid spec under the run's task id
from an expected sender, then refuses (logged once per publisher) any spec that differs from
it, and with it that publisher's episodes.
"""
from __future__ import annotations

import math
import time

from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cdp_core.rewards import GoalReward
from cdp_core.spec import EpisodeSpec, TaskSpec
from cdp_msgs.msg import TaskSpec as TaskSpecMsg

from cdp_bridge.names import TASK_TOPIC  # noqa: F401  (its users import it from here)

# Latched: a replay node or learner started (or restarted) later still gets every env node's.
TASK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def fill_task_msg(msg, task: TaskSpec, source: str):
    e, s = task.episode, task.success
    msg.source, msg.task_id = source, e.env_id
    msg.horizon, msg.obs_dim, msg.goal_dim, msg.action_dim = (
        e.horizon, e.obs_dim, e.goal_dim, e.action_dim)
    msg.max_abs_action = float(e.max_abs_action)
    msg.max_abs_observation, msg.max_abs_goal = float(e.max_abs_observation), float(e.max_abs_goal)
    msg.success_rule = s.kind
    msg.distance_threshold, msg.rotation_threshold = (float(s.distance_threshold),
                                                      float(s.rotation_threshold))
    msg.use_position, msg.use_rotation = bool(s.use_position), bool(s.use_rotation)
    msg.ignore_z_rotation = bool(s.ignore_z_rotation)
    return msg


def task_from_msg(msg) -> TaskSpec:
    """The TaskSpec a message announces, or ValueError with the reason it is not one."""
    if not msg.task_id:
        raise ValueError("empty task_id")
    for name in ("max_abs_action", "max_abs_observation", "max_abs_goal",
                 "distance_threshold", "rotation_threshold"):
        if math.isnan(getattr(msg, name)):
            raise ValueError(f"{name} is NaN")
    return TaskSpec(
        EpisodeSpec(env_id=msg.task_id, horizon=msg.horizon, obs_dim=msg.obs_dim,
                    goal_dim=msg.goal_dim, action_dim=msg.action_dim,
                    max_abs_action=msg.max_abs_action,
                    max_abs_observation=msg.max_abs_observation, max_abs_goal=msg.max_abs_goal),
        GoalReward(kind=msg.success_rule, distance_threshold=msg.distance_threshold,
                   rotation_threshold=msg.rotation_threshold, use_position=msg.use_position,
                   use_rotation=msg.use_rotation, ignore_z_rotation=msg.ignore_z_rotation))


class TaskListener:
    """Takes a node's task from the announcements on `task_spec`.

    task_id: the run's task (only a spec under this id is served); senders: the names whose
    announcements count (empty: any); auth: the node's MessageAuth (a spec that is not this
    run's is refused like any other message); refusals: the node's Refusals.
    """

    def __init__(self, node, task_id: str, senders, auth, refusals, callback_group=None):
        self.node, self.task_id, self.senders = node, task_id, set(senders or ())
        self.auth, self.refusals = auth, refusals
        self.task: TaskSpec | None = None
        self.announced: dict[str, TaskSpec] = {}  # source -> the spec it announced
        self.refused_sources: dict[str, str] = {}  # source -> why its spec was refused
        self.episodes_refused = 0
        node.create_subscription(TaskSpecMsg, TASK_TOPIC, self.on_task, TASK_QOS,
                                 callback_group=callback_group)

    def on_task(self, msg) -> None:
        log = self.node.get_logger()
        problem = self.auth.problem(msg)
        if problem:
            self.refusals.refuse(f"TaskSpec {msg.task_id!r}", msg.source, problem, msg.run_id)
            return
        if self.senders and msg.source not in self.senders:
            self.refusals.refuse(f"TaskSpec {msg.task_id!r}", msg.source,
                                 "not one of the run's episode senders", msg.run_id)
            return
        try:
            task = task_from_msg(msg)
        except ValueError as err:
            self._refuse_source(msg.source, f"not a valid TaskSpec: {err}")
            return
        if task.task_id != self.task_id:
            self._refuse_source(msg.source, f"task {task.task_id!r}, but this run trains "
                                            f"{self.task_id!r}")
            return
        if self.task is None:
            self.task = task
            log.info(f"serving {task.task_id} as announced by {msg.source}: T={task.episode.horizon}, "
                     f"obs {task.episode.obs_dim}, goal {task.episode.goal_dim}, action "
                     f"{task.episode.action_dim}, success rule {task.success.kind} "
                     f"(distance {task.success.distance_threshold:g})")
            if not task.bounded:
                log.warn(f"{task.task_id} announces no plausible-value bounds: episodes are "
                         "checked only for finite values (cdp_core.calibrate measures bounds)")
        elif differences := self.task.differences(task):
            self._refuse_source(msg.source, "a TaskSpec that differs from the one served: "
                                            + "; ".join(differences))
            return
        self.announced[msg.source] = task
        if self.refused_sources.pop(msg.source, None) is not None:
            log.info(f"{msg.source} now announces the served task: its episodes are taken again")

    def _refuse_source(self, source: str, reason: str) -> None:
        if self.refused_sources.get(source) != reason:
            self.node.get_logger().error(f"refused the TaskSpec of {source!r}: {reason}; its "
                                         "episodes are refused until it announces the served task")
        self.refused_sources[source] = reason

    def refuses_episodes_of(self, source: str) -> bool:
        """True (and counted) if source announced a task other than the one served."""
        if source in self.refused_sources:
            self.episodes_refused += 1
            return True
        return False

    def wait(self, beat=None, hint_after_s: float = 15.0) -> TaskSpec:
        """Spin the node (alone) until a task is served; beat() is called meanwhile."""
        executor = SingleThreadedExecutor(context=self.node.context)
        executor.add_node(self.node)
        since, hinted = time.monotonic(), False
        self.node.get_logger().info(f"waiting for a TaskSpec of {self.task_id} on "
                                    f"{self.node.resolve_topic_name(TASK_TOPIC)}")
        try:
            while self.task is None:
                if not self.node.context.ok():
                    raise ExternalShutdownException()
                executor.spin_once(timeout_sec=0.2)
                if beat is not None:
                    beat()
                if not hinted and time.monotonic() - since > hint_after_s:
                    self.node.get_logger().warn(
                        f"no TaskSpec of {self.task_id} after {hint_after_s:.0f} s: is an env "
                        "node (or the run's robot driver) running in this namespace?")
                    hinted = True
        finally:
            executor.remove_node(self.node)
        return self.task
