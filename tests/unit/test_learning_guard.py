"""What the default learner does, guarded on any processor.

torch's float kernels differ between processors in the last bits (AVX-512 on Intel and AMD,
AVX2, the scalar default), and a seeded run's losses and test successes follow them: a float
that torch computed cannot be pinned. What each guard here holds instead:

- the default learner's settings, exactly (a changed polyak, learning rate, width, HER
  share... fails here);
- everything seeded numpy decides in a short default run, bit for bit: every draw of the
  rollout, replay and learner generators, which trajectories and time steps each batch
  takes, which goals are relabelled, and the order of the learner's work (normalizer
  updates, gradient steps, target updates, published policies);
- what the learner's normalizers hold after that run, against statistics recomputed here
  from the episodes delivered (a dropped or doubled normalizer update fails here);
- each batch against the buffer it came from (goals relabelled from the same trajectory's
  future, rewards recomputed for them);
- one default DDPG step against the step written out here from its definition;
- two runs with one seed on one machine agree exactly (determinism);
- what the short run learns, within bounds measured across seeds and torch's CPU
  capabilities (the measurement is in LEARNED_BOUNDS' comment).

tests/unit/test_instruction_sets.py runs this file (and the other learning-sensitive ones)
again with torch forced to AVX2 and to its scalar kernels."""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import logging
import os

import numpy as np
import pytest
import torch

from cdp_core.agent import Agent
from cdp_core.config import AgentConfig
from cdp_core.her import HerSettings, normalizer_blocks
from cdp_core.local import LocalStack
from cdp_core.normalizer import RunningNormalizer
from cdp_core.spec import EpisodeSpec
from cdp_core.stack import StackConfig

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
LOG = logging.getLogger("test_learning_guard")
METHODS = ("uniform", "cdp", "per")

# The short default run (the shape of the earlier float pins, commit 5610b47): FetchReach,
# 3 epochs x 5 cycles x 10 updates of 128, 5 test episodes, seed 0, the default width.
SHORT_RUN = ["learner_node.n_epochs=3", "learner_node.n_cycles=5", "learner_node.n_batches=10",
             "learner_node.batch_size=128", "learner_node.test_episodes=5",
             "learner_node.tensorboard=false", "learner_node.hidden_size=256"]


def short_run_config(tmp_path, method: str, *more: str) -> StackConfig:
    return StackConfig.load([os.path.join(ROOT, "config", "FetchReach-v4.yaml")],
                            run_dir=str(tmp_path),
                            overrides=[f"replay_node.replay_method={method}", *SHORT_RUN, *more])


# ---- the settings --------------------------------------------------------------------------

# The default learner, exactly: AgentConfig's learning fields, the trainer's, the HER share,
# the exploration, and what config/FetchReach-v4.yaml layers on top of them.
DEFAULT_AGENT = dict(algorithm="ddpg", hidden_size=256, hidden_layers=3, layer_norm=False,
                     activation="relu", actor_lr=1e-3, critic_lr=1e-3, polyak=0.95, gamma=-1.0,
                     action_l2=1.0, clip_obs=5.0, norm_eps=0.01, norm_trim_episodes=5,
                     max_action=1.0, clip_return=True, n_step=1)
DEFAULT_TRAINER = dict(n_epochs=50, n_cycles=50, n_batches=40, updates_per_step=0.0,
                       batch_size=256, target_update_interval=0)
DEFAULT_SHARED = dict(seed=0, replay_strategy="future", replay_k=4)
DEFAULT_ENV = dict(n_envs=2, noise_eps=0.2, random_eps=0.3)


def fields_of(config, names) -> dict:
    return {name: getattr(config, name) for name in names}


def test_the_default_learners_settings_are_as_before():
    from cdp_core.config import EnvNodeConfig, SharedConfig, TrainerConfig

    assert fields_of(AgentConfig(), DEFAULT_AGENT) == DEFAULT_AGENT
    assert fields_of(TrainerConfig(), DEFAULT_TRAINER) == DEFAULT_TRAINER
    assert fields_of(SharedConfig(), DEFAULT_SHARED) == DEFAULT_SHARED
    assert fields_of(EnvNodeConfig(), DEFAULT_ENV) == DEFAULT_ENV
    assert HerSettings.of(SharedConfig()).relabel_probability == 0.8
    reach = StackConfig.load([os.path.join(ROOT, "config", "FetchReach-v4.yaml")],
                             run_dir="unused")
    # What the FetchReach config changes, and nothing else of the learner's.
    assert fields_of(reach.agent, DEFAULT_AGENT) == {**DEFAULT_AGENT, "hidden_size": 128}
    assert fields_of(reach.trainer, DEFAULT_TRAINER) == {
        **DEFAULT_TRAINER, "n_epochs": 5, "n_cycles": 10, "n_batches": 20}
    assert fields_of(reach.shared, DEFAULT_SHARED) == DEFAULT_SHARED
    assert fields_of(reach.env, DEFAULT_ENV) == DEFAULT_ENV


# ---- a traced short run --------------------------------------------------------------------

class DrawLog:
    """A digest of every value one numpy Generator returned, in order, with the method's
    name, dtype and shape: seeded numpy's output is the same on every processor."""

    def __init__(self) -> None:
        self.digest = hashlib.sha256()
        self.count = 0

    def add(self, name: str, value) -> None:
        value = np.asarray(value)
        self.digest.update(f"{name}:{value.dtype.str}:{value.shape};".encode())
        self.digest.update(np.ascontiguousarray(value).tobytes())
        self.count += 1

    def hexdigest(self) -> str:
        return self.digest.hexdigest()[:16]


class RecordingGenerator:
    """Stands in for a np.random.Generator: each method's result also goes to a DrawLog."""

    def __init__(self, rng: np.random.Generator, log: DrawLog) -> None:
        self._rng, self._log = rng, log

    def __getattr__(self, name):
        attr = getattr(self._rng, name)
        if name.startswith("_") or not callable(attr):
            return attr

        def draw(*args, **kwargs):
            value = attr(*args, **kwargs)
            self._log.add(name, value)
            return value
        return draw


@dataclasses.dataclass
class Trace:
    draws: dict[str, DrawLog]  # owner -> the draws of its generator
    work: list[str]  # the learner's work in order: N<episodes>, U, T, P
    batches: list  # (slots, t, relabelled mask) of every batch, in order
    batch_checks: list  # (batch, the buffer's arrays when it was drawn)
    episodes: list[list]  # the episodes each normalizer update was given
    records: list
    agent: Agent
    stack: LocalStack

    def work_line(self) -> str:
        """The work as runs, e.g. 'P N2 U10 T P ...'."""
        runs: list[list] = []
        for item in self.work:
            if runs and runs[-1][0] == item and item == "U":
                runs[-1][1] += 1
            else:
                runs.append([item, 1])
        return " ".join(f"U{n}" if item == "U" else item for item, n in runs)

    def digest(self, part: str) -> str:
        h = hashlib.sha256()
        for slots, t, relabelled in self.batches:
            value = {"slots": slots, "t": t, "relabelled": relabelled}[part]
            h.update(np.ascontiguousarray(value).tobytes())
        return h.hexdigest()[:16]


def traced_run(tmp_path, method: str, *more: str) -> Trace:
    stack = LocalStack(short_run_config(tmp_path, method, *more))
    trainer = stack.trainer(LOG)
    draws = {name: DrawLog() for name in ("rollout", "tester", "replay", "learner")}
    for worker in stack.workers:
        worker.rng = RecordingGenerator(worker.rng, draws["rollout"])
    stack.tester.rng = RecordingGenerator(stack.tester.rng, draws["tester"])
    stack.memory.rng = RecordingGenerator(stack.memory.rng, draws["replay"])
    trainer.rng = RecordingGenerator(trainer.rng, draws["learner"])
    trace = Trace(draws, [], [], [], [], [], trainer.agent, stack)
    agent, memory = trainer.agent, stack.memory

    def wrap(owner, name, before):
        inner = getattr(owner, name)

        def wrapped(*args, **kwargs):
            before(*args, **kwargs)
            return inner(*args, **kwargs)
        setattr(owner, name, wrapped)

    wrap(agent, "update_normalizers", lambda o, g: trace.work.append(f"N{len(o)}"))
    wrap(agent, "update", lambda *a, **k: trace.work.append("U"))
    wrap(agent, "update_target", lambda: trace.work.append("T"))
    wrap(agent, "snapshot", lambda version: trace.work.append("P"))
    wait_for = stack.wait_for

    def delivered(total):
        episodes = wait_for(total)
        if episodes:
            trace.episodes.append(episodes)
        return episodes
    stack.wait_for = delivered
    sample = memory.sample

    def sampled(batch_size, n_step=1):
        batch = sample(batch_size, n_step)
        b = memory.buffer
        desired = b.g[batch.slots, batch.t]
        trace.batches.append((batch.slots.copy(), batch.t.copy(),
                              ~np.all(batch.g == desired, axis=1)))
        if len(trace.batch_checks) < 3:
            trace.batch_checks.append((batch, b.ag[:b.size].copy(), desired))
        return batch
    memory.sample = sampled
    try:
        trainer.run()
    finally:
        trainer.close()
        stack.close()
    trace.records = stack.records
    return trace


@pytest.fixture(scope="module")
def uniform_trace(tmp_path_factory) -> Trace:
    return traced_run(tmp_path_factory.mktemp("uniform"), "uniform")


# What seeded numpy decides in the short run (written on an AMD EPYC with AVX-512, and the
# same there with torch forced to AVX2 and to its scalar kernels): the digest of each
# generator's draws, their count, and the digests of the batches' trajectory slots, time steps
# and relabelled goals. The draws do not depend on the data (only on sizes), so they hold
# for every replay method.
ROLLOUT_AND_LEARNER = {"rollout": ("569a3ed77d03d74d", 1890), "tester": ("e3b0c44298fc1c14", 0),
                       "learner": ("1e6dfe6298081938", 45)}
DRAWS_BY_METHOD = {
    "uniform": {**ROLLOUT_AND_LEARNER, "replay": ("fde78b8029dddfb8", 600)},
    # CDP draws as uniform does until its first refit, then one number a transition for
    # its rank distribution; PER one a transition for its sum tree, before HER's.
    "cdp": {**ROLLOUT_AND_LEARNER, "replay": ("13d1f862bf8ff671", 600)},
    "per": {**ROLLOUT_AND_LEARNER, "replay": ("dbbcc8800a52c014", 450)},
}
DRAWS = DRAWS_BY_METHOD["uniform"]
UNIFORM_BATCHES = {"slots": "328a36d6eaf61b8c", "t": "6a9297f8cc50fb17",
                   "relabelled": "3961275efb5d4028"}
# The first batch of the run, readable: its first trajectory slots and time steps, and how
# many of each of the first ten batches' 128 goals were relabelled.
FIRST_SLOTS = [1, 1, 1, 0, 0, 0, 0, 0, 0, 1, 1, 1]
FIRST_T = [44, 14, 45, 33, 44, 9, 37, 47, 2, 18, 31, 5]
RELABELLED_PER_BATCH = [94, 113, 106, 101, 101, 106, 97, 95, 106, 113]
# The learner's work: a policy at the start, then per cycle a normalizer update from the
# cycle's 2 episodes, 10 gradient steps, one target update and the new policy; per epoch
# 5 cycles and the policy the test rollouts take.
WORK = "P " + " ".join((["N2 U10 T P"] * 5 + ["P"]) * 3)


def test_the_short_runs_work_is_in_the_default_order(uniform_trace):
    assert uniform_trace.work_line() == WORK


def test_everything_seeded_numpy_decides_is_as_before(uniform_trace):
    got = {name: (log.hexdigest(), log.count) for name, log in uniform_trace.draws.items()}
    assert got == DRAWS
    assert {part: uniform_trace.digest(part) for part in UNIFORM_BATCHES} == UNIFORM_BATCHES
    slots, t, relabelled = uniform_trace.batches[0]
    assert slots[:12].tolist() == FIRST_SLOTS and t[:12].tolist() == FIRST_T
    assert [int(r.sum()) for _, _, r in uniform_trace.batches[:10]] == RELABELLED_PER_BATCH
    # 0.8 of 150 batches x 128 relabelled, within 4 standard deviations of a binomial draw.
    total = sum(int(r.sum()) for _, _, r in uniform_trace.batches)
    n = 128 * len(uniform_trace.batches)
    assert abs(total - 0.8 * n) < 4 * np.sqrt(n * 0.8 * 0.2), (total, n)


def test_each_batch_is_drawn_from_its_buffer_with_future_goals_and_their_rewards(uniform_trace):
    reward_fn = uniform_trace.stack.reward_fn
    for batch, ag, desired in uniform_trace.batch_checks:
        relabelled = ~np.all(batch.g == desired, axis=1)
        assert relabelled.any() and not relabelled.all()
        for i in np.flatnonzero(relabelled):
            s, t = batch.slots[i], batch.t[i]
            later = np.flatnonzero(np.all(ag[s, t + 1:] == batch.g[i], axis=1))
            assert later.size, f"transition {i}: its goal is not a future achieved goal"
        np.testing.assert_array_equal(batch.r, reward_fn(ag[batch.slots, batch.t + 1],
                                                         batch.g).astype(np.float32))


def coded_episodes(n: int = 6, horizon: int = 10):
    """Episodes whose every achieved goal names its own trajectory and step, (s, j, 0), and
    whose desired goals (100 + s, t, 0) match none of them: a batch's goals then say which
    step each was relabelled from, exactly, on any machine."""
    from cdp_core.episode import EpisodeArrays

    episodes = []
    for s in range(n):
        ag = np.stack([np.full(horizon + 1, s), np.arange(horizon + 1),
                       np.zeros(horizon + 1)], 1).astype(np.float32)
        g = np.stack([np.full(horizon, 100 + s), np.arange(horizon), np.zeros(horizon)],
                     1).astype(np.float32)
        o = np.concatenate([ag, ag], 1)
        episodes.append(EpisodeArrays(o, ag, g, np.zeros((horizon, 2), np.float32),
                                      np.zeros(horizon, bool)))
    return episodes


def coded_reward(ag2, g):
    return -(np.linalg.norm(ag2 - g, axis=-1) > 0.05).astype(np.float32)


def relabelled_from(slots, t, goals) -> np.ndarray:
    """The step each goal was relabelled from, -1 where it was kept (coded_episodes)."""
    kept = goals[:, 0] >= 100
    assert np.all(goals[~kept, 0] == slots[~kept]), "a goal from another trajectory"
    return np.where(kept, -1, goals[:, 1].astype(np.int64))


# HER's decisions on coded episodes, seed 0, the default share (replay_k 4): the replay
# node's first batch of 32 (slots, steps, the step each goal came from, -1 kept) and the
# learner's normalizer blocks of the same episodes (the step each goal came from).
CODED_BATCH_SLOTS = [5, 3, 3, 1, 1, 0, 0, 0, 1, 4, 3, 5, 3, 3, 5, 4, 3, 3, 3, 5, 1, 4, 4, 0,
                     2, 5, 3, 0, 4, 4, 5, 1]
CODED_BATCH_T = [0, 8, 0, 5, 0, 2, 4, 4, 4, 0, 0, 1, 0, 6, 5, 6, 2, 6, 7, 3, 4, 9, 8, 9, 3, 6, 9,
                 6, 8, 6, 7, 3]
CODED_BATCH_FROM = [3, 10, 2, 10, 4, -1, -1, 10, 7, 10, 5, 5, 7, -1, 10, 8, 9, -1, 9, 9, -1, 10,
                    10, 10, 4, 9, 10, 10, 9, 10, 10, 10]
CODED_BATCH_REWARD_SUM = -27.0
CODED_NORMALIZER_FROM = "ee35a050073d295a"


def test_her_relabels_the_coded_episodes_as_before():
    from cdp_core.config import ReplayConfig, SharedConfig
    from cdp_core.replay import ReplayMemory

    spec = EpisodeSpec(env_id="FetchReach-v4", horizon=10, obs_dim=6, goal_dim=3,
                       action_dim=2)
    memory = ReplayMemory(spec, coded_reward, ReplayConfig(), shared=SharedConfig())
    episodes = coded_episodes()
    for episode in episodes:
        memory.add_episode(episode)
    batch = memory.sample(32)
    came_from = relabelled_from(batch.slots, batch.t, batch.g)
    relabelled = came_from >= 0
    assert np.all(came_from[relabelled] > batch.t[relabelled])  # a future step
    assert np.all(came_from <= 10)
    # The reward is recomputed for the goal the transition carries.
    np.testing.assert_array_equal(batch.r, -(came_from != batch.t + 1).astype(np.float32))
    assert batch.slots.tolist() == CODED_BATCH_SLOTS
    assert batch.t.tolist() == CODED_BATCH_T
    assert came_from.tolist() == CODED_BATCH_FROM
    assert float(batch.r.sum()) == CODED_BATCH_REWARD_SUM

    o = np.stack([e.observations for e in episodes])
    ag = np.stack([e.achieved_goals for e in episodes])
    g = np.stack([e.desired_goals for e in episodes])
    u = np.stack([e.actions for e in episodes])
    _, goals = normalizer_blocks(o, ag, g, u, 0.8, coded_reward, np.random.default_rng(0))
    slots = np.repeat(np.arange(6), 10)
    came_from = relabelled_from(slots, None, goals.reshape(60, 3))
    assert hashlib.sha256(came_from.tobytes()).hexdigest()[:16] == CODED_NORMALIZER_FROM
    assert 0.6 < np.mean(came_from >= 0) < 1.0


def test_the_normalizers_hold_exactly_what_the_delivered_episodes_give(uniform_trace):
    """Recomputed here from the episodes the learner was given: its own seeded generator,
    HER's share, one update per cycle (15 in the run) and nothing else."""
    agent = uniform_trace.agent
    config = agent.config
    obs = RunningNormalizer(agent.spec.obs_dim, config.norm_eps, config.clip_obs,
                            config.norm_trim_episodes)
    goal = RunningNormalizer(agent.spec.goal_dim, config.norm_eps, config.clip_obs,
                             config.norm_trim_episodes)
    rng = np.random.default_rng(0)
    assert len(uniform_trace.episodes) == 15
    for episodes in uniform_trace.episodes:
        o, g = normalizer_blocks(np.stack([e.observations for e in episodes]),
                                 np.stack([e.achieved_goals for e in episodes]),
                                 np.stack([e.desired_goals for e in episodes]),
                                 np.stack([e.actions for e in episodes]), 0.8,
                                 uniform_trace.stack.reward_fn, rng)
        obs.update(o)
        goal.update(g)
    for mine, theirs in ((obs, agent.obs_normalizer), (goal, agent.goal_normalizer)):
        np.testing.assert_allclose(theirs.mean, mine.mean, rtol=1e-12, atol=0)
        np.testing.assert_allclose(theirs.std, mine.std, rtol=1e-12, atol=0)


# ---- what the short run learns --------------------------------------------------------------

# Bounds on the short run's last epoch, per method: the range measured over seeds 0-4, each
# with torch's native kernels (AVX-512), AVX2 and its scalar default (15 runs a method, AMD
# EPYC, 2026-12-25), widened by half that range on each side.
LEARNED_BOUNDS = {
    # measured: critic loss 0.0919-0.1076, actor loss 0.8047-0.9864, mean Q -1.0203 to -0.8405
    "uniform": {"critic_loss": (0.084, 0.115), "actor_loss": (0.714, 1.077),
                "mean_q": (-1.11, -0.751)},
    # measured: 0.0977-0.1113, 0.7747-0.9492, -0.9848 to -0.8146
    "cdp": {"critic_loss": (0.091, 0.118), "actor_loss": (0.688, 1.036),
            "mean_q": (-1.07, -0.729)},
    # measured: 0.0160-0.0231 (PER's weighted loss), 0.8588-0.9802, -1.0106 to -0.8772
    "per": {"critic_loss": (0.013, 0.027), "actor_loss": (0.798, 1.041),
            "mean_q": (-1.077, -0.81)},
}


@pytest.mark.parametrize("method", METHODS)
def test_two_runs_with_one_seed_agree_exactly_and_learn_within_the_measured_bounds(tmp_path,
                                                                                   method):
    first = traced_run(tmp_path / "first", method)
    second = traced_run(tmp_path / "second", method)
    assert ({k: (v.hexdigest(), v.count) for k, v in first.draws.items()}
            == DRAWS_BY_METHOD[method])
    assert first.work_line() == WORK
    for a, b in zip(first.records, second.records):
        for name in ("test_success_rate", "critic_loss", "actor_loss", "mean_q", "episodes",
                     "updates"):
            assert getattr(a, name) == getattr(b, name), (name, a, b)
    assert len(first.records) == len(second.records) == 3
    state_a, state_b = first.agent.state_dict(), second.agent.state_dict()
    for key in ("actor", "critic", "actor_target", "critic_target"):
        for name, tensor in state_a[key].items():
            assert torch.equal(tensor, state_b[key][name]), (key, name)
    for slots_t_a, slots_t_b in zip(first.batches, second.batches):
        for x, y in zip(slots_t_a, slots_t_b):
            np.testing.assert_array_equal(x, y)
    last = first.records[-1]
    for name, (low, high) in LEARNED_BOUNDS[method].items():
        assert low <= getattr(last, name) <= high, (name, getattr(last, name), (low, high))


# ---- one step, from its definition ---------------------------------------------------------

def test_one_default_ddpg_step_is_the_step_written_out_here():
    """From the agent's own networks before the step: the clipped one-step target of the
    target networks, the critic's squared TD error, the actor's -Q plus the action penalty,
    both gradients at the same parameters (baselines), one Adam step each at the default
    rates, then the polyak average. Compared on this machine, with the same kernels on both
    sides, so only the order of float operations differs."""
    spec = EpisodeSpec(env_id="FetchReach-v4", horizon=50, obs_dim=10, goal_dim=3,
                       action_dim=4)
    torch.set_num_threads(1)
    config = AgentConfig()
    agent = Agent(spec, config, seed=3)
    rng = np.random.default_rng(7)
    n = 64
    o = rng.normal(size=(n, 10)).astype(np.float32) * 2 + 1
    g = rng.normal(size=(n, 3)).astype(np.float32)
    u = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    o2 = (o + 0.1 * rng.normal(size=o.shape)).astype(np.float32)
    r = -(rng.random(n) < 0.6).astype(np.float32)
    agent.update_normalizers(o * 1.5, g + 0.5)

    actor, critic = copy.deepcopy(agent.actor), copy.deepcopy(agent.critic)
    actor_t, critic_t = copy.deepcopy(agent.actor_target), copy.deepcopy(agent.critic_target)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=1e-3)
    gamma = 1 - 1 / 50

    def inputs(obs):  # the normalizers are tested on their own (test_normalizer.py)
        x = np.concatenate([agent.obs_normalizer.normalize(obs),
                            agent.goal_normalizer.normalize(g)], 1)
        return torch.as_tensor(x, dtype=torch.float32)

    x, x2 = inputs(o), inputs(o2)
    ut, rt = torch.as_tensor(u), torch.as_tensor(r)
    for step in range(3):
        with torch.no_grad():
            y = (rt + gamma * critic_t(x2, actor_t(x2)).reshape(-1)).clamp(-1 / (1 - gamma), 0)
        critic_loss = (y - critic(x, ut).reshape(-1)).square().mean()
        pi = actor(x)
        actor_loss = -critic(x, pi).mean() + 1.0 * pi.square().mean()
        critic_opt.zero_grad()
        actor_opt.zero_grad()
        critic_grads = torch.autograd.grad(critic_loss, list(critic.parameters()),
                                           retain_graph=True)
        actor_grads = torch.autograd.grad(actor_loss, list(actor.parameters()))
        for p, grad in zip(critic.parameters(), critic_grads):
            p.grad = grad
        for p, grad in zip(actor.parameters(), actor_grads):
            p.grad = grad
        critic_opt.step()
        actor_opt.step()
        with torch.no_grad():
            for main, target in ((actor, actor_t), (critic, critic_t)):
                for p, p_t in zip(main.parameters(), target.parameters()):
                    p_t.mul_(0.95).add_(p, alpha=0.05)

        info = agent.update(o, g, u, o2, r)
        agent.update_target()
        assert info.critic_loss == pytest.approx(float(critic_loss.detach()), rel=1e-5), step
        assert info.actor_loss == pytest.approx(float(actor_loss.detach()), rel=1e-5), step
        for mine, theirs in ((actor, agent.actor), (critic, agent.critic),
                             (actor_t, agent.actor_target), (critic_t, agent.critic_target)):
            for p, q in zip(mine.parameters(), theirs.parameters()):
                # Adam's step is about lr (1e-3) per parameter; a wrong rate, loss, target
                # or penalty moves parameters by that much, float order by under 1e-6.
                torch.testing.assert_close(q, p, rtol=0, atol=2e-6)
