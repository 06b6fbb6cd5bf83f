#!/usr/bin/env python3
"""A robot driver that is not the stack's: a 2-D point mass that must reach a goal, simulated
here in numpy, trained through the stack's replay node and learner over ROS.

It uses rclpy, numpy and cdp_msgs only (nothing of cdp_core or cdp_bridge), and follows
docs/contract.md: it announces its TaskSpec, publishes signed Episodes, keeps to the pacing
rule, acts with the newest PolicyParams through its own forward pass, and answers test
requests with TestResults; it takes only fresh policies (a recorded one sent again is
refused: docs/contract.md, "Every message fresh"). It stops by itself when the run ends
(the replay node and the learner have both left `episodes`: "When to publish" in reverse),
and on SIGTERM or Ctrl-C, with exit status 0. Start a run for it with
config/examples/point_mass.yaml:

    scripts/run.sh config/examples/point_mass.yaml --run-dir runs/point_mass
    # it prints the namespace and key; then, in another shell (after `source scripts/env.sh`):
    python examples/point_mass_driver.py --ros-args -r __node:=point_mass \\
        -r __ns:=/cdp_<run id> -p run_key_file:=runs/point_mass/run.key
"""
from __future__ import annotations

import hashlib
import hmac
import secrets
import signal
import struct
import threading
import time

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from cdp_msgs.msg import Episode, PolicyParams, TaskSpec, TestResult
from cdp_msgs.srv import CurrentPolicy

TASK_ID = "PointMass2D"
HORIZON = 25
STEP = 0.1           # metres a step at full action
START = 1.0          # episodes start in [-1, 1]^2
REACH = 0.3          # the goal lies within +-REACH of the start in each coordinate
ARENA = 2.0          # walls: positions stay in [-2, 2]^2 (never met when heading for a goal)
SUCCESS_DISTANCE = 0.05


def reliable(depth: int, latched: bool = False) -> QoSProfile:
    """The stack's QoS (docs/contract.md): reliable, keep-last `depth`; latched ones
    (transient-local) reach subscribers that join later."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


EPISODE_QOS = reliable(2000)
LATCHED = reliable(1, latched=True)
POLICY_QOS = reliable(2, latched=True)
REPORT_QOS = reliable(100)


# ---- the run's signature (docs/robustness.md, "The tag, exactly") ------------------------

SCALARS = {"boolean": "?", "octet": "B", "uint8": "B", "int8": "b", "uint16": "H",
           "int16": "h", "uint32": "I", "int32": "i", "uint64": "Q", "int64": "q",
           "float": "f", "double": "d"}


def encode(ros_type: str, value) -> bytes:
    if ros_type == "string":
        return value.encode("utf-8")
    if ros_type.startswith("sequence<"):
        code = SCALARS[ros_type[len("sequence<"):-1]]
        return struct.pack(f"<{len(value)}{code}", *value)
    return struct.pack("<" + SCALARS[ros_type], value)


class Signer:
    def __init__(self, key_file: str):
        self.key = bytes.fromhex(open(key_file).read().strip()) if key_file else b""
        self.run_id = (hashlib.sha256(b"cdp run id\0" + self.key).hexdigest()[:16]
                       if self.key else "")

    def tag(self, msg, context: bytes = b"") -> bytes:
        """context: for a service's answer, its request's tag; empty for everything else."""
        mac = hmac.new(self.key, digestmod=hashlib.sha256)
        mac.update(type(msg).__name__.encode() + b"\0" + self.run_id.encode() + b"\0")
        mac.update(struct.pack("<Q", len(context)) + context)
        for name, ros_type in msg.get_fields_and_field_types().items():
            if name in ("run_id", "auth"):
                continue
            value = encode(ros_type, getattr(msg, name))
            mac.update(name.encode() + b"\0" + struct.pack("<Q", len(value)) + value)
        return mac.digest()

    def sign(self, msg):
        if self.key:
            if hasattr(msg, "nonce"):  # a request: fresh each time
                msg.nonce = secrets.randbits(64)
            msg.run_id = self.run_id
            msg.auth = list(self.tag(msg))
        return msg

    def genuine(self, msg, context: bytes = b"") -> bool:
        return not self.key or (msg.run_id == self.run_id and hmac.compare_digest(
            bytes(msg.auth), self.tag(msg, context)))


# ---- the robot ------------------------------------------------------------------------------

class PointMass:
    """n point masses at once: observation = position (2), goal = a target position (2),
    action = a velocity command in [-1, 1]^2 (STEP metres a step at full command)."""

    def __init__(self, n: int, rng: np.random.Generator):
        self.n, self.rng = n, rng

    def reset(self):
        self.position = self.rng.uniform(-START, START, (self.n, 2))
        self.goal = self.position + self.rng.uniform(-REACH, REACH, (self.n, 2))
        return self.position.copy(), self.goal.copy()

    def step(self, action: np.ndarray) -> np.ndarray:
        self.position = np.clip(self.position + STEP * np.clip(action, -1, 1), -ARENA, ARENA)
        return self.position.copy()


ACTIVATIONS = {  # cdp_msgs/PolicyParams.msg: the hidden layers' activations
    "relu": lambda x: np.maximum(x, 0), "tanh": np.tanh, "silu": lambda x: x / (1 + np.exp(-x)),
    "elu": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0))),
    "gelu": lambda x: 0.5 * x * (1 + np.tanh(0.7978845608 * (x + 0.044715 * x ** 3)))}


class Policy:
    """The actor of a PolicyParams message (the packing in cdp_msgs/PolicyParams.msg)."""

    def __init__(self, msg):
        sizes = list(msg.layer_sizes)
        flat = np.asarray(msg.weights, np.float32)
        self.layers, self.norms, pos = [], [], 0
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            w = flat[pos:pos + n_out * n_in].reshape(n_out, n_in)
            pos += n_out * n_in
            self.layers.append((w, flat[pos:pos + n_out]))
            pos += n_out
            hidden = i < len(sizes) - 2
            self.norms.append((flat[pos:pos + n_out], flat[pos + n_out:pos + 2 * n_out])
                              if msg.layer_norm and hidden else None)
            pos += 2 * n_out if msg.layer_norm and hidden else 0
        if pos != len(flat) or sizes[0] != 4 or sizes[-1] != 2:
            raise ValueError(f"not a policy of this task: layers {sizes}, {len(flat)} weights")
        if msg.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {msg.activation!r}")
        self.activation = ACTIVATIONS[msg.activation]
        self.stats = [np.asarray(v, np.float32) for v in
                      (msg.obs_mean, msg.obs_std, msg.goal_mean, msg.goal_std)]
        self.clip, self.max_action = msg.clip_obs, msg.max_action
        self.version, self.incarnation, self.test_epoch = (msg.version, msg.incarnation,
                                                           msg.test_epoch)
        self.order = (msg.incarnation, msg.sequence)  # its freshness

    def act(self, o: np.ndarray, g: np.ndarray) -> np.ndarray:
        om, os_, gm, gs = self.stats
        x = np.concatenate([np.clip((o - om) / os_, -self.clip, self.clip),
                            np.clip((g - gm) / gs, -self.clip, self.clip)], axis=-1)
        for i, ((w, b), norm) in enumerate(zip(self.layers, self.norms)):
            x = x @ w.T + b
            if norm is not None:
                mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
                x = (x - mean) / np.sqrt(var + 1e-5) * norm[0] + norm[1]
            x = self.activation(x) if i < len(self.layers) - 1 else np.tanh(x)
        return self.max_action * x


# ---- the driver node ---------------------------------------------------------------------

class Driver(Node):
    def __init__(self):
        super().__init__("point_mass")
        self.n_envs = self.declare_parameter("n_envs", 2).value
        self.max_lag = self.declare_parameter("max_policy_lag", 1).value
        self.test_rollouts = self.declare_parameter("test_rollouts", 10).value
        # The run has ended once neither the replay node nor the learner has subscribed to
        # `episodes` for this long (0: run until stopped). The supervisor restarts a crashed
        # node while the other runs on, so a restart does not end it; a driver on another
        # host should wait longer than a link cut it must ride out.
        self.end_after_s = self.declare_parameter("end_after_s", 5.0).value
        self.alone_since: float | None = None
        self.noise, self.random_eps = 0.2, 0.3
        self.rng = np.random.default_rng(self.declare_parameter("seed", 0).value)
        self.signer = Signer(self.declare_parameter("run_key_file", "").value)
        self.robot, self.tester = PointMass(self.n_envs, self.rng), PointMass(1, self.rng)
        self.incarnation, self.sequence = time.time_ns(), 0
        self.lock = threading.Condition()
        self.policy: Policy | None = None
        self.first_version: int | None = None
        self.batches = 0  # counted from the first policy of the learner incarnation followed
        self.tests: list[Policy] = []
        # Freshness (docs/contract.md): take a policy only when (incarnation, sequence) is
        # above the newest taken and not below the floor the learner confirmed by a signed
        # answer to this process's challenge; until then keep the newest one seen.
        self.newest: tuple[int, int] | None = None
        self.floor: tuple[int, int] | None = None if self.signer.key else (0, 0)
        self.held: Policy | None = None
        self.challenge = None  # (future, request tag, time) of the CurrentPolicy call

        self.task_pub = self.create_publisher(TaskSpec, "task_spec", LATCHED)
        self.task_pub.publish(self.signer.sign(TaskSpec(
            source=self.get_name(), task_id=TASK_ID, horizon=HORIZON, obs_dim=2, goal_dim=2,
            action_dim=2, max_abs_action=1.0, max_abs_observation=ARENA,
            max_abs_goal=ARENA, success_rule="distance", distance_threshold=SUCCESS_DISTANCE,
            rotation_threshold=0.0, use_position=True, use_rotation=False,
            ignore_z_rotation=False)))
        self.episode_pub = self.create_publisher(Episode, "episodes", EPISODE_QOS)
        self.test_pub = self.create_publisher(TestResult, "test_results", REPORT_QOS)
        self.create_subscription(PolicyParams, "policy", self.on_policy, POLICY_QOS)
        self.current_policy = self.create_client(CurrentPolicy, "current_policy")

    def on_policy(self, msg) -> None:
        if not self.signer.genuine(msg):
            self.get_logger().warn("refused a PolicyParams that is not this run's")
            return
        try:
            policy = Policy(msg)
        except ValueError as err:
            self.get_logger().error(f"refused PolicyParams {msg.version}: {err}")
            return
        with self.lock:
            if self.newest is not None and policy.order <= self.newest:
                self.get_logger().warn(f"refused a stale PolicyParams {policy.order}: a "
                                       "recorded one sent again", throttle_duration_sec=10.0)
            elif self.floor is None:  # not yet confirmed: keep the newest seen
                if self.held is None or policy.order > self.held.order:
                    self.held = policy
            elif policy.order >= self.floor:
                self.take(policy)

    def take(self, policy: Policy) -> None:
        """Act with a fresh policy from now on (the lock held)."""
        old, self.newest = self.policy, policy.order
        if old is None or policy.incarnation != old.incarnation:
            if old is not None:  # a restarted learner: what it trained on is not counted
                self.batches = 0
            # The learner may have trained on the batches made before (docs/contract.md).
            self.first_version = policy.version - min(self.batches, policy.order[1])
        self.policy = policy
        if policy.test_epoch >= 0:
            self.tests.append(policy)
        self.lock.notify_all()

    def ask_current_policy(self) -> None:
        """The signed challenge: until the learner answers, ask it every 2 s."""
        if self.floor is not None:
            return
        now = time.monotonic()
        if self.challenge is not None:
            if now - self.challenge[2] < 2.0:
                return
            self.current_policy.remove_pending_request(self.challenge[0])
        request = self.signer.sign(CurrentPolicy.Request())
        future = self.current_policy.call_async(request)
        self.challenge = (future, bytes(request.auth), now)
        future.add_done_callback(self.on_current_policy)

    def on_current_policy(self, future) -> None:
        answer = future.result()
        if (answer is None or self.challenge is None or future is not self.challenge[0]
                or not answer.success or not self.signer.genuine(answer, self.challenge[1])):
            return
        with self.lock:
            self.floor = (answer.incarnation, answer.sequence)
            held, self.held = self.held, None
            if held is not None and held.order >= self.floor:
                self.take(held)

    def may_collect(self) -> bool:
        """The pacing rule: batch b may start once version - first_version >= b - max_lag;
        before any policy, max_lag + 1 batches may."""
        if self.batches <= self.max_lag:
            return True
        return (self.policy is not None
                and self.policy.version - self.first_version >= self.batches - self.max_lag)

    def run_ended(self) -> bool:
        if self.episode_pub.get_subscription_count() > 0 or self.end_after_s <= 0:
            self.alone_since = None
            return False
        if self.alone_since is None:
            self.alone_since = time.monotonic()
        return time.monotonic() - self.alone_since >= self.end_after_s

    def rollout(self, robot: PointMass, policy: Policy | None, explore: bool):
        o = np.empty((robot.n, HORIZON + 1, 2), np.float32)
        g = np.empty((robot.n, HORIZON, 2), np.float32)
        u = np.empty((robot.n, HORIZON, 2), np.float32)
        position, goal = robot.reset()
        o[:, 0], g[:] = position, goal[:, None]  # the goal stays put within an episode
        for t in range(HORIZON):
            if policy is None:
                a = self.rng.uniform(-1, 1, (robot.n, 2))
            else:
                a = policy.act(o[:, t], g[:, t])
                if explore:
                    a = np.clip(a + self.noise * self.rng.normal(size=a.shape), -1, 1)
                    random = self.rng.random(robot.n) < self.random_eps
                    a[random] = self.rng.uniform(-1, 1, (random.sum(), 2))
            u[:, t] = a
            o[:, t + 1] = robot.step(a)
        # The goal is a position: the achieved goal is the observation itself.
        success = np.linalg.norm(o[:, 1:] - g, axis=-1) <= SUCCESS_DISTANCE
        return o, g, u, success

    def publish_episodes(self, o, g, u, success, version: int) -> None:
        for i in range(len(o)):
            self.episode_pub.publish(self.signer.sign(Episode(
                source=self.get_name(), incarnation=self.incarnation, sequence=self.sequence,
                policy_version=version, env_id=TASK_ID, horizon=HORIZON, obs_dim=2,
                goal_dim=2, action_dim=2, observations=o[i].ravel().tolist(),
                achieved_goals=o[i].ravel().tolist(), desired_goals=g[i].ravel().tolist(),
                actions=u[i].ravel().tolist(), is_success=success[i].tolist())))
            self.sequence += 1

    def run_tests(self, policy: Policy) -> None:
        final = [self.rollout(self.tester, policy, explore=False)[3][0, -1]
                 for _ in range(self.test_rollouts)]
        self.test_pub.publish(self.signer.sign(TestResult(
            source=self.get_name(), epoch=policy.test_epoch, policy_version=policy.version,
            learner_incarnation=policy.incarnation, policy_sequence=policy.order[1],
            incarnation=self.incarnation,
            episodes=len(final), success_rate=float(np.mean(final)), mean_return=0.0)))

    def run(self) -> None:
        # Publish only once the replay node and the learner subscribe: nothing is lost to them.
        while rclpy.ok() and self.episode_pub.get_subscription_count() < 2:
            time.sleep(0.05)
        while rclpy.ok():
            if self.run_ended():
                self.get_logger().info(f"the run has ended (nothing has subscribed to "
                                       f"episodes for {self.end_after_s:g} s): stopping")
                return
            self.ask_current_policy()
            with self.lock:
                while (rclpy.ok() and not self.tests and not self.may_collect()
                       and not self.run_ended()):
                    self.lock.wait(timeout=0.5)
                    self.ask_current_policy()
                if not self.tests and not self.may_collect():
                    continue  # stopped, or the run ended
                tests, self.tests = self.tests, []
                policy = self.policy
            for test in tests:
                self.run_tests(test)
            if tests:
                continue
            self.publish_episodes(*self.rollout(self.robot, policy, explore=True),
                                  version=policy.version if policy is not None else -1)
            with self.lock:
                self.batches += 1


STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


def ignored(signum, frame):
    """A stop signal once the driver is stopping. Not SIG_IGN: a signal already pending
    as the handlers change is still handed to Python, which writes a traceback for it if it
    finds SIG_IGN."""


def stop_once(signum, frame):
    """The first SIGINT or SIGTERM stops the driver; a second one (Ctrl-C and a run script's
    stop both send one) must not cut its clean-up short."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, ignored)
    raise KeyboardInterrupt


def spin(executor, stopping: threading.Event) -> None:
    while not stopping.is_set():  # short waits, so that the stop is seen soon
        executor.spin_once(timeout_sec=0.25)


def main():
    # rclpy's own signal handlers would shut its context down at once, from their thread,
    # under a callback still running (a segfault in librcl now and then): the signal stops
    # the main loop, the spin ends, and only then are the executor, node and rclpy shut down.
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    for sig in STOP_SIGNALS:
        signal.signal(sig, stop_once)
    stopping = threading.Event()
    node = executor = spinner = None
    try:
        # Built with the stop signals held back: one that comes meanwhile stops the driver
        # once it is built, not halfway through a constructor.
        signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            node = Driver()
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            spinner = threading.Thread(target=spin, args=(executor, stopping), daemon=True)
            spinner.start()
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
        node.run()
    except KeyboardInterrupt:
        pass
    finally:
        for sig in STOP_SIGNALS:
            try:
                signal.signal(sig, ignored)
            except KeyboardInterrupt:  # a signal that landed as the clean-up began
                signal.signal(sig, ignored)
        stopping.set()
        if spinner is not None:
            spinner.join(timeout=5.0)
        if executor is not None and not (spinner is not None and spinner.is_alive()):
            executor.shutdown(timeout_sec=0)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
