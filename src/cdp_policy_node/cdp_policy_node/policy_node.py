"""Policy node: an exported CDP policy (cdp_learner_node export --onnx) acting on a robot.

    ros2 run cdp_policy_node policy_node --ros-args -p policy_file:=reach.onnx -p autostart:=true

A lifecycle node: configure loads the file and checks it against the task it carries (and
the hold action against the task's action bound), activate starts acting, deactivate stops
and sends the hold action. It serves the policy two ways, over fixed names in its namespace:

- per message: each GoalObservation on `observation` gets a PolicyCommand on `command`,
  computed for the observation's own desired goal (answer_observations);
- per goal: the ReachGoal action `reach_goal` drives the robot to the goal it is given, one
  command per observation, with a step limit, feedback (distance, steps) and cancel.

Nothing unsafe is commanded: an observation that is late, not finite, of the wrong size or
outside the task's bounds, and a policy output that is not finite or out of bound, give the
hold action with the reason (cdp_core.deploy.PolicyGuard); a watchdog sends the hold action
and ends a running goal when observations stop. Instead of a file it can follow a live run (follow_task, with the run's run_key_file, in the
run's namespace): the run's newest signed policy, taken by the env nodes' freshness rules
(cdp_bridge.follow), acted on with a numpy forward pass. Runs on rclpy, numpy and
onnxruntime: no torch, no gymnasium, so it runs on a robot's computer. docs/deploy.md has
the interface.

What a robot can rely on (docs/contract.md, "The control loop"): every lifecycle transition
is answered (one the state does not allow is refused, success false, and the node stays where
it is); no exception leaves a callback; an observation whose sequence number is not above
the last acted on gets no command (a restarted robot's sequence from 0, or any sequence after
the watchdog fired, starts anew); every observation is counted on /diagnostics, acted on,
held, refused, skipped or dropped; a ReachGoal ends by its step budget (held steps count),
its time limit or the watchdog, whatever the robot sends.
"""
from __future__ import annotations

import array
import collections
import functools
import sys
import threading
import time

import numpy as np
import rclpy
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.qos import QoSProfile

from cdp_bridge.auth import Refusals, node_auth
from cdp_bridge.control import ACTION_NAME, COMMAND_TOPIC, CONTROL_QOS, OBSERVATION_TOPIC
from cdp_bridge.convert import snapshot_from_msg
from cdp_bridge.follow import LivePolicy
from cdp_bridge.health import Health
from cdp_bridge.nodeutil import (check_params_files, declare_config, ignore_further_interrupts,
                                 interrupt_once, limit_blas_threads, shutdown_quietly)
from cdp_bridge.names import POLICY_TOPIC, TASK_TOPIC
from cdp_bridge.task import TaskListener
from cdp_core.config import PolicyNodeConfig, RunIdentityConfig
from cdp_core.deploy import Decision, GoalRun, OnnxPolicy, PolicyGuard
from cdp_core.policy import actor_for_task
from cdp_msgs.action import ReachGoal
from cdp_msgs.msg import GoalObservation, PolicyCommand


class KindLog:
    """Each kind of event logged at once, then at most every 5 s with the count since. The
    kind is the reason without its measured numbers (Decision.kind), so a late observation
    whose age differs each time is still one kind."""

    def __init__(self, logger, every_s: float = 5.0) -> None:
        self.logger, self.every_s = logger, every_s
        self.last: dict[str, float] = {}
        self.unlogged: collections.Counter = collections.Counter()
        self.lock = threading.Lock()

    def note(self, kind: str, text: str, level: str = "warn") -> None:
        now = time.monotonic()
        with self.lock:
            if now - self.last.get(kind, -1e9) < self.every_s:
                self.unlogged[kind] += 1
                return
            extra = self.unlogged.pop(kind, 0)
            self.last[kind] = now
        getattr(self.logger, level)(text + (f" (and {extra} more since)" if extra else ""))


COUNTERS = ("received", "acted", "held", "late", "refused", "dropped", "skipped", "inactive",
            "unanswered", "restarts", "errors")
"""/diagnostics counters, each `<name>_observations` but restarts (sequence restarts seen)
and errors (callback exceptions caught). received = acted + held + refused + skipped +
inactive + unanswered; dropped were never received (gaps in the robot's sequence numbers)."""


class PolicyNode(LifecycleNode):
    def __init__(self):
        super().__init__("policy_node")
        check_params_files(self)
        c = self.config = declare_config(self, PolicyNodeConfig)
        identity = declare_config(self, RunIdentityConfig)
        self.lock = threading.Lock()
        self.policy: OnnxPolicy | None = None
        self.guard: PolicyGuard | None = None
        self.version = -1  # of the policy acting
        self.live = self.tasks = self.live_actor = None
        if not c.policy_file and c.follow_task:
            # A live run: its signed policies, on the task its env nodes announce.
            self.auth = node_auth(self, identity.run_key_file)
            refusals = Refusals(self.get_logger())
            self.live = LivePolicy(self, self.auth, self.lock, self.take_live_policy, refusals,
                                   Refusals(self.get_logger()),
                                   callback_group=MutuallyExclusiveCallbackGroup())
            self.tasks = TaskListener(self, c.follow_task, identity.senders(), self.auth,
                                      refusals, callback_group=MutuallyExclusiveCallbackGroup())
            self.pending_policy = None  # a policy that came before the task
        self.active = False
        self.told_inactive = False  # logged that observations come while inactive
        self.run: GoalRun | None = None
        self.run_handle = None
        self.run_done = threading.Event()
        self.last_observation = None  # monotonic time of the newest observation while active
        self.stopped = False  # the watchdog fired and no observation came since
        self.last_acted = -1e9
        self.served = 0
        self.counts = dict.fromkeys(COUNTERS, 0)
        self.last_sequence: int | None = None  # acted on, in the robot's current sequence
        self.newest_sequence: int | None = None  # received, for the gaps (dropped)
        self.latencies_us: collections.deque = collections.deque(maxlen=100_000)
        self.events = KindLog(self.get_logger())
        self.command_pub = self.create_publisher(PolicyCommand, COMMAND_TOPIC, CONTROL_QOS)
        observation_qos = QoSProfile(depth=c.observation_queue_depth, history=CONTROL_QOS.history,
                                     reliability=CONTROL_QOS.reliability)
        self.create_subscription(GoalObservation, OBSERVATION_TOPIC,
                                 self.guarded(self.on_observation, "an observation"),
                                 observation_qos, callback_group=MutuallyExclusiveCallbackGroup())
        self.action_server = ActionServer(
            self, ReachGoal, ACTION_NAME, execute_callback=self.execute_goal_guarded,
            goal_callback=self.guarded(self.accept_goal, "a goal request", GoalResponse.REJECT),
            cancel_callback=self.guarded(lambda _: CancelResponse.ACCEPT, "a cancel request",
                                         CancelResponse.REJECT),
            callback_group=ReentrantCallbackGroup())
        self.create_timer(min(0.1, c.watchdog_s / 4) if c.watchdog_s else 0.1,
                          self.guarded(self.tick, "the watchdog"),
                          callback_group=MutuallyExclusiveCallbackGroup())
        self.health = Health(self, self.report, callback_group=MutuallyExclusiveCallbackGroup())
        # rclpy's change_state answer raises (and the executor ends the process) on a
        # transition the current state has not: it is checked here first and refused.
        self.lifecycle_change_state = self._service_change_state.callback
        self._service_change_state.callback = self.guarded(
            self.answer_change_state, "a change_state request")
        self.get_logger().info(f"policy node: '{self.resolve(OBSERVATION_TOPIC)}' in, "
                               f"'{self.resolve(COMMAND_TOPIC)}' out, action "
                               f"'{self.resolve(ACTION_NAME)}'; unconfigured")

    def resolve(self, name: str) -> str:
        return self.resolve_topic_name(name)

    def guarded(self, callback, what: str, on_error=None):
        """callback, its exceptions caught: logged (by kind, throttled), counted, and
        `on_error` returned (a service's callback gets its response back, success false)."""
        @functools.wraps(callback)
        def run(*args):
            try:
                return callback(*args)
            except Exception as err:  # noqa: BLE001 - no exception may leave a callback
                self.counts["errors"] += 1
                self.events.note(f"error {what}", f"{what} failed: {err!r}", "error")
                if on_error is not None:
                    return on_error
                if len(args) == 2 and hasattr(args[1], "success"):  # a service's response
                    args[1].success = False
                    return args[1]
                return None
        return run

    def state_label(self) -> str:
        return self._state_machine.current_state[1]

    def answer_change_state(self, request, response):
        """A transition the current state allows runs as rclpy's; any other is refused with
        success false and a log line, and the node stays in its state."""
        allowed = {tid: label for tid, label, *_ in self._state_machine.available_transitions}
        label, tid = request.transition.label, request.transition.id
        wanted = next((t for t, name in allowed.items() if name == label), None) if label \
            else (tid if tid in allowed else None)
        if wanted is None:
            state = self.state_label()
            known = {t: name for t, name, *_ in self._state_machine.transition_graph}
            asked = label or (f"{known[tid]} [{tid}]" if tid in known else f"[{tid}]")
            self.events.note(f"transition {asked} from {state}",
                             f"transition {asked} refused: the node is {state}, which allows "
                             f"{', '.join(f'{n} [{t}]' for t, n in allowed.items())}")
            response.success = False
            return response
        request.transition.id, request.transition.label = wanted, ""
        return self.lifecycle_change_state(request, response)

    def report(self):
        """/diagnostics: the lifecycle state, the counters, the queue depth."""
        state = self.state_label()
        with self.lock:
            values = {f"{k}_observations" if k not in ("restarts", "errors") else k: v
                      for k, v in self.counts.items()}
            running = self.run is not None
        values.update(state=state, observation_queue_depth=self.config.observation_queue_depth,
                      commands=self.served, policy_version=self.version,
                      goal_running=str(running).lower())
        level = "ok" if state == "active" else "warn"
        return level, f"{state}{', a goal running' if running else ''}", values

    # ---- lifecycle ---------------------------------------------------------------------

    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            return self.configure()
        except Exception as err:  # noqa: BLE001 - a transition answers, it never raises
            self.get_logger().error(f"configure failed: {err!r}")
            return TransitionCallbackReturn.FAILURE

    def configure(self) -> TransitionCallbackReturn:
        c = self.config
        if not c.policy_file and not c.follow_task:
            self.get_logger().error("configure failed: no policy_file (an ONNX file written by "
                                    "`ros2 run cdp_learner_node export CHECKPOINT --onnx FILE`) "
                                    "and no follow_task (a live run's task)")
            return TransitionCallbackReturn.FAILURE
        if not c.policy_file:
            return self.configure_live()
        try:
            policy = OnnxPolicy(c.policy_file, c.onnx_threads)
            guard = PolicyGuard(policy.task, policy.act,
                                c.hold_for(policy.task.episode.action_dim),
                                c.max_observation_age_s)
            e = policy.task.episode
            probe = guard.decide(np.zeros(e.obs_dim), np.zeros(e.goal_dim),
                                 np.zeros(e.goal_dim))
            if probe.hold:
                raise ValueError(f"the policy does not act on a zero observation: {probe.reason}")
        except (OSError, ValueError) as err:
            self.get_logger().error(f"configure failed: {err}")
            return TransitionCallbackReturn.FAILURE
        with self.lock:
            self.policy, self.guard, self.version = policy, guard, policy.version
        m = policy.metadata
        self.get_logger().info(
            f"configured: {c.policy_file}: {e.env_id} {m.get('policy.algorithm')} actor "
            f"{m.get('policy.layer_sizes')}, policy version {policy.version}, epoch "
            f"{m.get('policy.epoch')}; observation {e.obs_dim}, goal {e.goal_dim}, action "
            f"{e.action_dim} within +-{e.max_abs_action:g}; hold action "
            f"{guard.hold_action.tolist()}")
        return TransitionCallbackReturn.SUCCESS

    def configure_live(self) -> TransitionCallbackReturn:
        c = self.config
        task = self.tasks.task
        if task is None:
            self.get_logger().warn(f"configure failed: no TaskSpec of {c.follow_task} announced "
                                   f"yet on '{self.resolve(TASK_TOPIC)}'")
            return TransitionCallbackReturn.FAILURE
        try:
            guard = PolicyGuard(task, None, c.hold_for(task.episode.action_dim),
                                c.max_observation_age_s)
        except ValueError as err:
            self.get_logger().error(f"configure failed: {err}")
            return TransitionCallbackReturn.FAILURE
        with self.lock:
            self.guard = guard
            if self.pending_policy is not None:
                self.take_live_policy(self.pending_policy)
        self.get_logger().info(
            f"configured: following the live run of {task.task_id} in "
            f"'{self.get_namespace()}' (its policies on '{self.resolve(POLICY_TOPIC)}'"
            f"); hold action {guard.hold_action.tolist()}")
        return TransitionCallbackReturn.SUCCESS

    def take_live_policy(self, msg) -> None:
        """A fresh policy of the run (the lock held): act with it from now on."""
        if self.guard is None:
            self.pending_policy = msg
            self.live.taken(msg)
            return
        try:
            actor = actor_for_task(snapshot_from_msg(msg), self.guard.task.episode)
        except ValueError as err:
            self.get_logger().error(f"PolicyParams version {msg.version} refused: {err}")
            return
        self.live.taken(msg)
        first = self.live_actor is None
        self.live_actor, self.version = actor, int(msg.version)
        self.guard.act = actor.act
        if first:
            self.get_logger().info(f"acting with the run's policy version {msg.version}")

    def on_activate(self, state) -> TransitionCallbackReturn:
        with self.lock:
            self.active, self.last_observation, self.stopped = True, None, False
            self.last_sequence = self.newest_sequence = None  # a new acting period
        self.get_logger().info("active: acting on observations")
        return super().on_activate(state)

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self.stop_acting("deactivated")
        self.told_inactive = False
        self.get_logger().info(f"inactive: {self.summary()}")
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        with self.lock:
            self.policy = self.guard = self.live_actor = None
            self.version = -1
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        if self.active:
            self.stop_acting("shutting down")
        return TransitionCallbackReturn.SUCCESS

    def stop_acting(self, reason: str) -> None:
        """Not active any more: a running goal ends, the hold action goes out once."""
        with self.lock:
            was_active, self.active = self.active, False
            guard = self.guard
            if self.run is not None:
                self.run.finish(reason)
                self.run_done.set()
        if was_active and guard is not None:
            self.publish(guard.hold(reason), None, 0)

    # ---- acting ------------------------------------------------------------------------

    def on_observation(self, msg: GoalObservation) -> None:
        received = time.perf_counter()
        c = self.config
        counts = self.counts
        with self.lock:
            counts["received"] += 1
            if not self.active or self.guard is None:
                counts["inactive"] += 1
                if not self.told_inactive:  # the first since the last activation: say why
                    self.told_inactive = True
                    self.get_logger().info("observations are coming in; not active, so no "
                                           "commands (activate the node to act)")
                return
            if not self.in_order(int(msg.sequence)):
                counts["refused"] += 1
                return
            self.last_observation = time.monotonic()
            if self.stopped:
                self.stopped = False
                self.get_logger().info("observations again: acting")
            if c.control_rate_hz and received - self.last_acted < 0.999 / c.control_rate_hz:
                counts["skipped"] += 1
                return
            stamp_ns = msg.stamp.sec * 1_000_000_000 + msg.stamp.nanosec
            age_s = (self.get_clock().now().nanoseconds - stamp_ns) / 1e9
            run, handle = self.run, self.run_handle
            if run is not None:
                decision = run.step(msg.observation, msg.achieved_goal, age_s)
            elif c.answer_observations:
                decision = self.guard.decide(msg.observation, msg.achieved_goal,
                                             msg.desired_goal, age_s)
            else:
                counts["unanswered"] += 1
                return
            self.last_acted = received
            self.last_sequence = int(msg.sequence)
            counts["held" if decision.hold else "acted"] += 1
            if decision.kind in ("late", "future"):
                counts["late"] += 1
        self.publish(decision, msg.stamp, msg.sequence)
        self.latencies_us.append((time.perf_counter() - received) * 1e6)
        if run is not None:
            if run.outcome:
                self.run_done.set()
            else:
                feedback = ReachGoal.Feedback()
                feedback.distance, feedback.steps = float(run.distance), run.steps
                handle.publish_feedback(feedback)

    def in_order(self, sequence: int) -> bool:
        """(the lock held) Whether an observation's sequence number may be acted on: above
        the last acted on, or a new sequence (0 after a higher one: a restarted robot; any
        after the watchdog fired). Counts the gaps (observations never received)."""
        last, newest = self.last_sequence, self.newest_sequence
        if last is None or newest is None:
            self.newest_sequence = sequence
            return True
        if sequence <= last and (self.stopped or (sequence == 0 and last > 0)):
            self.counts["restarts"] += 1
            self.get_logger().info(f"sequence starts anew at {sequence} (the last acted on: "
                                   f"{last}{'; after the watchdog' if self.stopped else ''})")
            self.last_sequence, self.newest_sequence = None, sequence
            return True
        if sequence <= last:
            self.events.note("sequence", f"observation refused: sequence {sequence} is not "
                                         f"above {last}, the last acted on (no command sent)")
            return False
        if sequence > newest + 1:
            self.counts["dropped"] += sequence - newest - 1
            self.events.note("dropped", f"{sequence - newest - 1} observations never received "
                                        f"before sequence {sequence} (queue depth "
                                        f"{self.config.observation_queue_depth}, or lost)")
        self.newest_sequence = max(newest, sequence)
        return True

    def publish(self, decision: Decision, stamp, sequence: int) -> None:
        msg = PolicyCommand()
        if stamp is not None:
            msg.stamp = stamp
        else:
            msg.stamp = self.get_clock().now().to_msg()
        msg.sequence = int(sequence)
        msg.action = array.array("f", np.asarray(decision.action, np.float32).tobytes())
        msg.hold, msg.reason = decision.hold, decision.reason
        msg.policy_version = self.version
        self.command_pub.publish(msg)
        self.served += 1
        if decision.hold:
            self.events.note(decision.kind or decision.reason, f"hold: {decision.reason}")

    def tick(self) -> None:
        self.health.beat()
        if self.live is not None:
            self.live.ask_current()
        if self.config.watchdog_s:
            self.watchdog()
        else:
            self.bound_goal()

    def bound_goal(self) -> None:
        """A running goal ends when no observation came for watchdog_s since it started or
        since the last one (a robot silent before the goal too), or past goal_timeout_s."""
        c = self.config
        now = time.monotonic()
        with self.lock:
            run = self.run
            if run is None or run.outcome:
                return
            quiet_since = max(run.started, self.last_observation or run.started)
            outcome = ("observations stopped" if c.watchdog_s and now - quiet_since >= c.watchdog_s
                       else "time limit" if c.goal_timeout_s and now - run.started
                       >= c.goal_timeout_s else "")
            if not outcome:
                return
            decision = run.finish(outcome)
            self.run_done.set()
        self.publish(decision, None, 0)

    def watchdog(self) -> None:
        self.bound_goal()
        with self.lock:
            if (not self.active or self.stopped or self.last_observation is None
                    or time.monotonic() - self.last_observation < self.config.watchdog_s):
                return
            self.stopped = True
            guard, run = self.guard, self.run
            if run is not None:
                run.finish("observations stopped")
                self.run_done.set()
        self.get_logger().warn(f"no observation for {self.config.watchdog_s:g} s: sending the "
                               "hold action and waiting for observations")
        self.publish(guard.hold("observations stopped"), None, 0)

    # ---- per goal ----------------------------------------------------------------------

    def accept_goal(self, request) -> GoalResponse:
        with self.lock:
            why = ("the node is not active" if not self.active else
                   "another goal is running" if self.run is not None else "")
        if why:
            self.get_logger().warn(f"ReachGoal refused: {why}")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def execute_goal_guarded(self, handle):
        """execute_goal, whose failure still ends the goal (aborted, the reason as outcome)
        and sends the hold action."""
        try:
            return self.execute_goal(handle)
        except Exception as err:  # noqa: BLE001 - no exception may leave a callback
            self.counts["errors"] += 1
            self.get_logger().error(f"ReachGoal failed: {err!r}")
            with self.lock:
                run, self.run, self.run_handle = self.run, None, None
                guard = self.guard
            if run is not None and guard is not None:
                self.publish(guard.hold("goal failed"), None, 0)
            result = ReachGoal.Result()
            result.outcome = f"failed: {err!r}"[:200]
            try:
                handle.abort()
            except Exception:  # noqa: BLE001 - the goal may be in a state abort refuses
                pass
            return result

    def execute_goal(self, handle):
        request = handle.request
        result = ReachGoal.Result()
        with self.lock:
            try:
                if not self.active or self.run is not None:
                    raise ValueError("the node is not active" if not self.active
                                     else "another goal is running")
                run = GoalRun(self.guard, request.desired_goal, request.max_steps,
                              request.stop_on_success)
            except ValueError as err:
                run = None
                result.outcome = f"refused: {err}"
            if run is not None:
                run.started = time.monotonic()
                self.run, self.run_handle = run, handle
                self.run_done.clear()
        if run is None:
            self.get_logger().warn(f"ReachGoal {result.outcome}")
            handle.abort()
            return result
        self.get_logger().info(f"ReachGoal: towards {np.round(run.goal, 4).tolist()}, at most "
                               f"{run.max_steps} steps")
        while not self.run_done.wait(0.05):
            if handle.is_cancel_requested:
                with self.lock:
                    decision = run.finish("canceled")
                self.publish(decision, None, 0)
                break
        with self.lock:  # the observation, cancel, watchdog or deactivation that ended
            self.run = self.run_handle = None  # the run has sent the hold action
        result.success, result.steps = bool(run.success), run.steps
        result.final_distance, result.outcome = float(run.distance), run.outcome
        self.get_logger().info(f"ReachGoal {run.outcome} after {run.steps} steps (distance "
                               f"{run.distance:.4f}, success {run.success})")
        if run.outcome == "canceled":
            handle.canceled()
        elif run.outcome in ("reached", "step limit"):  # the budget spent acting: done
            handle.succeed()
        else:
            handle.abort()
        return result

    def summary(self) -> str:
        lat = np.asarray(self.latencies_us)
        timing = (f"; latency from observation received to command published p50 "
                  f"{np.percentile(lat, 50):.0f} us, p99 {np.percentile(lat, 99):.0f} us "
                  f"over {len(lat)}" if len(lat) else "")
        counts = ", ".join(f"{v} {k}" for k, v in self.counts.items() if v)
        return f"{self.served} commands; observations: {counts or 'none'}{timing}"


def main(args=None):
    import signal

    from rclpy.duration import Duration
    from rclpy.signals import SignalHandlerOptions

    limit_blas_threads(1)
    # SIGINT and SIGTERM stop the spin here, not rclpy's context: the hold action must still
    # go out before the node's publisher is gone.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    # Once: a second signal must not cut the clean-up short, which sends the hold action.
    signal.signal(signal.SIGTERM, interrupt_once)
    signal.signal(signal.SIGINT, interrupt_once)
    node = None
    executor = MultiThreadedExecutor(num_threads=3)
    try:
        try:
            node = PolicyNode()
        except ValueError as err:  # ParameterError, a params file for another node
            print(f"[FATAL] policy_node: {err}", file=sys.stderr, flush=True)
            return 2
        executor.add_node(node)
        # autostart: configure, then activate; a live run's configure waits for its task.
        starting, next_try = node.config.autostart, 0.0
        while True:  # short waits: the signal handler runs between them
            executor.spin_once(timeout_sec=0.2)
            if starting and time.monotonic() >= next_try:
                if node.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                    node.trigger_activate()
                    starting = False
                elif node.live is None:
                    return 1
                next_try = time.monotonic() + 1.0
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        ignore_further_interrupts()
        if node is not None:
            if node.active:
                node.stop_acting("shutting down")
                node.command_pub.wait_for_all_acked(Duration(seconds=0.5))
            rclpy.logging.get_logger(node.get_name()).info(f"stopping: {node.summary()}")
            node.destroy_node()
        executor.shutdown(timeout_sec=1.0)
        shutdown_quietly()
    return 0


if __name__ == "__main__":
    sys.exit(main())
