"""The exploration and target levers: initial random steps of an env node, targets moved
every N updates (td3: every N of its delayed actor updates, as TD3 does), and the learner's
actor loss averaged over the updates that moved the actor."""
import logging
import os

import numpy as np
import pytest

from cdp_core.config import EnvNodeConfig
from cdp_core.rollout import RolloutWorker
from cdp_core.training import DensityTdCorrelation
from conftest import reach_stack

LOG = logging.getLogger("test_levers")


class StillActor:
    """A policy that always asks for zero action: any other action was random."""

    def act(self, o, g):
        return np.zeros((len(o), 4), np.float32)


def test_the_first_exploring_episodes_act_at_random_until_the_steps_are_taken():
    worker = RolloutWorker("FetchReach-v4", 2, 0, noise_eps=0.0, random_eps=0.0,
                           initial_random_steps=150)
    try:
        actor = StillActor()
        random_batches = []
        for _ in range(3):  # 100 env steps each: 0 and 100 < 150 random, then the policy
            batch = worker.collect(actor, explore=True)
            random_batches.append(bool(np.abs(batch.actions).max() > 0))
        assert random_batches == [True, True, False]
        assert not np.abs(worker.collect(actor, explore=False).actions).any()
        assert worker.explored_steps == 300  # test rollouts do not count
    finally:
        worker.close()
    with pytest.raises(ValueError, match="initial_random_steps"):
        EnvNodeConfig(initial_random_steps=-1)


def test_without_initial_random_steps_the_policy_acts_from_the_first_episode():
    worker = RolloutWorker("FetchReach-v4", 1, 0, noise_eps=0.0, random_eps=0.0)
    try:
        assert not np.abs(worker.collect(StillActor(), explore=True).actions).any()
    finally:
        worker.close()


@pytest.mark.parametrize("algorithm, interval, moves", [
    ("td3", 1, 4),   # 8 updates, the actor on every second: the targets with each actor step
    ("td3", 2, 2),   # every second actor step
    ("ddpg", 2, 4),  # every second update
    ("ddpg", 0, 1),  # once after the cycle (baselines')
])
def test_targets_move_every_interval_and_td3_with_its_actor(tmp_path, monkeypatch, algorithm,
                                                            interval, moves):
    stack = reach_stack(tmp_path, algorithm=algorithm, target_update_interval=interval,
                        n_batches=8, batch_size=32, policy_delay=2)
    try:
        trainer = stack.trainer(LOG)
        try:
            agent = trainer.agent
            times = {"wait_episodes_s": 0.0, "wait_batches_s": 0.0, "train_s": 0.0}
            trainer.take_episodes(0, times)
            infos, target_moves = [], []
            update, update_target = agent.update, agent.update_target
            monkeypatch.setattr(agent, "update", lambda *a: infos.append(update(*a)) or infos[-1])
            monkeypatch.setattr(agent, "update_target",
                                lambda: target_moves.append(agent.updates) or update_target())
            sums = {"critic": 0.0, "actor": 0.0, "actor_n": 0, "q": 0.0, "weight": 0.0, "n": 0,
                    "samples": 0}
            trainer.train_cycle(sums, times, DensityTdCorrelation())
        finally:
            trainer.close()
    finally:
        stack.close()
    assert len(infos) == 8 and len(target_moves) == moves
    moved_actor = [i.actor_updated for i in infos]
    if algorithm == "td3":
        assert moved_actor == [False, True] * 4
        assert all(i.actor_loss == 0.0 for i in infos if not i.actor_updated)
        assert target_moves == ([2, 4, 6, 8] if interval == 1 else [4, 8])
    else:
        assert all(moved_actor)
    # The logged actor loss: the mean over the updates that moved the actor, not halved by
    # td3's critic-only ones.
    actor_losses = [i.actor_loss for i in infos if i.actor_updated]
    assert sums["actor_n"] == len(actor_losses)
    assert sums["actor"] / sums["actor_n"] == pytest.approx(np.mean(actor_losses))


ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.mark.parametrize("candidate", ["relabel", "explore", "targets", "recipe"])
def test_the_recipe_candidates_load_on_push_within_the_searchs_compute(candidate, tmp_path):
    from cdp_core.stack import StackConfig

    push = os.path.join(ROOT, "config", "FetchPush-v4.yaml")
    layer = os.path.join(ROOT, "config", "learners", f"{candidate}.yaml")
    for extra in ([], ["learner_node.n_batches=78"]):
        config = StackConfig.load([push, layer], extra, run_dir=str(tmp_path))
        t = config.trainer
        per_step = t.n_batches * t.batch_size / config.env_steps_per_epoch() * t.n_cycles
        assert per_step <= 200
    recipe = StackConfig.load([push, os.path.join(ROOT, "config", "learners", "recipe.yaml")],
                              run_dir=str(tmp_path))
    assert recipe.shared.replay_strategy == "future=0.4,actual=0.4,warmup=25000"
    assert (recipe.env.random_eps, recipe.env.initial_random_steps) == (0.2, 5000)
    assert (recipe.trainer.target_update_interval, recipe.agent.polyak) == (10, 0.95)


def test_a_restarted_env_node_takes_no_second_random_start(tmp_path):
    from types import SimpleNamespace

    from cdp_tools.run_params import main
    from cdp_tools.supervise import Supervisor

    push = os.path.join(ROOT, "config", "FetchPush-v4.yaml")
    assert main([push, str(tmp_path), "--set", "env_node.initial_random_steps=5000"]) == 0
    supervisor = SimpleNamespace(count={"env_node_0": 1, "env_node_1": 0}, run_dir=str(tmp_path))
    assert Supervisor.extra_params(supervisor, "env_node_1") == []
    restart = Supervisor.extra_params(supervisor, "env_node_0")
    assert restart[-2:] == ["-p", "initial_random_steps:=0"] and restart[1].startswith("seed:=")
