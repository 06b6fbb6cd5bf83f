"""Replay node: stores episodes from any number of env nodes and serves SampleBatch/RefitDensity.

Every episode and request is validated: a bad one is logged with its reason, counted in the
ReplayStats, answered with success=false, and never touches the buffer.
"""
from __future__ import annotations

import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node

from cdp_core.envs import make_env, spec_of
from cdp_core.episode import EpisodeRejected
from cdp_core.replay import ReplayConfig, ReplayMemory, RequestRefused
from cdp_core.rewards import GoalReward
from cdp_msgs.msg import Episode, ReplayStats
from cdp_msgs.srv import RefitDensity, SampleBatch
from cdp_tools.convert import EPISODE_QOS, REPORT_QOS, episode_from_msg, f32, u32
from cdp_tools.nodeutil import declare, shutdown_quietly


class ReplayNode(Node):
    def __init__(self):
        super().__init__("replay_node")
        env_id = declare(self, "env_id", "FetchReach-v4", "Gymnasium id of the task stored here")
        config = ReplayConfig(
            replay_method=declare(self, "replay_method", ReplayConfig.replay_method,
                                  "Trajectory prioritization: uniform"),
            replay_strategy=declare(self, "replay_strategy", ReplayConfig.replay_strategy,
                                    "HER goal relabelling: future, or none (plain DDPG)"),
            replay_k=declare(self, "replay_k", ReplayConfig.replay_k,
                             "HER ratio: relabelled transitions per original one"),
            capacity_transitions=declare(self, "capacity_transitions",
                                         ReplayConfig.capacity_transitions,
                                         "Buffer capacity in transitions (whole episodes kept)"),
            max_batch_size=declare(self, "max_batch_size", ReplayConfig.max_batch_size,
                                   "Largest SampleBatch request served"),
            seed=declare(self, "seed", 0, "Seed of the sampler"),
        )
        stats_period = declare(self, "stats_period_s", 5.0, "Period of ReplayStats messages")
        env = make_env(env_id)
        self.spec = spec_of(env, env_id)
        self.memory = ReplayMemory(self.spec, GoalReward.from_env(env), config)
        env.close()
        self.accepted = 0
        self.rejected = 0
        self.rejected_requests = 0
        self.last_rejection = ""
        self.last_sequence: dict[str, int] = {}

        # Sampling and the epoch refit in separate groups: a long refit never blocks sampling.
        self.create_subscription(Episode, declare(self, "episodes_topic", "episodes",
                                                  "Topic of incoming episodes"),
                                 self.on_episode, EPISODE_QOS)
        self.create_service(SampleBatch, "sample_batch", self.on_sample,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.create_service(RefitDensity, "refit_density", self.on_refit,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.stats_pub = self.create_publisher(ReplayStats, "replay_stats", REPORT_QOS)
        self.create_timer(stats_period, self.publish_stats)
        self.get_logger().info(
            f"{env_id}: capacity {self.memory.buffer.capacity} episodes "
            f"({config.capacity_transitions} transitions), method {config.replay_method}, "
            f"strategy {config.replay_strategy}, replay_k {config.replay_k}")

    def reject(self, what: str, reason: str) -> None:
        self.last_rejection = f"{what}: {reason}"
        self.get_logger().warn(f"rejected {what}: {reason}")

    def on_episode(self, msg: Episode) -> None:
        try:
            episode = episode_from_msg(msg, self.spec)
        except EpisodeRejected as err:
            self.rejected += 1
            self.reject(f"episode {msg.sequence} from {msg.source!r}", str(err))
            return
        previous = self.last_sequence.get(msg.source)
        if previous is not None and msg.sequence != previous + 1:
            self.get_logger().warn(
                f"episode sequence from {msg.source!r} jumped from {previous} to {msg.sequence}")
        self.last_sequence[msg.source] = msg.sequence
        self.memory.add_episode(episode)
        self.accepted += 1

    def on_sample(self, request, response):
        response.obs_dim, response.goal_dim = self.spec.obs_dim, self.spec.goal_dim
        response.action_dim = self.spec.action_dim
        response.episodes_stored = self.accepted
        try:
            batch = self.memory.sample(int(request.batch_size))
        except RequestRefused as err:
            self.rejected_requests += 1
            self.reject("SampleBatch request", str(err))
            response.success, response.message, response.batch_size = False, str(err), 0
            return response
        response.success, response.message = True, ""
        response.batch_size = len(batch.r)
        response.o, response.g, response.u = f32(batch.o), f32(batch.g), f32(batch.u)
        response.o2, response.r = f32(batch.o2), f32(batch.r)
        response.trajectory_indices, response.time_indices = u32(batch.slots), u32(batch.t)
        if batch.weights is not None:
            response.weights = f32(batch.weights)
        return response

    def on_refit(self, request, response):
        try:
            report = self.memory.refit(int(request.epoch))
        except RequestRefused as err:
            self.rejected_requests += 1
            self.reject("RefitDensity request", str(err))
            response.success, response.message = False, str(err)
            response.stored_episodes = self.memory.buffer.size
            response.stored_transitions = self.memory.buffer.transitions
            return response
        response.success, response.message = True, report.message
        response.stored_episodes, response.stored_transitions = (report.stored_episodes,
                                                                 report.stored_transitions)
        response.fit_time_s, response.fit_iterations = report.fit_time_s, report.fit_iterations
        response.converged, response.effective_components = (report.converged,
                                                             report.effective_components)
        response.fit_samples = report.fit_samples
        self.publish_stats()
        return response

    def publish_stats(self) -> None:
        b = self.memory.buffer
        self.stats_pub.publish(ReplayStats(
            stored_episodes=b.size, stored_transitions=b.transitions,
            capacity_transitions=b.capacity * self.spec.horizon,
            accepted_episodes=self.accepted, rejected_episodes=self.rejected,
            rejected_requests=self.rejected_requests,
            batches_served=self.memory.batches_served,
            replay_method=self.memory.config.replay_method,
            last_rejection=self.last_rejection))


def main(args=None):
    rclpy.init(args=args)
    node = None
    try:
        node = ReplayNode()
        executor = MultiThreadedExecutor(num_threads=3)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        shutdown_quietly()


if __name__ == "__main__":
    main()
