"""Learner node: DDPG+HER training with a fixed update-to-data ratio.

Per cycle: wait until the cycle's episodes have arrived (CycleGate), update the normalizers
from them, run n_batches DDPG updates on batches prefetched from the replay node (the next
request is in flight while the current batch trains), update the targets, publish the policy.
Per epoch: ask the env nodes for test rollouts, call RefitDensity, report (console, CSV,
EpochStats), checkpoint.
"""
from __future__ import annotations

import collections
import math
import os
import threading
import time

import numpy as np
import rclpy
import torch
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from cdp_core.ddpg import DDPGAgent, DDPGConfig
from cdp_core.envs import make_env, spec_of
from cdp_core.episode import EpisodeAdmission, EpisodeRejected
from cdp_core.her import future_probability, sample_transitions
from cdp_core.rewards import GoalReward
from cdp_core.training import (CsvLog, CycleGate, DensityTdCorrelation, EpochRecord,
                                checkpoint_state, save_checkpoint_file)
from cdp_msgs.msg import Episode, EpochStats, PolicyParams, TestResult
from cdp_msgs.srv import RefitDensity, SampleBatch, UpdatePriorities
from cdp_tools.convert import (EPISODE_QOS, POLICY_QOS, REPORT_QOS, admit_episode_msg,
                               batch_from_response, f32, fill_policy_msg, u32)
from cdp_tools.nodeutil import (BackgroundSpin, declare, limit_blas_threads, shutdown_quietly,
                                wait_future)


class Stopped(Exception):
    """rclpy was shut down (Ctrl-C or SIGTERM) while the learner waited."""


class LearnerNode(Node):
    def __init__(self):
        super().__init__("learner_node")
        d = DDPGConfig()
        self.env_id = declare(self, "env_id", "FetchReach-v4", "Gymnasium id of the task")
        self.n_epochs = declare(self, "n_epochs", 50, "Epochs to train (a resumed run counts "
                                "the epochs already done)")
        self.n_cycles = declare(self, "n_cycles", 50, "Training cycles per epoch")
        self.n_batches = declare(self, "n_batches", 40, "DDPG updates per cycle")
        self.batch_size = declare(self, "batch_size", 256, "Transitions per update; scale it with "
                                  "the number of workers (baselines: 256 per MPI worker)")
        self.episodes_per_cycle = declare(
            self, "episodes_per_cycle", 2,
            "New episodes each cycle waits for: (env nodes) x (n_envs each)")
        gamma = declare(self, "gamma", -1.0, "Discount; -1 means 1 - 1/T")
        self.config = DDPGConfig(
            hidden_size=declare(self, "hidden_size", d.hidden_size, "Units per hidden layer"),
            hidden_layers=declare(self, "hidden_layers", d.hidden_layers, "Hidden layers"),
            actor_lr=declare(self, "actor_lr", d.actor_lr, "Adam learning rate of the actor"),
            critic_lr=declare(self, "critic_lr", d.critic_lr, "Adam learning rate of the critic"),
            polyak=declare(self, "polyak", d.polyak, "Target network averaging coefficient"),
            gamma=None if gamma < 0 else gamma,
            action_l2=declare(self, "action_l2", d.action_l2, "Weight of the action L2 penalty"),
            clip_obs=declare(self, "clip_obs", d.clip_obs, "Clip of normalized inputs"),
            norm_eps=declare(self, "norm_eps", d.norm_eps, "Lower bound of normalizer std"),
            clip_return=declare(self, "clip_return", d.clip_return,
                                "Clip critic targets to [-1/(1-gamma), 0]"),
            seed=declare(self, "seed", 0, "Seed of network initialisation and normalizer HER draws"),
        )
        replay_k = declare(self, "replay_k", 4, "HER ratio used when sampling the transitions "
                           "that update the normalizers (match the replay node's)")
        replay_strategy = declare(self, "replay_strategy", "future",
                                  "future or none; as the replay node's")
        torch.set_num_threads(declare(self, "torch_threads", 1, "Threads of torch's CPU ops"))
        self.test_episodes = declare(self, "test_episodes", 10,
                                     "Test episodes (summed over env nodes) behind each epoch's "
                                     "test success")
        self.test_timeout_s = declare(self, "test_timeout_s", 120.0,
                                      "Longest wait for test results at an epoch end")
        self.stop_success = declare(self, "stop_success", -1.0,
                                    "Stop after an epoch whose test success reaches this (-1: off)")
        self.run_dir = os.path.abspath(declare(self, "run_dir", "runs/latest",
                                               "Folder for the CSV and checkpoints"))
        resume = declare(self, "resume", False, "Continue from run_dir/checkpoints/latest.pt")
        self.service_timeout_s = declare(self, "service_timeout_s", 60.0,
                                         "Longest wait for a replay service answer")

        env = make_env(self.env_id)
        self.spec = spec_of(env, self.env_id)
        self.reward_fn = GoalReward.from_env(env)
        env.close()
        self.future_p = future_probability(replay_k) if replay_strategy == "future" else 0.0
        self.rng = np.random.default_rng(self.config.seed)
        self.agent = DDPGAgent(self.spec, self.config)
        self.gate = CycleGate(self.episodes_per_cycle)

        self.lock = threading.Lock()
        self.arrived = threading.Condition(self.lock)
        self.new_episodes: collections.deque = collections.deque()
        self.episodes_received = 0
        self.admission = EpisodeAdmission(self.spec)
        self.test_results: dict[int, list[TestResult]] = collections.defaultdict(list)

        self.version = 0
        self.start_epoch = 0
        self.totals = {"episodes": 0, "env_steps": 0, "updates": 0, "wall_time_s": 0.0}
        self.best_success = -1.0
        self.checkpoint_dir = os.path.join(self.run_dir, "checkpoints")
        if resume:
            self.load_checkpoint(os.path.join(self.checkpoint_dir, "latest.pt"))
        self.csv = CsvLog(os.path.join(self.run_dir, "progress.csv"),
                          self.start_epoch if resume else None)
        self.tensorboard = None
        if declare(self, "tensorboard", True,
                   "Also write each epoch's figures as TensorBoard events in run_dir/tensorboard"):
            from torch.utils.tensorboard import SummaryWriter

            self.tensorboard = SummaryWriter(os.path.join(self.run_dir, "tensorboard"))

        self.policy_pub = self.create_publisher(PolicyParams, "policy", POLICY_QOS)
        self.stats_pub = self.create_publisher(EpochStats, "epoch_stats", REPORT_QOS)
        self.create_subscription(Episode, "episodes", self.on_episode, EPISODE_QOS)
        self.create_subscription(TestResult, "test_results", self.on_test_result, REPORT_QOS)
        self.sample_client = self.create_client(SampleBatch, "sample_batch")
        self.refit_client = self.create_client(RefitDensity, "refit_density")
        self.priority_client = self.create_client(UpdatePriorities, "update_priorities")
        self.pending_batch = None
        self.pending_refit = None
        self.buffer_episodes = 0
        self.last_refit_time_s = 0.0
        self.correlation = DensityTdCorrelation()
        self.get_logger().info(
            f"{self.env_id}: {self.n_epochs} epochs x {self.n_cycles} cycles x {self.n_batches} "
            f"batches of {self.batch_size}, {self.episodes_per_cycle} episodes per cycle, "
            f"gamma {self.agent.gamma:.4f}; results in {self.run_dir}")

    # ---- callbacks (executor thread) -----------------------------------------------------

    def on_episode(self, msg: Episode) -> None:
        try:  # the replay node's rules: what it refuses never reaches the normalizers
            episode, _ = admit_episode_msg(self.admission, msg)
        except EpisodeRejected as err:
            self.get_logger().warn(f"ignored episode {msg.sequence} from {msg.source!r}: {err}")
            return
        with self.lock:
            self.new_episodes.append(episode)
            self.episodes_received += 1
            self.arrived.notify_all()

    def on_test_result(self, msg: TestResult) -> None:
        if msg.episodes == 0 or not 0.0 <= msg.success_rate <= 1.0 or msg.epoch < 0:
            self.get_logger().warn(
                f"ignored TestResult from {msg.source!r}: epoch {msg.epoch}, "
                f"{msg.episodes} episodes, success rate {msg.success_rate}")
            return
        with self.lock:
            self.test_results[msg.epoch].append(msg)
            self.arrived.notify_all()

    # ---- training loop (main thread) -----------------------------------------------------

    def check_running(self) -> None:
        if not rclpy.ok():
            raise Stopped()

    def publish_policy(self, test_epoch: int = -1) -> None:
        self.policy_pub.publish(fill_policy_msg(PolicyParams(), self.agent.snapshot(self.version),
                                                test_epoch))

    def wait_for_cycle(self, cycles_done: int, times: dict) -> None:
        due = self.gate.episodes_due(cycles_done)
        waited_since = start = time.monotonic()
        with self.lock:
            while self.episodes_received < due:
                self.check_running()
                self.arrived.wait(timeout=0.5)
                if time.monotonic() - waited_since > 30:
                    self.get_logger().info(
                        f"waiting for episodes: {self.episodes_received}/{due} arrived "
                        "(are the env nodes running?)")
                    waited_since = time.monotonic()
            episodes = list(self.new_episodes)
            self.new_episodes.clear()
        times["wait_episodes_s"] += time.monotonic() - start
        if episodes:
            self.update_normalizers(episodes)
            self.totals["episodes"] += len(episodes)
            self.totals["env_steps"] += len(episodes) * self.spec.horizon

    def update_normalizers(self, episodes) -> None:
        """As baselines: normalizer statistics from HER-relabelled transitions of new episodes."""
        o = np.stack([e.observations for e in episodes])
        ag = np.stack([e.achieved_goals for e in episodes])
        g = np.stack([e.desired_goals for e in episodes])
        u = np.stack([e.actions for e in episodes])
        n = len(episodes) * self.spec.horizon
        slots = self.rng.integers(0, len(episodes), n)
        t = self.rng.integers(0, self.spec.horizon, n)
        tr = sample_transitions(o, ag, g, u, slots, t, self.future_p, self.reward_fn, self.rng)
        self.agent.update_normalizers(tr["o"], tr["g"])

    def request_batch(self):
        return self.sample_client.call_async(SampleBatch.Request(batch_size=self.batch_size))

    def next_batch(self, times: dict):
        """The prefetched batch; the request for the following one goes out first."""
        start = time.monotonic()
        try:
            return self._next_batch()
        finally:
            times["wait_batches_s"] += time.monotonic() - start

    def _next_batch(self):
        while True:
            future = self.pending_batch or self.request_batch()
            self.pending_batch = self.request_batch()
            if not wait_future(future, self.service_timeout_s):
                self.check_running()
                raise RuntimeError(f"no SampleBatch answer within {self.service_timeout_s} s")
            response = future.result()
            try:
                if not response.success:
                    raise ValueError(response.message)
                batch = batch_from_response(response, self.spec)
                self.buffer_episodes = int(response.episodes_stored)
                return batch
            except ValueError as err:
                # The replay node may not have stored the episodes this learner has seen yet.
                self.get_logger().warn(f"SampleBatch unusable: {err}; retrying",
                                       throttle_duration_sec=5.0)
            self.check_running()
            time.sleep(0.05)

    def train_cycle(self, sums: dict, times: dict) -> None:
        for _ in range(self.n_batches):
            batch = self.next_batch(times)
            start = time.monotonic()
            info = self.agent.update(batch.o, batch.g, batch.u, batch.o2, batch.r, batch.weights)
            sums["critic"] += info.critic_loss
            sums["actor"] += info.actor_loss
            sums["q"] += info.mean_q
            sums["weight"] += info.mean_weight
            sums["n"] += 1
            times["train_s"] += time.monotonic() - start
            if batch.weights is not None:  # PER: new priorities from this update's TD errors
                self.send_priorities(batch, info.td_errors)
            if batch.complementary is not None:
                self.correlation.add(batch.slots, info.td_errors, batch.complementary)
        self.agent.update_target()
        self.totals["updates"] += self.n_batches

    def send_priorities(self, batch, td_errors: np.ndarray) -> None:
        request = UpdatePriorities.Request(trajectory_indices=u32(batch.slots),
                                           time_indices=u32(batch.t), td_errors=f32(td_errors))
        self.priority_client.call_async(request).add_done_callback(self.on_priorities_done)

    def on_priorities_done(self, future) -> None:
        response = future.result()
        if response is not None and not response.success:
            self.get_logger().warn(f"UpdatePriorities refused: {response.message}",
                                   throttle_duration_sec=10.0)

    def collect_test_results(self, epoch: int) -> tuple[float, int]:
        deadline = time.monotonic() + self.test_timeout_s
        with self.lock:
            while sum(r.episodes for r in self.test_results[epoch]) < self.test_episodes:
                self.check_running()
                if time.monotonic() > deadline:
                    self.get_logger().warn(f"epoch {epoch}: test results incomplete after "
                                           f"{self.test_timeout_s} s")
                    break
                self.arrived.wait(timeout=0.5)
            results = self.test_results.pop(epoch, [])
        episodes = sum(r.episodes for r in results)
        if episodes == 0:
            return math.nan, 0
        return sum(r.success_rate * r.episodes for r in results) / episodes, episodes

    def request_refit(self, epoch: int) -> None:
        """Start the end-of-epoch density refit without waiting for it: the replay node fits
        beside sampling and swaps the new priorities in when done, so training goes on."""
        self.collect_refit()
        if self.pending_refit is not None:
            self.get_logger().warn(f"epoch {epoch}: the previous refit is still running; "
                                   "skipping this one")
            return
        if not self.refit_client.wait_for_service(timeout_sec=self.service_timeout_s):
            raise RuntimeError("refit_density service not available")
        self.pending_refit = self.refit_client.call_async(RefitDensity.Request(epoch=epoch))

    def collect_refit(self) -> None:
        future = self.pending_refit
        if future is None or not future.done():
            return
        self.pending_refit = None
        response = future.result()
        if response is None or not response.success:
            self.get_logger().warn(f"RefitDensity failed: {getattr(response, 'message', '')}")
            return
        self.last_refit_time_s = float(response.fit_time_s)
        if response.fit_samples:
            self.get_logger().info(
                f"density refit: {response.fit_samples} trajectories, {response.fit_time_s:.2f} s, "
                f"{response.fit_iterations} iterations, {response.effective_components} "
                f"effective components{'' if response.converged else ', not converged'}")

    def run(self) -> None:
        self.get_logger().info("waiting for the replay node's sample_batch service")
        while not self.sample_client.wait_for_service(timeout_sec=1.0):
            self.check_running()
        self.publish_policy()
        cycles_done = 0
        run_start = time.monotonic() - self.totals["wall_time_s"]
        for epoch in range(self.start_epoch, self.n_epochs):
            epoch_start = time.monotonic()
            sums = {"critic": 0.0, "actor": 0.0, "q": 0.0, "weight": 0.0, "n": 0}
            times = {"wait_episodes_s": 0.0, "wait_batches_s": 0.0, "train_s": 0.0}
            for cycle in range(self.n_cycles):
                self.wait_for_cycle(cycles_done, times)
                self.train_cycle(sums, times)
                cycles_done += 1
                self.version += 1
                self.publish_policy()
                if (cycle + 1) % max(1, self.n_cycles // 5) == 0 and cycle + 1 < self.n_cycles:
                    self.get_logger().info(
                        f"epoch {epoch} cycle {cycle + 1}/{self.n_cycles}: "
                        f"{time.monotonic() - epoch_start:.0f} s, train {times['train_s']:.0f} s, "
                        f"waiting for episodes {times['wait_episodes_s']:.0f} s")
            self.publish_policy(test_epoch=epoch)
            self.request_refit(epoch)
            success, test_eps = self.collect_test_results(epoch)
            self.collect_refit()
            n = max(sums["n"], 1)
            self.totals["wall_time_s"] = time.monotonic() - run_start
            record = EpochRecord(
                epoch=epoch, test_success_rate=success, test_episodes=test_eps,
                critic_loss=sums["critic"] / n, actor_loss=sums["actor"] / n, mean_q=sums["q"] / n,
                episodes=self.totals["episodes"], env_steps=self.totals["env_steps"],
                updates=self.totals["updates"], epoch_time_s=time.monotonic() - epoch_start,
                wall_time_s=self.totals["wall_time_s"], buffer_episodes=self.buffer_episodes,
                policy_version=self.version, **times,
                density_td_correlation=self.correlation.pearson(),
                refit_time_s=self.last_refit_time_s,
                mean_importance_weight=sums["weight"] / n if sums["n"] else 1.0)
            self.correlation = DensityTdCorrelation()
            self.report(record)
            self.save_checkpoint(epoch, success)
            if self.stop_success >= 0 and not math.isnan(success) and success >= self.stop_success:
                self.get_logger().info(f"test success {success:.3f} >= stop_success; stopping")
                break
        self.get_logger().info(f"training finished; results in {self.run_dir}")

    def report(self, record: EpochRecord) -> None:
        self.get_logger().info(record.progress_line())
        self.csv.append(record)
        if self.tensorboard is not None:
            # Indexed by environment steps: curves of runs with different worker counts align.
            for column in EpochRecord.columns():
                if column not in ("epoch", "env_steps"):
                    self.tensorboard.add_scalar(f"cdp/{column}", float(getattr(record, column)),
                                                record.env_steps)
            self.tensorboard.flush()
        self.stats_pub.publish(EpochStats(**{c: getattr(record, c) for c in EpochRecord.columns()}))

    # ---- checkpoints -----------------------------------------------------------------

    def save_checkpoint(self, epoch: int, success: float) -> None:
        improved = not math.isnan(success) and success > self.best_success
        if improved:
            self.best_success = success
        state = checkpoint_state(self.agent.state_dict(), env_id=self.env_id, epoch=epoch,
                                 version=self.version, best_success=self.best_success,
                                 totals=self.totals)
        save_checkpoint_file(state, os.path.join(self.checkpoint_dir, "latest.pt"))
        if improved:
            save_checkpoint_file(state, os.path.join(self.checkpoint_dir, "best.pt"))

    def load_checkpoint(self, path: str) -> None:
        if not os.path.exists(path):
            self.get_logger().info(f"resume: no checkpoint at {path}; starting fresh")
            return
        state = torch.load(path, weights_only=True)
        if state["env_id"] != self.env_id:
            raise ValueError(f"checkpoint {path} is for {state['env_id']}, not {self.env_id}")
        try:
            self.agent.load_state_dict(state["agent"])
        except ValueError as err:
            raise ValueError(f"checkpoint {path} does not fit this learner: {err}") from None
        self.start_epoch = int(state["epoch"]) + 1
        self.version = int(state["version"])
        self.best_success = float(state["best_success"])
        for key in self.totals:
            self.totals[key] = type(self.totals[key])(state[key])
        self.get_logger().info(f"resumed from {path}: epoch {self.start_epoch}, "
                               f"policy version {self.version}")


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
        if spin is not None:
            spin.stop()
        if node is not None:
            if node.tensorboard is not None:
                node.tensorboard.close()
            node.destroy_node()
        shutdown_quietly()
    return code


if __name__ == "__main__":
    main()
