"""Env node: runs n_envs copies of a task, acts with the newest PolicyParams, publishes episodes.

It announces its task (TaskSpec, latched) at start: the replay node and the learner serve it.

Acts uniformly at random until the first policy arrives. It takes a policy only when it is
newer than every one taken before and not older than what the learner confirms current over
a signed challenge at start (cdp_core.freshness.PolicyFollower): a recorded policy sent again
is refused. A policy tagged with test_epoch >= 0 triggers test_rollouts deterministic
episodes, reported on the test topic. With
max_policy_lag >= 0 the node runs at most that many batches ahead of the learner's policy
version (cdp_core.rollout.PolicyLag; the learner's rate limiter does the rest), so that
episodes are never collected with an arbitrarily stale policy.
"""
from __future__ import annotations

import collections
import threading
import time

import numpy as np
import rclpy
from rclpy.node import Node

from cdp_core.policy import NumpyActor, actor_for_task
from cdp_core.config import EnvNodeConfig, RunIdentityConfig, SharedConfig, shared_skip
from cdp_core.stack import seed_of_tester
from cdp_core.rollout import PolicyLag, RolloutWorker
from cdp_msgs.msg import Episode, PolicyParams, TestResult
from cdp_msgs.msg import TaskSpec as TaskSpecMsg
from cdp_bridge.convert import (EPISODE_QOS, REPORT_QOS, fill_episode_msg,
                               snapshot_from_msg)
from cdp_bridge.nodeutil import (BackgroundSpin, check_params_files, declare_config,
                                 discovery_hint, run_node)
from cdp_bridge.auth import Refusals, node_auth
from cdp_bridge.follow import LivePolicy
from cdp_bridge.health import WAITING_FOR_POLICY_KEY, Health
from cdp_bridge.names import EPISODES_TOPIC, POLICY_TOPIC, TASK_TOPIC, TEST_RESULTS_TOPIC
from cdp_bridge.task import TASK_QOS, fill_task_msg


class EnvNode(Node):
    def __init__(self):
        super().__init__("env_node")
        check_params_files(self)
        shared = declare_config(self, SharedConfig, skip=shared_skip("env_node"))
        c = self.config = declare_config(self, EnvNodeConfig)
        self.auth = node_auth(self, declare_config(self, RunIdentityConfig).run_key_file)
        self.refusals = Refusals(self.get_logger())
        self.rejections = Refusals(self.get_logger())  # the run's own, but not acted on
        self.env_id = shared.env_id
        self.lag = PolicyLag(c.max_policy_lag)
        self.worker = RolloutWorker(self.env_id, c.n_envs, c.seed, c.noise_eps, c.random_eps,
                                    c.indexed_lookups, c.task,
                                    initial_random_steps=c.initial_random_steps)
        self.test_worker = RolloutWorker(self.env_id, 1, seed_of_tester(c.seed), 0.0, 0.0,
                                         c.indexed_lookups, c.task)
        self.task, self.spec = self.worker.task, self.worker.spec
        if not self.task.bounded:
            self.get_logger().warn(
                f"{self.env_id} has no plausible-value bounds (task.max_abs_observation, "
                "task.max_abs_goal): only finiteness is checked; `python -m cdp_core.calibrate "
                f"{self.env_id}` measures them")
        # Latched: the replay node and the learner take the task from it, whenever they start.
        self.task_pub = self.create_publisher(TaskSpecMsg, TASK_TOPIC, TASK_QOS)
        self.task_pub.publish(self.auth.sign(fill_task_msg(TaskSpecMsg(), self.task,
                                                           self.get_name())))
        self.episode_pub = self.create_publisher(Episode, EPISODES_TOPIC, EPISODE_QOS)
        self.test_pub = self.create_publisher(TestResult, TEST_RESULTS_TOPIC, REPORT_QOS)
        self.lock = threading.Lock()
        self.live = LivePolicy(self, self.auth, self.lock, self.take_policy, self.refusals,
                               self.rejections, give_up_s=c.confirm_timeout_s)
        self.policy_changed = threading.Condition(self.lock)
        self.actor: NumpyActor | None = None
        self.version = -1
        self.pending_tests: list[tuple[PolicyParams, NumpyActor]] = []
        # The last tests' results by (learner incarnation, epoch, version): a test asked
        # again (its first request or this answer may have been lost) is answered again,
        # not run again.
        self.answered: collections.OrderedDict[tuple, TestResult] = collections.OrderedDict()
        self.sequence = 0
        self.recent: collections.deque[Episode] = collections.deque(
            maxlen=max(0, c.resend_batches) * c.n_envs)
        self.subscriptions_seen: set[bytes] = set()
        self.known_subscribers: dict[bytes, str] = {}
        self.episodes_resent = 0
        # Tells this process's episodes apart from those of an earlier process of the same
        # name, whose sequence numbers this one repeats.
        self.incarnation = time.time_ns()
        self.doing = "starting"
        self.spin: BackgroundSpin | None = None
        self.waiting_for_policy = False
        self.policies_refused = 0
        self.tests_run = 0
        self.health = Health(self, self.health_report)
        self.get_logger().info(
            f"{self.env_id}: {c.n_envs} envs, T={self.spec.horizon}, publishing on "
            f"'{self.episode_pub.topic_name}', policy from "
            f"'{self.resolve_topic_name(POLICY_TOPIC)}'")

    def take_policy(self, msg: PolicyParams) -> None:
        """Act with msg from now on (the lock held; its freshness judged)."""
        try:
            actor = actor_for_task(snapshot_from_msg(msg), self.spec)
        except ValueError as err:
            self.policies_refused += 1
            self.rejections.refuse(f"PolicyParams version {msg.version}", "the learner",
                                   f"not a policy of this task: {err}", kind="invalid policy")
            return
        self.live.taken(msg)
        if self.lag.on_policy(msg.version, msg.incarnation, msg.sequence):
            self.get_logger().warn(
                f"a restarted learner (policy version {self.version} -> {msg.version}): "
                "counting the lead from its first policy")
        self.actor, self.version = actor, msg.version
        if msg.test_epoch >= 0:
            self.pending_tests.append((msg, actor))
        self.policy_changed.notify_all()

    def close(self) -> None:
        if self.spin is not None:
            self.spin.stop()
        # The count a run over several hosts compares with what the replay node holds.
        rclpy.logging.get_logger(self.get_name()).info(
            f"stopping: published {self.sequence} episodes (incarnation {self.incarnation})")
        self.worker.close()
        self.destroy_node()

    def health_report(self):
        self.refusals.tick()
        self.rejections.tick()
        return ("ok", self.doing, {"episodes_published": self.sequence,
                                   "policy_version": self.version,
                                   # The learner reads this to tell a deadlock on lost
                                   # episodes (both sides waiting) from a slow cycle.
                                   WAITING_FOR_POLICY_KEY: str(self.waiting_for_policy).lower(),
                                   "episodes_resent": self.episodes_resent,
                                   "policies_refused": self.policies_refused,
                                   "policies_stale": self.live.stale,
                                   "refused_not_this_run": self.refusals.count,
                                   "test_rollouts_run": self.tests_run})

    def run(self) -> None:
        """Collect episodes (and run the tests asked for) until shutdown, the node spun in
        the background."""
        self.spin = BackgroundSpin(self)
        while rclpy.ok():
            self.health.beat()
            self.live.ask_current()
            self.run_pending_tests()
            with self.lock:
                while not self.lag.may_collect() and rclpy.ok() and not self.pending_tests:
                    self.doing = f"waiting for a policy newer than version {self.version}"
                    self.waiting_for_policy = True
                    self.health.beat()
                    self.resend_to_new_subscriptions()
                    self.policy_changed.wait(timeout=0.5)
                    self.live.ask_current()
                self.waiting_for_policy = False
                if self.pending_tests:
                    continue
                actor, version = self.actor, self.version
            self.doing = ("collecting with random actions" if actor is None
                          else f"collecting with policy version {version}")
            batch = self.worker.collect(actor, explore=True)
            self.wait_for_subscribers()  # and resends to a new subscription of resend_to
            for i in range(self.worker.n_envs):
                msg = self.auth.sign(fill_episode_msg(
                    Episode(), self.spec, batch.episode(i), self.get_name(), self.sequence,
                    version if actor is not None else -1, self.incarnation))
                self.episode_pub.publish(msg)
                self.recent.append(msg)
                self.sequence += 1
            if self.sequence == self.worker.n_envs:
                self.get_logger().info(f"published the first {self.sequence} episodes")
            with self.lock:
                self.lag.collected()
            if self.config.max_batches and self.sequence >= self.config.max_batches * self.worker.n_envs:
                self.get_logger().info(f"published {self.sequence} episodes; max_batches reached")
                return

    def subscriber_names(self) -> dict[bytes, str]:
        """The episodes topic's subscriptions: {endpoint gid: node name}.

        A participant that comes back after its DDS lease ran out (a link cut longer than
        the lease) comes back with its endpoints but without its node names: rmw_fastrtps
        does not receive its participant info again (seen with Jazzy's wheels, 2026-12-13;
        `ros2 node list` in the same process misses it too). So the names of the
        subscribers this node waits for are remembered by gid once seen."""
        names = {}
        for info in self.get_subscriptions_info_by_topic(self.episode_pub.topic_name):
            gid = bytes(info.endpoint_gid)
            if info.node_name in self.config.episode_subscribers:
                self.known_subscribers[gid] = info.node_name
            names[gid] = self.known_subscribers.get(gid, info.node_name)
        return names

    def resend_to_new_subscriptions(self, names: dict[bytes, str] | None = None) -> None:
        """Publish the kept episodes again if `resend_to` has a subscription it did not have
        at the last look (restarted, or back after its DDS lease ran out): episodes sent
        while it was gone are not lost."""
        names = self.subscriber_names() if names is None else names
        current = {gid for gid, name in names.items() if name == self.config.resend_to}
        new = current - self.subscriptions_seen
        self.subscriptions_seen = current
        if not new or not self.recent:
            return
        self.get_logger().info(
            f"resending the last {len(self.recent)} episodes (sequence "
            f"{self.recent[0].sequence}-{self.recent[-1].sequence}): {self.config.resend_to} "
            "has a new or returning subscription")
        for msg in list(self.recent):
            self.episode_pub.publish(msg)
        self.episodes_resent += len(self.recent)

    def missing_subscribers(self, names: dict[bytes, str]) -> list[str]:
        present = set(names.values())
        return [name for name in self.config.episode_subscribers if name not in present]

    def wait_for_subscribers(self) -> None:
        since = time.monotonic()
        logged = hinted = False
        while rclpy.ok():
            names = self.subscriber_names()
            self.resend_to_new_subscriptions(names)  # notes an absence, so the return is seen
            if not (missing := self.missing_subscribers(names)):
                break
            self.doing = f"waiting for {', '.join(missing)} to subscribe"
            self.health.beat()
            if not logged:
                self.get_logger().info(
                    f"waiting for {', '.join(missing)} to subscribe to {self.episode_pub.topic_name}")
                logged = True
            if not hinted and time.monotonic() - since > 15:
                self.get_logger().warn(f"still no {', '.join(missing)} after 15 s: "
                                       + discovery_hint())
                hinted = True
            time.sleep(0.05)
        if logged:
            self.get_logger().info(f"{', '.join(self.config.episode_subscribers)} subscribed "
                                   f"after {time.monotonic() - since:.1f} s")

    def run_pending_tests(self) -> None:
        with self.lock:
            tests, self.pending_tests = self.pending_tests, []
        for policy, actor in tests:
            epoch, version = policy.test_epoch, policy.version
            if self.config.test_rollouts <= 0:
                continue
            earlier = self.answered.get((policy.incarnation, epoch, version))
            if earlier is not None:
                earlier.policy_sequence = policy.sequence
                self.test_pub.publish(self.auth.sign(earlier))
                self.get_logger().info(f"epoch {epoch} test asked again (publication "
                                       f"{policy.sequence}): its result sent again")
                continue
            successes, returns = [], []
            self.doing = f"test rollouts of epoch {epoch}"
            for _ in range(self.config.test_rollouts):
                self.health.beat()
                self.tests_run += 1
                batch = self.test_worker.collect(actor, explore=False)
                successes.append(batch.final_success[0])
                returns.append(batch.returns[0])
            result = TestResult(source=self.get_name(), epoch=epoch, policy_version=version,
                                learner_incarnation=policy.incarnation,
                                policy_sequence=policy.sequence, incarnation=self.incarnation,
                                episodes=len(successes),
                                success_rate=float(np.mean(successes)),
                                mean_return=float(np.mean(returns)))
            self.answered[(policy.incarnation, epoch, version)] = result
            while len(self.answered) > 4:
                self.answered.popitem(last=False)
            self.test_pub.publish(self.auth.sign(result))
            self.get_logger().info(
                f"epoch {epoch} test: success {result.success_rate:.3f} over {result.episodes}")


def main(args=None):
    return run_node(args, EnvNode, EnvNode.run, EnvNode.close)


if __name__ == "__main__":
    main()
