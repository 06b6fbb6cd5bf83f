"""Learner node: cdp_core.trainer.Trainer on ROS topics and services.

Episodes come from the `episodes` topic (admitted by the replay node's rules), batches from
the replay node's `sample_batch` service (the next request is in flight while the current
batch trains), PER priorities go to `update_priorities`, the epoch refit to
`refit_density`; policies go out on `policy`, epoch figures on `epoch_stats`, and test
results come back on `test_results`. The task comes from the env nodes' TaskSpec announcements
(cdp_bridge.task), so the learner needs no simulator. With the run's key (run_key_file) every message and
request out is signed and every one in checked (cdp_bridge.auth): what is not this run's is
refused, counted and logged.
"""
from __future__ import annotations

import os

# Before torch (OpenMP) loads: idle OpenMP threads sleep instead of spinning, so that a second
# torch thread takes only the core time the env nodes leave free. Measured side by side
# (bench/bench_stack.py): 2 threads with spinning waits gain 1.19x, with passive waits 1.46x.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import collections
import dataclasses
import json
import threading
import time

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from cdp_core.config import (AgentConfig, LearnerNodeConfig, RunIdentityConfig, TrainerConfig,
                             bag_paths)
from cdp_core.episode import EpisodeAdmission, EpisodeArrays, EpisodeRejected
from cdp_core.her import HerSettings
from cdp_core.freshness import TestLedger, TestRequest, next_incarnation
from cdp_core.source_health import SourceHealth
from cdp_core.policy import PolicySnapshot
from cdp_core.replay import Batch
from cdp_core.trainer import Trainer
from cdp_core.training import EpochRecord, LostEpisodeStall
from cdp_msgs.msg import Episode, EpochStats, PolicyParams, TestResult
from diagnostic_msgs.msg import DiagnosticArray
from cdp_msgs.srv import CurrentPolicy, RefitDensity, SampleBatch, UpdatePriorities
from cdp_bridge.names import (CURRENT_POLICY_SERVICE, EPISODES_TOPIC, EPOCH_STATS_TOPIC,
                              POLICY_TOPIC, REFIT_DENSITY_SERVICE, SAMPLE_BATCH_SERVICE,
                              TEST_RESULTS_TOPIC, UPDATE_PRIORITIES_SERVICE)
from cdp_bridge.auth import Refusals, episode_refusal_kind, node_auth, tag_of
from cdp_bridge.convert import (EPISODE_SUBSCRIPTION_QOS, POLICY_QOS, REPORT_QOS,
                               REPORT_SUBSCRIPTION_QOS, admit_episode_msg,
                               batch_from_response, f32, fill_policy_msg, sample_request, u32)
from cdp_bridge.health import (DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, WAITING_FOR_POLICY_KEY,
                               Health, value_of)
from cdp_bridge.task import TaskListener
from cdp_bridge.bag import preload_episodes
from cdp_bridge.nodeutil import (BackgroundSpin, check_params_files, declare_config,
                                 discovery_hint, ignore_further_interrupts, limit_blas_threads,
                                 shutdown_quietly, wait_future)

# Preloaded episodes reach the normalizers in groups this size: bounded memory per update,
# statistics as if they had come in cycles.
PRELOAD_NORMALIZER_CHUNK = 256


ADMISSION_FILE = "learner_admission.json"


class Stopped(Exception):
    """rclpy was shut down (Ctrl-C or SIGTERM) while the learner waited."""


class LearnerNode(Node):
    def __init__(self):
        super().__init__("learner_node")
        check_params_files(self)
        config = declare_config(self, TrainerConfig)
        # max_action is the task's (its TaskSpec's max_abs_action), not a knob.
        agent_config = declare_config(self, AgentConfig, skip=("max_action",))
        self.node_config = declare_config(self, LearnerNodeConfig)
        identity = declare_config(self, RunIdentityConfig)
        self.auth = node_auth(self, identity.run_key_file)
        self.refusals = Refusals(self.get_logger())
        self.rejections = Refusals(self.get_logger())  # the run's own, but not taken
        self.her = HerSettings.of(config)
        self.doing = f"waiting for a TaskSpec of {config.env_id}"
        self.trainer = None
        self.health = Health(self, self.health_report)
        self.tasks = TaskListener(self, config.env_id, identity.senders(), self.auth,
                                  self.refusals)
        self.task = self.tasks.wait(self.health.beat)
        self.spec = self.task.episode
        reward_fn = self.task.success
        agent_config = dataclasses.replace(agent_config, max_action=self.spec.max_abs_action)

        self.lock = threading.Lock()
        self.arrived = threading.Condition(self.lock)
        self.new_episodes: collections.deque = collections.deque()
        self.episodes_received = 0
        self.admission = EpisodeAdmission(
            self.spec, identity.senders(),
            SourceHealth(self.spec, self.node_config.outlier_threshold, self.get_logger().warn))
        self.tests = TestLedger()
        self.pending_batch = None
        self.pending_refit = None
        self.refit_time_s = 0.0
        self.episodes_stored = 0
        self.doing = "starting"
        self.ignored = 0
        self.written_off = 0  # episodes lost in transit that the pacing no longer waits for
        self.stall = LostEpisodeStall(self.node_config.lost_episode_wait_s)

        self.trainer = Trainer(config, agent_config, self.spec, reward_fn, episodes=self, batches=self,
                               outlet=self, log=self.get_logger())
        # Above every earlier incarnation of this run's learner (kept in the run folder), so
        # that its policies are newer than any of theirs: cdp_core.freshness.
        self.incarnation = next_incarnation(os.path.join(self.trainer.run_dir,
                                                         "learner.incarnation"))
        self.sequence = 0  # of the next PolicyParams
        # The episodes this learner took in, kept across its restarts: a recorded episode
        # sent again to a restarted learner is a duplicate, as it is to the replay node.
        self.admission_path = os.path.join(self.trainer.checkpoint_dir, ADMISSION_FILE)
        if config.resume:
            self.restore_admission()
        self.newest_policy = (0, -1)  # (sequence, version) of the newest published
        self.policy_pub = self.create_publisher(PolicyParams, POLICY_TOPIC, POLICY_QOS)
        self.stats_pub = self.create_publisher(EpochStats, EPOCH_STATS_TOPIC, REPORT_QOS)
        self.create_subscription(Episode, EPISODES_TOPIC, self.on_episode, EPISODE_SUBSCRIPTION_QOS)
        self.create_subscription(TestResult, TEST_RESULTS_TOPIC, self.on_test_result,
                                 REPORT_SUBSCRIPTION_QOS)
        self.create_service(CurrentPolicy, CURRENT_POLICY_SERVICE, self.on_current_policy)
        self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self.on_diagnostics,
                                 DIAGNOSTICS_QOS)
        self.sample_client = self.create_client(SampleBatch, SAMPLE_BATCH_SERVICE)
        self.refit_client = self.create_client(RefitDensity, REFIT_DENSITY_SERVICE)
        self.priority_client = self.create_client(UpdatePriorities, UPDATE_PRIORITIES_SERVICE)
        self.get_logger().info(self.trainer.describe())
        if bag_paths(self.node_config.preload):
            self.preload(bag_paths(self.node_config.preload))

    def preload(self, paths: list[str]) -> None:
        """Normalizer statistics from the bags' episodes, admitted by the replay node's
        rules (it stores the same ones); a learner resumed from a checkpoint has them."""
        if self.trainer.start_epoch > 0:
            self.get_logger().info("preload: the normalizers come from the checkpoint")
            return
        chunk: list[EpisodeArrays] = []

        def take(episode, _key):
            chunk.append(episode)
            if len(chunk) == PRELOAD_NORMALIZER_CHUNK:
                self.trainer.update_normalizers(chunk)
                chunk.clear()

        report = preload_episodes(paths, self.admission, take, self.health.beat)
        if chunk:
            self.trainer.update_normalizers(chunk)
        for problem in report.unreadable:
            self.get_logger().error(f"preload: {problem}")
        for problem in report.cut:
            self.get_logger().warn(f"preload: {problem}")
        self.get_logger().info(report.summary(paths) + " into the normalizers")

    def health_report(self):
        self.refusals.tick()
        self.rejections.tick()
        t = self.trainer
        if t is None:
            return ("ok", self.doing, {"refused_not_this_run": self.refusals.count})
        # A checkpoint behind the training (its writes fail: a full disk) is a warning: a
        # resume now would roll the run back to the epoch latest.pt holds.
        behind = t.checkpoint_behind is not None
        return ("warn" if behind else "ok",
                f"{self.doing}; checkpoint behind" if behind else self.doing,
                {"epoch": t.epoch,
                 "checkpoint": t.checkpoint_report(),
                 "policy_version": t.version,
                 "episodes_received": self.episodes_received,
                 "episodes_ignored": self.ignored,
                 "episodes_written_off": self.written_off,
                 "updates": t.totals["updates"],
                 "refused_not_this_run": self.refusals.count,
                 "refused_of_this_run": self.rejections.count,
                 **self.admission.health.report(),
                 "replay_episodes_stored": self.episodes_stored})

    # ---- callbacks (executor thread) -----------------------------------------------------

    def on_episode(self, msg: Episode) -> None:
        if msg.run_id == self.auth.run_id:  # refused by its key alone: no tag check needed
            try:
                self.admission.precheck(msg.source, msg.incarnation, msg.sequence)
            except EpisodeRejected as err:
                self.rejections.refuse(f"episode {msg.sequence}", msg.source,
                                       f"ignored: {err}", kind=err.kind)
                self.ignored += 1
                return
        problem = self.auth.problem(msg)
        if problem:
            self.refusals.refuse(f"episode {msg.sequence}", msg.source, problem, msg.run_id)
            return
        if self.tasks.refuses_episodes_of(msg.source):  # logged once, with its TaskSpec
            self.ignored += 1
            return
        try:  # the replay node's rules: what it refuses never reaches the normalizers
            episode, _ = admit_episode_msg(self.admission, msg)
        except EpisodeRejected as err:
            self.rejections.refuse(f"episode {msg.sequence}", msg.source, f"ignored: {err}",
                                   kind=episode_refusal_kind(err))
            self.ignored += 1
            if err.kind in (SourceHealth.OUTLIER, SourceHealth.HELD):
                with self.lock:  # it was sent for this cycle: the pacing counts it
                    self.episodes_received += 1
                    self.stall.arrived(time.monotonic())
                    self.arrived.notify_all()
            return
        with self.lock:
            self.new_episodes.append(episode)
            self.episodes_received += 1
            self.stall.arrived(time.monotonic())
            self.arrived.notify_all()

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        now = time.monotonic()
        own = self.get_namespace().rstrip("/") + "/"
        with self.lock:
            for status in msg.status:
                if not status.name.startswith(own):
                    continue  # another run's node: /diagnostics is shared by the domain
                waiting = value_of(status, WAITING_FOR_POLICY_KEY)
                if waiting is None:
                    continue  # not an env node
                try:
                    version = int(value_of(status, "policy_version"))
                except (TypeError, ValueError):
                    continue
                self.stall.env_report(status.name, now, waiting == "true", version)

    def on_test_result(self, msg: TestResult) -> None:
        problem = self.auth.problem(msg)
        if problem:
            self.refusals.refuse(f"the TestResult of epoch {msg.epoch}", msg.source, problem,
                                 msg.run_id)
            return
        what = f"the TestResult of epoch {msg.epoch}"
        if msg.episodes == 0 or not 0.0 <= msg.success_rate <= 1.0 or msg.epoch < 0:
            self.rejections.refuse(what, msg.source, f"invalid: epoch {msg.epoch}, "
                                   f"{msg.episodes} episodes, success rate {msg.success_rate}")
            return
        with self.lock:
            why = self.tests.offer(msg.source, msg.epoch, msg.policy_version,
                                   msg.learner_incarnation, msg.policy_sequence, msg.episodes,
                                   msg.success_rate)
            if not why:
                self.arrived.notify_all()
        if why:
            self.rejections.refuse(what, msg.source, why)

    def on_current_policy(self, request, response):
        """The signed challenge of a follower that starts: which policy is current."""
        problem = self.auth.problem(request)
        if problem:
            self.refusals.refuse("a CurrentPolicy request", request.run_id or "unsigned",
                                 problem, request.run_id)
            response.success, response.message = False, problem
        else:
            with self.lock:
                sequence, version = self.newest_policy
            response.success = True
            response.incarnation, response.sequence, response.version = (
                self.incarnation, sequence, version)
        return self.auth.sign(response, tag_of(request))

    def check_running(self) -> None:
        if not rclpy.ok():
            raise Stopped()

    # ---- EpisodeSource --------------------------------------------------------------

    def wait_for(self, total: int) -> list[EpisodeArrays]:
        waited_since = started = time.monotonic()
        with self.lock:
            while self.episodes_received + self.written_off < total:
                self.check_running()
                have = self.episodes_received + self.written_off
                self.doing = f"waiting for episodes ({have}/{total} arrived)"
                self.health.beat()
                self.arrived.wait(timeout=0.5)
                now = time.monotonic()
                if self.stall.stalled(now, self.trainer.version, started):
                    missing = total - self.episodes_received - self.written_off
                    self.written_off += missing
                    self.get_logger().warn(
                        f"{missing} episodes of this cycle have not arrived for "
                        f"{self.node_config.lost_episode_wait_s:.0f} s and every env node "
                        "waits for a newer policy: lost in transit; training on without them "
                        f"({self.written_off} written off in all)")
                    break
                if time.monotonic() - waited_since > 30:
                    self.get_logger().info(
                        f"waiting for episodes: {self.episodes_received}/{total} arrived "
                        "(are the env nodes running?)")
                    waited_since = time.monotonic()
            episodes = list(self.new_episodes)
            self.new_episodes.clear()
            admitted = self.admission.state()
        self.save_admission(admitted)
        return episodes

    def save_admission(self, state: list) -> None:
        """The admitted episodes' keys (compact ranges), replaced atomically each cycle."""
        tmp = self.admission_path + ".tmp"
        try:
            os.makedirs(os.path.dirname(self.admission_path), exist_ok=True)
            with open(tmp, "w") as f:
                json.dump(state, f)
            os.replace(tmp, self.admission_path)
        except OSError as err:  # a full disk must not stop training
            self.get_logger().error(f"could not save {self.admission_path}: {err}",
                                    throttle_duration_sec=60.0)

    def restore_admission(self) -> None:
        try:
            with open(self.admission_path) as f:
                self.admission.restore(json.load(f))
        except FileNotFoundError:
            return
        except (OSError, ValueError, TypeError) as err:
            self.get_logger().error(f"resume: {self.admission_path} unreadable ({err}); "
                                    "recorded episodes of earlier incarnations are not known")
            return
        n = sum(seen.prefix + len(seen.above) for seen in self.admission.seen.values())
        self.get_logger().info(f"resume: {n} episodes taken in before the restart are "
                               "known (a copy of one is a duplicate)")

    # ---- BatchSource --------------------------------------------------------------------

    def next_batch(self, batch_size: int) -> Batch:
        """The prefetched batch; the request for the following one goes out first."""
        self.doing = "training"
        self.health.beat()
        while True:
            future = self.pending_batch or self.request_batch(batch_size)
            self.pending_batch = self.request_batch(batch_size)
            timeout = self.node_config.service_timeout_s
            if not wait_future(future, timeout, tick=self.health.beat):
                # A replay node that died takes its pending answers along; its restart
                # answers new requests. The refit asked of the dead one will never come.
                self.check_running()
                self.get_logger().warn(f"no SampleBatch answer within {timeout} s; asking "
                                       "again once the replay node serves (restarting?)")
                self.pending_batch = self.pending_refit = None
                self.doing = "waiting for the replay node's sample_batch service"
                while not self.sample_client.wait_for_service(timeout_sec=1.0):
                    self.health.beat()
                    self.check_running()
                continue
            response = self.answer(future, "SampleBatch")
            if response is None:
                continue  # the next request is in flight
            try:
                if not response.success:
                    raise ValueError(response.message)
                batch = batch_from_response(response, self.spec)
                self.episodes_stored = int(response.episodes_stored)
                return batch
            except ValueError as err:
                # The replay node may not have stored the episodes this learner has seen yet.
                self.get_logger().warn(f"SampleBatch unusable: {err}; retrying",
                                       throttle_duration_sec=5.0)
                self.doing = f"waiting for a usable batch: {err}"
            self.health.beat()
            self.check_running()
            time.sleep(0.05)

    def request_batch(self, batch_size: int):
        return self.call(self.sample_client, sample_request(batch_size, self.her))

    def call(self, client, request):
        """client.call_async of the signed request; the future keeps the request's tag,
        which the answer's tag must cover. The answer is checked where it arrives (the
        executor thread; hashing releases the GIL), beside the training step."""
        future = client.call_async(self.auth.sign(request))
        future.request_tag = tag_of(request)
        future.add_done_callback(self.check_answer)
        return future

    def check_answer(self, future) -> None:
        response = future.result()
        if response is not None:
            future.problem = self.auth.problem(response, future.request_tag)

    def answer(self, future, what: str):
        """The future's answer, or None when there is none or it is not this run's (an
        impostor's answer: refused, counted and logged)."""
        response = future.result()
        if response is None:
            return None
        problem = getattr(future, "problem", None)
        if problem is None:  # its check has not run yet
            problem = self.auth.problem(response, future.request_tag)
        if problem:
            self.refusals.refuse(f"a {what} answer", response.run_id or "unsigned", problem)
            return None
        return response

    def update_priorities(self, batch: Batch, td_errors: np.ndarray) -> None:
        request = UpdatePriorities.Request(trajectory_indices=u32(batch.slots),
                                           time_indices=u32(batch.t), td_errors=f32(td_errors))
        self.call(self.priority_client, request).add_done_callback(self.on_priorities_done)

    def on_priorities_done(self, future) -> None:
        response = self.answer(future, "UpdatePriorities")
        if response is not None and not response.success:
            self.get_logger().warn(f"UpdatePriorities refused: {response.message}",
                                   throttle_duration_sec=10.0)

    def start_refit(self, epoch: int) -> None:
        """Start the end-of-epoch density refit without waiting for it: the replay node fits
        beside sampling and swaps the new priorities in when done, so training goes on."""
        self.collect_refit()
        if self.pending_refit is not None:
            self.get_logger().warn(f"epoch {epoch}: the previous refit is still running; "
                                   "skipping this one")
            return
        if not self.service_ready(self.refit_client, self.node_config.service_timeout_s):
            self.get_logger().warn(f"epoch {epoch}: no refit_density service (replay node "
                                   "restarting?); skipping this refit")
            return
        self.pending_refit = self.call(self.refit_client, RefitDensity.Request(epoch=epoch))

    def service_ready(self, client, timeout_s: float) -> bool:
        """client.wait_for_service in 1 s slices, beating meanwhile (a wait is not a hang)."""
        deadline = time.monotonic() + timeout_s
        while not client.wait_for_service(timeout_sec=min(1.0, max(0.0, deadline - time.monotonic()))):
            self.health.beat()
            self.check_running()
            if time.monotonic() >= deadline:
                return False
        return True

    def collect_refit(self) -> None:
        future = self.pending_refit
        if future is None or not future.done():
            return
        self.pending_refit = None
        response = self.answer(future, "RefitDensity")
        if response is None or not response.success:
            self.get_logger().warn(f"RefitDensity failed: {getattr(response, 'message', '')}")
            return
        self.refit_time_s = float(response.fit_time_s)
        if response.fit_samples:
            self.get_logger().info(
                f"density refit: {response.fit_samples} trajectories, {response.fit_time_s:.2f} s, "
                f"{response.fit_iterations} iterations, {response.effective_components} "
                f"effective components{'' if response.converged else ', not converged'}")

    def last_refit_time_s(self) -> float:
        self.collect_refit()
        return self.refit_time_s

    # ---- Outlet -------------------------------------------------------------------------

    def publish_policy(self, snapshot: PolicySnapshot, test_epoch: int) -> None:
        msg = fill_policy_msg(PolicyParams(), snapshot, test_epoch, self.incarnation,
                              self.sequence)
        with self.lock:
            if test_epoch >= 0:  # open before any answer can come
                self.tests.ask(TestRequest(test_epoch, msg.version, self.incarnation,
                                           self.sequence))
            self.newest_policy = (self.sequence, msg.version)
            self.sequence += 1
        self.policy_pub.publish(self.auth.sign(msg))

    def test_success(self, epoch: int, episodes: int) -> tuple[float, int]:
        deadline = time.monotonic() + self.node_config.test_timeout_s
        with self.lock:
            while self.tests.episodes() < episodes:
                self.check_running()
                self.doing = f"waiting for epoch {epoch}'s test results"
                self.health.beat()
                if time.monotonic() > deadline:
                    self.get_logger().warn(f"epoch {epoch}: test results incomplete after "
                                           f"{self.node_config.test_timeout_s} s")
                    break
                self.arrived.wait(timeout=0.5)
            return self.tests.close()

    def report(self, record: EpochRecord) -> None:
        self.stats_pub.publish(EpochStats(
            **{c: getattr(record, c) for c in EpochRecord.columns()},
            n_epochs=self.trainer.config.n_epochs,
            run_eta_s=float(self.trainer.run_left_s(record.epoch))))

    # ---- main thread ----------------------------------------------------------------------

    def run(self) -> None:
        self.get_logger().info("waiting for the replay node's sample_batch service")
        waited = 0
        self.doing = "waiting for the replay node's sample_batch service"
        while not self.sample_client.wait_for_service(timeout_sec=1.0):
            self.health.beat()
            self.check_running()
            waited += 1
            if waited == 15:
                self.get_logger().warn("no sample_batch service after 15 s: " + discovery_hint())
        self.trainer.run()


def main(args=None):
    limit_blas_threads(1)
    rclpy.init(args=args)
    node = None
    spin = None
    code = 0
    try:
        node = LearnerNode()
        spin = BackgroundSpin(node)
        node.run()
    except (KeyboardInterrupt, ExternalShutdownException, Stopped):
        pass
    except Exception as err:  # reported, then a non-zero exit tells the run script
        if node is not None:
            node.get_logger().fatal(f"learner failed: {err!r}")
        code = 1
        raise
    finally:
        try:
            ignore_further_interrupts()
        except KeyboardInterrupt:  # the second Ctrl-C landed as the clean-up began
            ignore_further_interrupts()
        if spin is not None:
            spin.stop()
        if node is not None:
            node.trainer.close()
            node.destroy_node()
        shutdown_quietly()
    return code


if __name__ == "__main__":
    main()
