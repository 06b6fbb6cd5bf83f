"""Replay node: stores episodes from any number of env nodes and serves SampleBatch/RefitDensity.

Its task comes from the env nodes' TaskSpec announcements (cdp_bridge.task): it needs no
simulator. The constructor returns at once; prepare() waits for a spec under the run's env_id
from one of the run's senders, then builds the EpisodeStore (cdp_replay_node.store) and
serves. A sender that announces another spec is refused, and so are its episodes.

Every episode and request is validated: a bad one is logged with its reason, counted in the
ReplayStats, answered with success=false, and never touches the buffer. With the run's key
(run_key_file), one that is not this run's (another run's, forged, altered, unsigned) is
refused before anything else is looked at, and every answer is signed.
"""
from __future__ import annotations

import threading
import time

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node

from cdp_core.episode import EpisodeRejected
from cdp_core.freshness import RequestWindow
from cdp_core.config import (METHOD_SETTINGS_PREFIX, ReplayConfig, ReplayNodeConfig,
                             RunIdentityConfig, SharedConfig, bag_paths)
from cdp_core.samplers import sampler_class
from cdp_core.stack import EXIT_DISK_FULL, WRITE_FAULT_KEY
from cdp_core.replay import CheckpointMismatch, NothingStoredYet, RequestRefused
from cdp_msgs.msg import DensityStats, Episode, ReplayStats
from cdp_msgs.srv import RefitDensity, SampleBatch, UpdatePriorities
from cdp_bridge.convert import (EPISODE_SUBSCRIPTION_QOS, REPORT_QOS, admit_episode_msg,
                               fill_from_report, fill_refusal, fill_sample_response, read_f32)
from cdp_bridge.nodeutil import check_params_files, declare_config, finish_callbacks, run_node
from cdp_bridge.auth import Refusals, episode_refusal_kind, node_auth, tag_of
from cdp_bridge.health import Health
from cdp_bridge.names import (DENSITY_STATS_TOPIC, EPISODES_TOPIC, REFIT_DENSITY_SERVICE,
                              REPLAY_STATS_TOPIC, SAMPLE_BATCH_SERVICE, TASK_TOPIC,
                              UPDATE_PRIORITIES_SERVICE)
from cdp_bridge.task import TaskListener

from .store import EpisodeStore


class ReplayNode(Node):
    def __init__(self):
        super().__init__("replay_node")
        check_params_files(self)
        self.shared = declare_config(self, SharedConfig)
        self.node_config = declare_config(self, ReplayNodeConfig)
        self.config = declare_config(self, ReplayConfig)
        self.identity = declare_config(self, RunIdentityConfig)
        method = sampler_class(self.config.replay_method)  # ValueError with the reason
        self.method_settings = (declare_config(self, method.settings, METHOD_SETTINGS_PREFIX)
                                if method.settings is not None else None)
        self.auth = node_auth(self, self.identity.run_key_file)
        self.refusals = Refusals(self.get_logger())
        self.rejections = Refusals(self.get_logger())  # the run's own, but not taken
        # Requests fresh by time and nonce: none made before this process started is taken.
        self.requests = RequestWindow(time.time_ns(), self.node_config.request_window_s,
                                      self.node_config.max_clock_skew_s)
        self.nonce_lock = threading.Lock()
        self.store: EpisodeStore | None = None
        # serve()'s (not `executor`: rclpy's Node has that property, a weak reference)
        self.main_executor: MultiThreadedExecutor | None = None
        self.last_rejection = ""
        # In the episode callback's group: a stuck episode callback silences it too.
        self.health = Health(self, self.health_report)
        self.tasks = TaskListener(self, self.shared.env_id, self.identity.senders(),
                                  self.auth, self.refusals)

    def prepare(self) -> None:
        """Wait for the task (spinning this node alone), fill the store (a resume, bags to
        preload), then take episodes and serve."""
        task = self.tasks.wait(self.health.beat)
        self.spec = task.episode
        c = self.node_config
        self.store = EpisodeStore(c, self.config, self.shared, self.method_settings, task,
                                  self.identity.senders(), self.auth, self.get_logger(),
                                  self.health.beat, (self.resolve_topic_name(EPISODES_TOPIC),
                                                     self.resolve_topic_name(TASK_TOPIC)))
        if bag_paths(self.shared.preload):
            self.store.preload(bag_paths(self.shared.preload))
        # Sampling and the epoch refit in separate groups: a long refit never blocks sampling.
        self.create_subscription(Episode, EPISODES_TOPIC, self.on_episode,
                                 EPISODE_SUBSCRIPTION_QOS)
        for srv_type, name, handler in ((SampleBatch, SAMPLE_BATCH_SERVICE, self.sample),
                                        (RefitDensity, REFIT_DENSITY_SERVICE, self.refit),
                                        (UpdatePriorities, UPDATE_PRIORITIES_SERVICE,
                                         self.update_priorities)):
            self.create_service(srv_type, name, self.served(f"the {name} request", handler),
                                callback_group=MutuallyExclusiveCallbackGroup())
        self.stats_pub = self.create_publisher(ReplayStats, REPLAY_STATS_TOPIC, REPORT_QOS)
        self.density_pub = self.create_publisher(DensityStats, DENSITY_STATS_TOPIC, REPORT_QOS)
        self.create_timer(c.stats_period_s, self.publish_stats)
        cfg, her = self.config, self.store.memory.her
        self.get_logger().info(
            f"{self.shared.env_id}: capacity {self.store.memory.occupancy().capacity_episodes} episodes "
            f"({cfg.capacity_transitions} transitions), method {cfg.replay_method}"
            f"{f' ({self.method_settings})' if self.method_settings is not None else ''}, "
            f"strategy {her.replay_strategy}, replay_k {her.replay_k}")

    def reject(self, what: str, sender: str, reason: str, kind: str = "") -> None:
        self.last_rejection = f"{what} from {sender!r}: {reason}"
        self.rejections.refuse(what, sender, reason, kind=kind)

    def refuse_request(self, what: str, reason: str, response, kind: str = "invalid request"):
        """The learner's request refused: counted, logged, answered success=false with the
        reason and the buffer's size."""
        self.store.rejected_requests += 1
        self.reject(what, "the learner", reason, kind=kind)
        held = self.store.memory.occupancy()
        return fill_refusal(response, reason, held.episodes, held.transitions)

    def foreign(self, what: str, msg, sender: str) -> str:
        """Why msg is not this run's, counted and logged ('' when it is)."""
        problem = self.auth.problem(msg)
        if not problem and self.auth.enabled and hasattr(msg, "nonce"):
            with self.nonce_lock:  # the three services run in separate callback groups
                problem = self.requests.problem(msg.nonce, msg.sent_ns)
        if problem:
            self.refusals.refuse(what, sender, problem, msg.run_id)
        return problem

    def served(self, what: str, handler):
        """A service callback: a request that is not this run's is answered success=false
        with the reason, any other goes to handler; every answer is signed."""
        def callback(request, response):
            problem = self.foreign(what, request, request.run_id or "unsigned")
            if problem:
                response.success, response.message = False, problem
            else:
                response = handler(request, response)
            return self.auth.sign(response, tag_of(request))
        return callback

    def on_episode(self, msg: Episode) -> None:
        if msg.run_id == self.auth.run_id:  # refused by its key alone: no tag check needed
            try:
                self.store.admission.precheck(msg.source, msg.incarnation, msg.sequence)
            except EpisodeRejected as err:
                self.store.rejected += 1
                self.reject(f"episode {msg.sequence}", msg.source, str(err), kind=err.kind)
                return
        if self.foreign(f"episode {msg.sequence}", msg, msg.source):
            return
        if self.tasks.refuses_episodes_of(msg.source):  # logged once, with its TaskSpec
            self.store.rejected += 1
            self.last_rejection = (f"episode {msg.sequence} from {msg.source!r}: "
                                   f"{self.tasks.refused_sources[msg.source]}")
            return
        try:
            episode, note = admit_episode_msg(self.store.admission, msg)
        except EpisodeRejected as err:
            self.store.rejected += 1
            self.reject(f"episode {msg.sequence}", msg.source, str(err),
                        kind=episode_refusal_kind(err))
            return
        if note:
            self.get_logger().warn(note)
        self.store.store(msg, episode)

    def sample(self, request, response):
        her = self.store.memory.her
        differences = her.differences(request.replay_strategy, int(request.replay_k),
                                      "here", "the learner's")
        if differences:
            # Batches relabelled otherwise than the learner's normalizers assume would train
            # it on goals it does not expect: nothing is served until the settings agree.
            reason = (f"the learner's HER settings differ from this replay node's "
                      f"({differences}); start both with the same (scripts/run.sh gives "
                      f"every node the run's)")
            return self.refuse_request("SampleBatch request", reason, response,
                                       kind="settings differ")
        try:
            batch = self.store.memory.sample(int(request.batch_size), max(1, request.n_step))
        except NothingStoredYet as err:
            self.get_logger().info(f"SampleBatch answered 'not yet': {err}",
                                   throttle_duration_sec=5.0)
            response.success, response.message, response.batch_size = False, str(err), 0
            response.episodes_stored = 0
            return response
        except RequestRefused as err:
            return self.refuse_request("SampleBatch request", str(err), response)
        return fill_sample_response(response, self.spec, batch, self.store.memory.occupancy().episodes)

    def update_priorities(self, request, response):
        try:
            response.updated = self.store.memory.update_priorities(
                np.frombuffer(request.trajectory_indices, np.uint32)
                if len(request.trajectory_indices) else np.zeros(0, np.uint32),
                np.frombuffer(request.time_indices, np.uint32)
                if len(request.time_indices) else np.zeros(0, np.uint32),
                read_f32(request.td_errors))
            response.success, response.message = True, ""
        except RequestRefused as err:
            return self.refuse_request("UpdatePriorities request", str(err), response)
        return response

    def close(self) -> int:
        """The node's stop; EXIT_DISK_FULL when a full disk kept it from writing all it
        held (the supervisor says so), else 0."""
        # The recording first: a callback still running (a refit) may take seconds, and a
        # write after the close is refused, its episode kept in the episode log.
        written = self.store.close() if self.store is not None else True
        if self.main_executor is not None:
            finish_callbacks(self.main_executor)
        self.destroy_node()
        return 0 if written else EXIT_DISK_FULL

    def health_report(self):
        self.health.beat()  # the executor runs: this node's loop is its executor
        self.refusals.tick()
        self.rejections.tick()
        if self.store is None:
            return ("ok", f"waiting for a TaskSpec of {self.tasks.task_id}",
                    {"refused_not_this_run": self.refusals.count})
        faults = self.store.write_faults()
        return ("warn" if faults else "ok", self.store.doing(), {**self.store.counts(),
                              WRITE_FAULT_KEY: "; ".join(faults),
                              "refused_not_this_run": self.refusals.count,
                              **self.store.admission.health.report(),
                              "last_rejection": self.last_rejection,
                              "last_refusal": self.refusals.last})

    def refit(self, request, response):
        epoch = int(request.epoch)
        try:
            report = self.store.refit(epoch)
        except (RequestRefused, ValueError) as err:
            return self.refuse_request("RefitDensity request", str(err), response)
        response.success, response.message = report.success, report.message
        if not report.success:
            self.reject("RefitDensity request", "the learner", report.message, kind="invalid request")
        fill_from_report(response, report)
        if report.fitted:
            self.get_logger().info(report.message)
            self.density_pub.publish(fill_from_report(DensityStats(epoch=epoch), report))
        self.publish_stats()
        return response

    def publish_stats(self) -> None:
        self.stats_pub.publish(ReplayStats(
            **self.store.counts(), refused_not_this_run=self.refusals.count,
            replay_method=self.config.replay_method, last_rejection=self.last_rejection,
            last_refusal=self.refusals.last))


def serve(node: ReplayNode) -> None:
    try:
        node.prepare()
    except CheckpointMismatch as err:  # resume with a buffer of another run: say why
        node.get_logger().fatal(str(err))
        raise SystemExit(1) from None
    node.main_executor = MultiThreadedExecutor(num_threads=4)
    node.main_executor.add_node(node)
    while True:  # short waits: a signal's KeyboardInterrupt lands between them
        node.main_executor.spin_once(timeout_sec=0.25)


def main(args=None):
    return run_node(args, ReplayNode, serve, ReplayNode.close)


if __name__ == "__main__":
    main()
