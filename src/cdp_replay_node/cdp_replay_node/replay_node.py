"""Replay node: stores episodes from any number of env nodes and serves SampleBatch/RefitDensity.

Its task comes from the env nodes' TaskSpec announcements (cdp_bridge.task): it needs no
simulator. It starts serving once a spec under the run's env_id arrives from one of the run's
senders; a sender that announces another spec is refused, and so are its episodes.

Every episode and request is validated: a bad one is logged with its reason, counted in the
ReplayStats, answered with success=false, and never touches the buffer. With the run's key
(run_key_file), one that is not this run's (another run's, forged, altered, unsigned) is
refused before anything else is looked at, and every answer is signed.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node

from cdp_core.episode import EpisodeAdmission, EpisodeRejected
from cdp_core.episode_log import EpisodeLog
from cdp_core.freshness import RequestWindow
from cdp_core.her import HerSettings
from cdp_core.source_health import SourceHealth
from cdp_core.config import (METHOD_SETTINGS_PREFIX, ReplayConfig, ReplayNodeConfig,
                             RunIdentityConfig, bag_paths)
from cdp_core.samplers import sampler_class
from cdp_core.replay import (CheckpointMismatch, NothingStoredYet, ReplayMemory,
                             RequestRefused, recover_with_filter)
from cdp_msgs.msg import DensityStats, Episode, ReplayStats
from cdp_msgs.srv import RefitDensity, SampleBatch, UpdatePriorities
from cdp_bridge.convert import (EPISODE_SUBSCRIPTION_QOS, REPORT_QOS, admit_episode_msg,
                               fill_episode_msg, fill_sample_response, read_f32)
from cdp_bridge.nodeutil import (check_params_files, declare_config, ignore_further_interrupts,
                                 limit_blas_threads, shutdown_quietly)
from cdp_bridge.auth import Refusals, episode_refusal_kind, node_auth, tag_of
from cdp_bridge.health import Health
from cdp_bridge.names import (DENSITY_STATS_TOPIC, EPISODES_TOPIC, REFIT_DENSITY_SERVICE,
                              REPLAY_STATS_TOPIC, SAMPLE_BATCH_SERVICE, TASK_TOPIC,
                              UPDATE_PRIORITIES_SERVICE)
from cdp_bridge.task import TaskListener
from cdp_bridge.bag import (PRELOAD_SOURCE_PREFIX, EpisodeRecorder, preload_episodes,
                            recorded_keys, run_bags)


class ReplayNode(Node):
    def __init__(self):
        super().__init__("replay_node")
        check_params_files(self)
        node_config = declare_config(self, ReplayNodeConfig)
        config = declare_config(self, ReplayConfig)
        identity = declare_config(self, RunIdentityConfig)
        method = sampler_class(config.replay_method)  # ValueError with the reason
        method_settings = (declare_config(self, method.settings, METHOD_SETTINGS_PREFIX)
                           if method.settings is not None else None)
        self.auth = node_auth(self, identity.run_key_file)
        self.refusals = Refusals(self.get_logger())
        self.rejections = Refusals(self.get_logger())  # the run's own, but not taken
        # Requests fresh by time and nonce: none made before this process started is taken.
        self.requests = RequestWindow(time.time_ns(), node_config.request_window_s,
                                      node_config.max_clock_skew_s)
        self.nonce_lock = threading.Lock()
        self.checkpoint_path = node_config.checkpoint_path
        self.max_epoch = node_config.max_epoch
        env_id = node_config.env_id
        self.memory = None
        # In the episode callback's group: a stuck episode callback silences it too.
        self.health = Health(self, self.health_report)
        self.tasks = TaskListener(self, env_id, identity.senders(), self.auth, self.refusals)
        self.task = self.tasks.wait(self.health.beat)
        self.spec = self.task.episode
        self.memory = ReplayMemory(self.spec, self.task.success, config, method_settings)
        self.her = HerSettings.of(config)
        if self.checkpoint_path:
            # A fresh run replays nothing of an earlier one.
            self.memory.attach_log(EpisodeLog(self.checkpoint_path + ".episodes", self.spec,
                                              fresh=not node_config.resume))
        self.admission = EpisodeAdmission(
            self.spec, identity.senders(),
            SourceHealth(self.spec, node_config.outlier_threshold, self.get_logger().warn))
        self.recorder = None
        if node_config.record_path:
            self.recorder = EpisodeRecorder(node_config.record_path,
                                            node_config.record_split_mb << 20,
                                            self.resolve_topic_name(EPISODES_TOPIC),
                                            self.task, self.resolve_topic_name(TASK_TOPIC))
            self.get_logger().info(f"recording accepted episodes to {self.recorder.path}")
        # Counted over the whole run, across restarts (the snapshot keeps them, the episode
        # log what came after it): accepted + preloaded = every episode ever stored.
        self.accepted = 0
        self.preloaded = 0
        self.rejected = 0
        self.rejected_requests = 0
        self.last_rejection = ""
        if node_config.resume:
            self.restore()
            if self.recorder is not None and self.memory.log is not None:
                self.record_restored(node_config.record_path)
        if bag_paths(node_config.preload):
            self.preload(bag_paths(node_config.preload))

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
        self.create_timer(node_config.stats_period_s, self.publish_stats)
        self.refitting_since: float | None = None
        self.get_logger().info(
            f"{env_id}: capacity {self.memory.occupancy().capacity_episodes} episodes "
            f"({config.capacity_transitions} transitions), method {config.replay_method}"
            f"{f' ({method_settings})' if method_settings is not None else ''}, "
            f"strategy {config.replay_strategy}, replay_k {config.replay_k}")

    def restore(self) -> None:
        """Resume (a resumed run, or a restart after a crash): the last epoch snapshot and
        the episode log's episodes stored after it, i.e. every episode accepted before.
        CDP refits on the restored buffer in the background (sampling is uniform for those
        seconds) since the fitted model is not saved."""
        path = self.checkpoint_path
        if not path:
            self.get_logger().warn("resume: no checkpoint_path; starting with an empty buffer")
            return
        # A mismatch (CheckpointMismatch) stops the node.
        meta, logged = recover_with_filter(self.memory, self.admission, path)
        counters = (meta or {}).get("extra", {}).get("counters", {})
        self.accepted = int(counters.get("accepted", 0))
        self.preloaded = int(counters.get("preloaded", 0))
        self.rejected = int(counters.get("rejected", 0))
        self.rejected_requests = int(counters.get("rejected_requests", 0))
        after = int(meta["stored_total"]) if meta is not None else 0
        # Stored by the node before this one, after its snapshot; each once (a recovery
        # logs again what it replays, and the older segment stays until the next snapshot).
        since_snapshot = {index: source for index, source, _, _ in self.memory.log.keys()
                          if index >= after}
        for source in since_snapshot.values():
            if source.startswith(PRELOAD_SOURCE_PREFIX):
                self.preloaded += 1
            else:
                self.accepted += 1
        if meta is not None:
            self.get_logger().info(f"resume: {meta['size']} episodes from {path} "
                                   f"(saved at epoch {meta['epoch']})")
        self.get_logger().info(f"resume: {logged} episodes from the episode log stored after "
                               f"{'it' if meta is not None else 'the start'}; "
                               f"{self.memory.occupancy().episodes} in the buffer")
        if self.memory.fits_model and self.memory.occupancy().episodes:
            epoch = int(meta["epoch"]) if meta is not None else 0
            threading.Thread(target=self.refit_restored, args=(epoch,), daemon=True).start()

    def record_restored(self, record_path: str) -> None:
        """Record what this node holds and its earlier recordings lack: the episodes it
        accepted in the seconds before a crash, in its episode log but after the killed
        bag's last write. An episode leaves the log only once a bag holding it is written
        out (save_checkpoint), so the log covers every held episode no bag has; each is
        recorded once, keyed as it arrived (its policy_version, which the log does not keep,
        is -1)."""
        earlier = [p for p in run_bags(record_path) if p != self.recorder.path]
        in_bags, notes = recorded_keys(earlier)
        for note in notes:
            self.get_logger().warn(f"recording: {note}")
        keys = {index: (source, incarnation, sequence)
                for index, source, incarnation, sequence in self.memory.log.keys()}
        missing = 0
        for index, episode in self.memory.log.records():
            key = keys.get(index)
            if key is None or key[0].startswith(PRELOAD_SOURCE_PREFIX) or key in in_bags:
                continue
            msg = fill_episode_msg(Episode(), self.spec, episode, key[0], key[2], -1, key[1])
            self.recorder.write(self.auth.sign(msg))
            in_bags.add(key)
            missing += 1
        self.recorder.bag.flush()
        self.get_logger().info(
            f"recording: {len(in_bags) - missing} episodes in the earlier bags "
            f"({', '.join(earlier) or 'none'}); {missing} held episodes they lacked recorded "
            f"into {self.recorder.path}")

    def preload(self, paths: list[str]) -> None:
        """The bags' episodes into the buffer (and its episode log, so a restart recovers
        them and does not take them twice)."""
        started = time.monotonic()
        report = preload_episodes(paths, self.admission,
                                  lambda episode, key: self.memory.add_episode(episode, key),
                                  self.health.beat)
        self.preloaded += report.taken
        for problem in report.unreadable:
            self.get_logger().error(f"preload: {problem}")
        for problem in report.cut:
            self.get_logger().warn(f"preload: {problem}")
        self.get_logger().info(f"{report.summary(paths)}; {self.memory.occupancy().episodes} in the "
                               f"buffer ({time.monotonic() - started:.1f} s)")
        if report.taken and self.memory.fits_model:  # CDP from the first batch on
            threading.Thread(target=self.refit_restored, args=(0, "preload"),
                             daemon=True).start()

    def refit_restored(self, epoch: int, why: str = "resume") -> None:
        """A refit in the background of a buffer that starts full (resumed or preloaded)."""
        try:
            self.get_logger().info(f"{why}: {self.memory.refit(epoch).message}")
        except (RequestRefused, ValueError) as err:
            self.get_logger().warn(f"{why}: refit of the buffer failed: {err}")

    def counters(self) -> dict:
        """The run's counts so far, kept in each snapshot."""
        return {"accepted": self.accepted, "preloaded": self.preloaded,
                "rejected": self.rejected, "rejected_requests": self.rejected_requests}

    def flush_recording(self) -> None:
        """Write the recording's chunk in progress and its metadata out; OSError when the
        disk refuses (the episode log then keeps what the bag lacks)."""
        if self.recorder is not None:
            self.recorder.bag.flush()

    def save_checkpoint(self, epoch: int) -> None:
        if not self.checkpoint_path:
            try:
                self.flush_recording()  # a kill loses none of this epoch's episodes
            except OSError as err:
                self.get_logger().error(f"could not write the recording out: {err}")
            return
        try:
            # The recording is written out after the snapshot and before the episode-log
            # segments the snapshot covers are deleted: every held episode is in a bag on
            # disk or in the log (record_restored after a crash).
            n = self.memory.save(self.checkpoint_path, epoch,
                                 lambda: {"admission": self.admission.state(),
                                          "counters": self.counters()},
                                 before_drop=self.flush_recording)
            self.get_logger().info(f"epoch {epoch}: saved {n} episodes to {self.checkpoint_path}")
        except OSError as err:  # a full disk must not stop training
            self.get_logger().error(f"could not save the replay checkpoint or write the "
                                    f"recording out: {err}")

    def reject(self, what: str, sender: str, reason: str, kind: str = "") -> None:
        self.last_rejection = f"{what} from {sender!r}: {reason}"
        self.rejections.refuse(what, sender, reason, kind=kind)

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
                self.admission.precheck(msg.source, msg.incarnation, msg.sequence)
            except EpisodeRejected as err:
                self.rejected += 1
                self.reject(f"episode {msg.sequence}", msg.source, str(err), kind=err.kind)
                return
        if self.foreign(f"episode {msg.sequence}", msg, msg.source):
            return
        if self.tasks.refuses_episodes_of(msg.source):  # logged once, with its TaskSpec
            self.rejected += 1
            self.last_rejection = (f"episode {msg.sequence} from {msg.source!r}: "
                                   f"{self.tasks.refused_sources[msg.source]}")
            return
        try:
            episode, note = admit_episode_msg(self.admission, msg)
        except EpisodeRejected as err:
            self.rejected += 1
            self.reject(f"episode {msg.sequence}", msg.source, str(err),
                        kind=episode_refusal_kind(err))
            return
        if note:
            self.get_logger().warn(note)
        try:
            self.memory.add_episode(episode, (msg.source, msg.incarnation, msg.sequence),
                                    on_stored=lambda: self.record(msg))
        except OSError as err:  # stored and served; only its log record is missing
            self.get_logger().error(f"episode {msg.sequence} from {msg.source!r} stored, but "
                                    f"its episode-log record could not be written: {err}",
                                    throttle_duration_sec=30.0)
        self.accepted += 1

    def record(self, msg: Episode) -> None:
        """Into the recording, under the memory's lock (ReplayMemory.add_episode): no
        snapshot holds an episode the recording has not been given."""
        if self.recorder is not None:
            try:
                self.recorder.write(msg)
            except OSError as err:  # a full disk stops the recording, not the training
                self.get_logger().error(f"recording stopped: {err}")
                self.recorder = None

    def sample(self, request, response):
        differences = self.her.differences(request.replay_strategy, int(request.replay_k),
                                           "here", "the learner's")
        if differences:
            # Batches relabelled otherwise than the learner's normalizers assume would train
            # it on goals it does not expect: nothing is served until the settings agree.
            reason = (f"the learner's HER settings differ from this replay node's "
                      f"({differences}); start both with the same (scripts/run.sh gives "
                      f"every node the run's)")
            self.rejected_requests += 1
            self.reject("SampleBatch request", "the learner", reason, kind="settings differ")
            response.success, response.message, response.batch_size = False, reason, 0
            response.episodes_stored = self.memory.occupancy().episodes
            return response
        try:
            batch = self.memory.sample(int(request.batch_size))
        except NothingStoredYet as err:
            self.get_logger().info(f"SampleBatch answered 'not yet': {err}",
                                   throttle_duration_sec=5.0)
            response.success, response.message, response.batch_size = False, str(err), 0
            response.episodes_stored = 0
            return response
        except RequestRefused as err:
            self.rejected_requests += 1
            self.reject("SampleBatch request", "the learner", str(err),
                        kind="invalid request")
            response.success, response.message, response.batch_size = False, str(err), 0
            response.episodes_stored = self.memory.occupancy().episodes
            return response
        return fill_sample_response(response, self.spec, batch, self.memory.occupancy().episodes)

    def update_priorities(self, request, response):
        try:
            response.updated = self.memory.update_priorities(
                np.frombuffer(request.trajectory_indices, np.uint32)
                if len(request.trajectory_indices) else np.zeros(0, np.uint32),
                np.frombuffer(request.time_indices, np.uint32)
                if len(request.time_indices) else np.zeros(0, np.uint32),
                read_f32(request.td_errors))
            response.success, response.message = True, ""
        except RequestRefused as err:
            self.rejected_requests += 1
            self.reject("UpdatePriorities request", "the learner", str(err), kind="invalid request")
            response.success, response.message, response.updated = False, str(err), 0
        return response

    def health_report(self):
        self.health.beat()  # the executor runs: this node's loop is its executor
        self.refusals.tick()
        self.rejections.tick()
        if self.memory is None:
            return ("ok", f"waiting for a TaskSpec of {self.tasks.task_id}",
                    {"refused_not_this_run": self.refusals.count})
        held = self.memory.occupancy()
        doing = (f"refitting the density model ({time.monotonic() - self.refitting_since:.0f} s)"
                 if self.refitting_since is not None else
                 f"serving {held.episodes} episodes" if held.episodes else "waiting for episodes")
        return ("ok", doing, {"stored_episodes": held.episodes,
                              "stored_transitions": held.transitions,
                              "accepted_episodes": self.accepted,
                              "preloaded_episodes": self.preloaded,
                              "rejected_episodes": self.rejected,
                              "rejected_requests": self.rejected_requests,
                              "refused_not_this_run": self.refusals.count,
                              **self.admission.health.report(),
                              "batches_served": held.batches_served,
                              "last_rejection": self.last_rejection,
                              "last_refusal": self.refusals.last})

    def refit_epoch_problem(self, epoch: int) -> str:
        """Why a RefitDensity epoch cannot be the learner's ('' if it can): the learner's
        epochs run from 0 to n_epochs - 1 (max_epoch, from the run's config)."""
        if epoch < 0:
            return f"epoch {epoch} is negative"
        if self.max_epoch >= 0 and epoch > self.max_epoch:
            return f"epoch {epoch} is past the run's last epoch {self.max_epoch}"
        return ""

    def refit(self, request, response):
        epoch = int(request.epoch)
        problem = self.refit_epoch_problem(epoch)
        if problem:
            self.rejected_requests += 1
            self.reject("RefitDensity request", "the learner", problem, kind="invalid request")
            response.success, response.message = False, problem
            held = self.memory.occupancy()
            response.stored_episodes, response.stored_transitions = held.episodes, held.transitions
            return response
        self.save_checkpoint(epoch)
        self.refitting_since = time.monotonic()
        try:
            report = self.memory.refit(epoch)
        except (RequestRefused, ValueError) as err:
            self.rejected_requests += 1
            self.reject("RefitDensity request", "the learner", str(err), kind="invalid request")
            response.success, response.message = False, str(err)
            held = self.memory.occupancy()
            response.stored_episodes, response.stored_transitions = held.episodes, held.transitions
            return response
        finally:
            self.refitting_since = None
        response.success, response.message = report.success, report.message
        if not report.success:
            self.reject("RefitDensity request", "the learner", report.message, kind="invalid request")
        response.stored_episodes, response.stored_transitions = (report.stored_episodes,
                                                                 report.stored_transitions)
        response.fit_time_s, response.fit_iterations = report.fit_time_s, report.fit_iterations
        response.converged, response.effective_components = (report.converged,
                                                             report.effective_components)
        response.fit_samples = report.fit_samples
        if report.fitted:
            self.get_logger().info(report.message)
            self.density_pub.publish(DensityStats(
                epoch=int(request.epoch), fit_time_s=report.fit_time_s,
                fit_iterations=report.fit_iterations, converged=report.converged,
                effective_components=report.effective_components,
                fit_samples=report.fit_samples, stored_episodes=report.stored_episodes,
                lower_bound=report.lower_bound, log_density_min=report.log_density_min,
                log_density_mean=report.log_density_mean,
                log_density_max=report.log_density_max,
                max_probability=report.max_probability,
                effective_trajectories=report.effective_trajectories))
        self.publish_stats()
        return response

    def publish_stats(self) -> None:
        held = self.memory.occupancy()
        self.stats_pub.publish(ReplayStats(
            stored_episodes=held.episodes, stored_transitions=held.transitions,
            capacity_transitions=held.capacity_episodes * self.spec.horizon,
            accepted_episodes=self.accepted, preloaded_episodes=self.preloaded,
            rejected_episodes=self.rejected,
            rejected_requests=self.rejected_requests,
            refused_not_this_run=self.refusals.count,
            batches_served=held.batches_served,
            replay_method=self.memory.config.replay_method,
            last_rejection=self.last_rejection, last_refusal=self.refusals.last))


def main(args=None):
    limit_blas_threads(1)
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = ReplayNode()
        except CheckpointMismatch as err:  # resume with a buffer of another run: say why
            rclpy.logging.get_logger("replay_node").fatal(str(err))
            raise SystemExit(1) from None
        executor = MultiThreadedExecutor(num_threads=4)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():  # not the context invalidated by a signal's shutdown mid-wait
            raise
    finally:
        try:
            ignore_further_interrupts()
        except KeyboardInterrupt:  # the second Ctrl-C landed as the clean-up began
            ignore_further_interrupts()
        if node is not None:
            if node.recorder is not None:
                node.recorder.close()
            node.destroy_node()
        shutdown_quietly()


if __name__ == "__main__":
    main()
