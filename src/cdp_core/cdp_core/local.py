"""The stack's three roles in one process, for the Trainer: rollouts stand in for the env
nodes, a ReplayMemory for the replay node. Collecting and training take turns instead of
overlapping, so an epoch costs the sum of both (the benches compare the stack against it);
the learning is the node's: same episodes per cycle, updates, refits and tests.

    stack = LocalStack(StackConfig.load(["config/FetchReach-v4.yaml"], run_dir="runs/local"))
    trainer = stack.trainer(log)
    trainer.run()
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .episode import EpisodeArrays
from .policy import NumpyActor, PolicySnapshot
from .replay import Batch, ReplayMemory
from .samplers import settings_from_params
from .rollout import RolloutWorker
from .stack import StackConfig, seed_of_tester
from .training import EpochRecord


class LocalStack:
    """EpisodeSource, BatchSource and Outlet of cdp_core.trainer, in this process, for a
    run described by a StackConfig: worker i is env node i (its seed, envs and noise), the
    test rollouts use env node 0's test worker's seed, the memory is the replay node's."""

    def __init__(self, stack: StackConfig):
        self.stack = stack
        env = stack.env
        self.workers = [RolloutWorker(stack.shared.env_id, env.n_envs, stack.env_seed(i),
                                      env.noise_eps, env.random_eps, env.indexed_lookups,
                                      env.task, initial_random_steps=env.initial_random_steps)
                        for i in range(stack.workers)]
        self.tester = RolloutWorker(stack.shared.env_id, 1, seed_of_tester(stack.env_seed(0)),
                                    0.0, 0.0, env.indexed_lookups, env.task)
        self.spec = self.workers[0].spec
        self.reward_fn = self.workers[0].task.success
        self.memory = ReplayMemory(self.spec, self.reward_fn, stack.replay,
                                   settings_from_params(stack.replay.replay_method,
                                                        stack.method_settings), stack.shared)
        self.actor: NumpyActor | None = None
        self.arrived = 0
        self.refit_time_s = 0.0
        self.records: list[EpochRecord] = []

    def trainer(self, log):
        """The Trainer of this stack's learner config, with this object in all three roles."""
        from .trainer import Trainer  # torch: only when training

        agent = dataclasses.replace(self.stack.agent, max_action=self.spec.max_abs_action)
        return Trainer(self.stack.trainer, agent, self.spec, self.reward_fn,
                       episodes=self, batches=self, outlet=self, log=log,
                       shared=self.stack.shared)

    # EpisodeSource
    def wait_for(self, total: int) -> list[EpisodeArrays]:
        new: list[EpisodeArrays] = []
        while self.arrived < total:
            for worker in self.workers:
                batch = worker.collect(self.actor, explore=True)
                new += [batch.episode(i) for i in range(worker.n_envs)]
            self.arrived += sum(w.n_envs for w in self.workers)
        for episode in new:
            self.memory.add_episode(episode)
        return new

    # BatchSource
    @property
    def episodes_stored(self) -> int:
        return self.memory.buffer.size

    def next_batch(self, batch_size: int, n_step: int = 1) -> Batch:
        return self.memory.sample(batch_size, n_step)

    def update_priorities(self, batch: Batch, td_errors: np.ndarray) -> None:
        self.memory.update_priorities(batch.slots, batch.t, td_errors)

    def start_refit(self, epoch: int) -> None:
        self.refit_time_s = self.memory.refit(epoch).fit_time_s

    def last_refit_time_s(self) -> float:
        return self.refit_time_s

    # Outlet
    def publish_policy(self, snapshot: PolicySnapshot, test_epoch: int) -> None:
        self.actor = NumpyActor(snapshot)

    def test_success(self, epoch: int, episodes: int) -> tuple[float, int]:
        if episodes <= 0:
            return math.nan, 0
        successes = [self.tester.collect(self.actor, explore=False).final_success[0]
                     for _ in range(episodes)]
        return float(np.mean(successes)), episodes

    def report(self, record: EpochRecord) -> None:
        self.records.append(record)

    def close(self) -> None:
        for worker in (*self.workers, self.tester):
            worker.close()
