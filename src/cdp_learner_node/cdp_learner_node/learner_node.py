"""Learner node: cdp_core.trainer.Trainer on ROS topics and services.

Three parts, one per role the training loop is wired to: the EpisodeInbox (episodes from the
`episodes` topic, admitted by the replay node's rules), the ReplayClient (batches from the
replay node's `sample_batch`, PER priorities to `update_priorities`, the epoch refit to
`refit_density`) and the PolicyOutlet (policies out on `policy`, test results in on
`test_results`, epoch figures out on `epoch_stats`). The task comes from the env nodes'
TaskSpec announcements (cdp_bridge.task), so the learner needs no simulator; the constructor
returns at once and run() waits for it. With the run's key (run_key_file) every message and
request out is signed and every one in checked (cdp_bridge.auth): what is not this run's is
refused, counted and logged.
"""
from __future__ import annotations

import os

# Before torch (OpenMP) loads: idle OpenMP threads sleep instead of spinning, so that a second
# torch thread takes only the core time the env nodes leave free. Measured side by side
# (bench/bench_stack.py): 2 threads with spinning waits gain 1.19x, with passive waits 1.46x.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses
from dataclasses import dataclass
from typing import Callable

import rclpy
from rclpy.node import Node

from cdp_core.config import (AgentConfig, LearnerNodeConfig, RunIdentityConfig, SharedConfig,
                             TrainerConfig, bag_paths)
from cdp_core.episode import EpisodeArrays
from cdp_core.freshness import next_incarnation
from cdp_core.her import HerSettings
from cdp_core.stack import EXIT_UNSAVED, WRITE_FAULT_KEY
from cdp_core.trainer import Trainer
from cdp_msgs.msg import Episode
from diagnostic_msgs.msg import DiagnosticArray
from cdp_bridge.auth import MessageAuth, Refusals, node_auth
from cdp_bridge.bag import preload_episodes
from cdp_bridge.convert import EPISODE_SUBSCRIPTION_QOS
from cdp_bridge.health import DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, Health
from cdp_bridge.names import EPISODES_TOPIC
from cdp_bridge.nodeutil import BackgroundSpin, check_params_files, declare_config, run_node
from cdp_bridge.task import TaskListener

from .inbox import ADMISSION_FILE, EpisodeInbox
from .outlet import PolicyOutlet
from .replay_client import ReplayClient

# Preloaded episodes reach the normalizers in groups this size: bounded memory per update,
# statistics as if they had come in cycles.
PRELOAD_NORMALIZER_CHUNK = 256


class Stopped(Exception):
    """rclpy was shut down (Ctrl-C, SIGTERM) while the training thread waited."""


class ResultsUnsaved(Exception):
    """Training finished, but a full disk kept its checkpoint or CSV from being written
    within final_write_wait_s: the node ends with EXIT_UNSAVED and this text."""

    exit_status = EXIT_UNSAVED


@dataclass
class Wiring:
    """What the learner's parts share of their node."""

    node: Node
    auth: MessageAuth
    refusals: Refusals  # messages that are not this run's
    rejections: Refusals  # the run's own, but not taken
    tasks: TaskListener
    health: Health
    doing: Callable[[str], None]  # what the node is doing now (its health report says)

    @property
    def log(self):
        return self.node.get_logger()

    @staticmethod
    def check_running() -> None:
        if not rclpy.ok():
            raise Stopped()


class LearnerNode(Node):
    def __init__(self):
        super().__init__("learner_node")
        check_params_files(self)
        self.shared = declare_config(self, SharedConfig)
        self.config = declare_config(self, TrainerConfig)
        # max_action is the task's (its TaskSpec's max_abs_action), not a knob.
        self.agent_config = declare_config(self, AgentConfig, skip=("max_action",))
        self.node_config = declare_config(self, LearnerNodeConfig)
        self.identity = declare_config(self, RunIdentityConfig)
        self.doing = f"waiting for a TaskSpec of {self.shared.env_id}"
        self.trainer = self.inbox = self.replay = self.outlet = self.spin = None
        auth = node_auth(self, self.identity.run_key_file)
        refusals = Refusals(self.get_logger())
        health = Health(self, self.health_report)
        self.wiring = Wiring(self, auth, refusals, Refusals(self.get_logger()),
                             TaskListener(self, self.shared.env_id, self.identity.senders(),
                                          auth, refusals),
                             health, self.set_doing)

    def set_doing(self, what: str) -> None:
        self.doing = what

    def health_report(self):
        w = self.wiring
        w.refusals.tick()
        w.rejections.tick()
        t = self.trainer
        if t is None:
            return ("ok", self.doing, {"refused_not_this_run": w.refusals.count})
        # A checkpoint behind the training (its writes fail: a full disk) is a warning: a
        # resume now would roll the run back to the epoch latest.pt holds.
        behind = t.checkpoint_behind is not None
        faults = t.write_faults() + self.inbox.write_faults()
        return ("warn" if faults else "ok",
                f"{self.doing}; checkpoint behind" if behind else self.doing,
                {"epoch": t.epoch, "checkpoint": t.checkpoint_report(),
                 WRITE_FAULT_KEY: "; ".join(faults),
                 "policy_version": t.version, **self.inbox.counters(),
                 "updates": t.totals["updates"],
                 "refused_not_this_run": w.refusals.count,
                 "refused_of_this_run": w.rejections.count,
                 "replay_episodes_stored": self.replay.episodes_stored})

    def build(self, task) -> None:
        """The parts and the trainer for the served task, and their topics and services."""
        w, config, spec = self.wiring, self.config, task.episode
        run_dir = os.path.abspath(config.run_dir)
        self.inbox = EpisodeInbox(
            w, spec, self.identity.senders(), self.shared.outlier_threshold,
            self.node_config.lost_episode_wait_s,
            os.path.join(run_dir, "checkpoints", ADMISSION_FILE), lambda: self.trainer.version)
        self.replay = ReplayClient(w, spec, HerSettings.of(self.shared),
                                   self.node_config.service_timeout_s)
        self.outlet = PolicyOutlet(
            w, next_incarnation(os.path.join(run_dir, "learner.incarnation")),
            self.node_config.test_timeout_s, self.node_config.test_ask_again_s, config.n_epochs,
            lambda epoch: self.trainer.run_left_s(epoch))
        agent_config = dataclasses.replace(self.agent_config, max_action=spec.max_abs_action)
        self.trainer = Trainer(config, agent_config, spec, task.success, episodes=self.inbox,
                               batches=self.replay, outlet=self.outlet, log=self.get_logger(),
                               shared=self.shared)
        if config.resume:
            self.inbox.restore_admission()
        self.create_subscription(Episode, EPISODES_TOPIC, self.inbox.on_episode,
                                 EPISODE_SUBSCRIPTION_QOS)
        self.create_subscription(
            DiagnosticArray, DIAGNOSTICS_TOPIC,
            lambda msg: self.inbox.on_diagnostics(msg, self.get_namespace()), DIAGNOSTICS_QOS)
        self.get_logger().info(self.trainer.describe())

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

        report = preload_episodes(paths, self.inbox.admission, take, self.wiring.health.beat)
        if chunk:
            self.trainer.update_normalizers(chunk)
        for problem in report.unreadable:
            self.get_logger().error(f"preload: {problem}")
        for problem in report.cut:
            self.get_logger().warn(f"preload: {problem}")
        self.get_logger().info(report.summary(paths) + " into the normalizers")

    def prepare(self) -> None:
        """Wait for the task (spinning this node alone), then build and preload."""
        self.build(self.wiring.tasks.wait(self.wiring.health.beat))
        self.doing = "starting"
        if bag_paths(self.shared.preload):
            self.preload(bag_paths(self.shared.preload))

    def run(self) -> None:
        """prepare(), then train with the node spun in the background."""
        self.prepare()
        self.spin = BackgroundSpin(self)
        self.replay.wait_for_service()
        self.trainer.run()
        self.doing = "training finished; writing its results"
        if not self.trainer.finish_writes(self.node_config.final_write_wait_s,
                                          self.wiring.health.beat):
            raise ResultsUnsaved(
                f"training finished, but its results are not all written after "
                f"{self.node_config.final_write_wait_s:.0f} s: "
                f"{'; '.join(self.trainer.write_faults())}")
        self.inbox.retry_admission()

    def close(self) -> None:
        if self.spin is not None:
            self.spin.stop()
        if self.trainer is not None:
            self.trainer.close()
        self.destroy_node()


def main(args=None):
    return run_node(args, LearnerNode, LearnerNode.run, LearnerNode.close,
                    stop_quietly=(Stopped,), failure="learner failed")


if __name__ == "__main__":
    raise SystemExit(main())
