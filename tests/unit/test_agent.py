"""Agent: snapshot packing, learning, target clipping, polyak, weights, checkpoints."""
from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from dataclasses import asdict

from cdp_core.agent import Actor, Agent, AgentConfig, UpdateInfo
from cdp_core.policy import NumpyActor, flat_weight_count
from cdp_core.spec import EpisodeSpec

torch.set_num_threads(1)

SPEC = EpisodeSpec(env_id="FetchPush-v4", horizon=50, obs_dim=25, goal_dim=3, action_dim=4)


def small_config(**kw) -> AgentConfig:
    base = dict(hidden_size=32, hidden_layers=2)
    base.update(kw)
    return AgentConfig(**base)


def batch(rng: np.random.Generator, n: int, spec: EpisodeSpec = SPEC, max_action: float = 1.0):
    o = (rng.normal(size=(n, spec.obs_dim)) * 2 + 1).astype(np.float32)
    g = (rng.normal(size=(n, spec.goal_dim)) * 0.5 - 1).astype(np.float32)
    u = rng.uniform(-max_action, max_action, (n, spec.action_dim)).astype(np.float32)
    o2 = (o + 0.1 * rng.normal(size=o.shape)).astype(np.float32)
    r = -(rng.random(n) < 0.7).astype(np.float32)
    return o, g, u, o2, r


def fitted_agent(config: AgentConfig, steps: int = 3,
                 seed: int = 0) -> tuple[Agent, np.random.Generator]:
    """An agent with non-trivial normalizer stats and a few updates applied."""
    rng = np.random.default_rng(0)
    agent = Agent(SPEC, config, seed=seed)
    o, g, u, o2, r = batch(rng, 64, max_action=config.max_action)
    agent.update_normalizers(o * 3 + 2, g * 5 - 1)
    for _ in range(steps):
        agent.update(o, g, u, o2, r)
        agent.update_target()
    return agent, rng


def test_gamma_default_and_override() -> None:
    assert Agent(SPEC, small_config()).gamma == pytest.approx(0.98)
    assert Agent(SPEC, small_config(gamma=0.9)).gamma == 0.9


def test_same_seed_same_init() -> None:
    a, b = Agent(SPEC, small_config(), seed=3), Agent(SPEC, small_config(), seed=3)
    c = Agent(SPEC, small_config(), seed=4)
    np.testing.assert_array_equal(a.snapshot(0).weights, b.snapshot(0).weights)
    assert not np.array_equal(a.snapshot(0).weights, c.snapshot(0).weights)


def test_snapshot_matches_torch_actor() -> None:
    agent, rng = fitted_agent(AgentConfig(max_action=2.0), seed=1)  # full-size actor
    snap = agent.snapshot(7)
    snap.validate()
    assert snap.version == 7 and snap.env_id == SPEC.env_id
    assert snap.layer_sizes == [28, 256, 256, 256, 4]
    assert snap.weights.dtype == np.float32 and len(snap.weights) == flat_weight_count(snap.layer_sizes)
    assert not np.allclose(snap.obs_mean, 0) and not np.allclose(snap.obs_std, 1)
    actor = NumpyActor(snap)
    o, g, *_ = batch(rng, 100)
    o = o * 3 + 2  # in the range the normalizer saw, plus some out of the clip range
    g = g * 5 - 1
    o[:5] *= 50
    expected = agent.act(o, g)
    got = actor.act(o, g)
    assert np.abs(expected).max() > 0.1  # a live policy, not all zeros
    np.testing.assert_allclose(got, expected, atol=1e-5)
    np.testing.assert_allclose(actor.act(o[0], g[0]), agent.act(o[0], g[0]), atol=1e-5)


def test_snapshot_is_a_copy() -> None:
    agent, rng = fitted_agent(small_config())
    snap = agent.snapshot(1)
    w = snap.weights.copy()
    agent.update(*batch(rng, 32))
    np.testing.assert_array_equal(snap.weights, w)


def test_critic_fits_fixed_batch() -> None:
    # gamma = 0: the target is the reward itself, so Q must regress onto r on a fixed batch.
    agent = Agent(SPEC, small_config(gamma=0.0, critic_lr=3e-3))
    rng = np.random.default_rng(1)
    o, g, u, o2, r = batch(rng, 128)
    agent.update_normalizers(o, g)
    infos = [agent.update(o, g, u, o2, r) for _ in range(200)]
    assert isinstance(infos[-1], UpdateInfo)
    assert infos[0].critic_loss > 0.1
    assert infos[-1].critic_loss < 1e-3 * infos[0].critic_loss
    np.testing.assert_allclose(agent.q_value(o, g, u), r, atol=0.05)
    assert infos[-1].td_errors.shape == (128,) and infos[-1].td_errors.dtype == np.float32


def test_critic_bootstraps_towards_fixed_point() -> None:
    # Constant reward -1 and fresh batches: Q -> -1/(1-gamma) = -2 by bootstrapping alone.
    agent = Agent(SPEC, small_config(gamma=0.5, polyak=0.5, critic_lr=3e-3))
    rng = np.random.default_rng(1)
    agent.update_normalizers(*batch(rng, 1024)[:2])
    o, g, u, _, _ = batch(rng, 500)
    assert abs(agent.q_value(o, g, u).mean()) < 0.5  # starts near 0, far from -2
    r = -np.ones(256, np.float32)
    for _ in range(300):
        bo, bg, bu, bo2, _ = batch(rng, 256)
        info = agent.update(bo, bg, bu, bo2, r)
        agent.update_target()
    q = agent.q_value(o, g, u)
    assert q.mean() == pytest.approx(-2.0, abs=0.15)
    assert np.median(np.abs(q + 2.0)) < 0.3
    assert info.mean_q == pytest.approx(-2.0, abs=0.2)


def test_td_errors_match_targets_and_q() -> None:
    agent, rng = fitted_agent(small_config())
    o, g, u, o2, r = batch(rng, 16)
    y = agent.compute_targets(o2, g, r)
    q = agent.q_value(o, g, u)
    info = agent.update(o, g, u, o2, r.reshape(-1, 1))  # (n, 1) rewards accepted too
    np.testing.assert_allclose(info.td_errors, np.abs(y - q), atol=1e-6)
    np.testing.assert_allclose(info.critic_loss, np.mean((y - q) ** 2), rtol=1e-5)
    assert info.mean_q == pytest.approx(float(q.mean()), abs=1e-6)


def test_target_clipping() -> None:
    agent = Agent(SPEC, small_config(gamma=0.9))
    rng = np.random.default_rng(2)
    o, g, _, o2, _ = batch(rng, 200)
    # Rewards far outside [-1, 0] push the raw target past both bounds.
    r = rng.uniform(-30, 5, 200).astype(np.float32)
    y = agent.compute_targets(o2, g, r)
    assert y.max() <= 0.0 and y.min() >= -10.0
    assert np.isclose(y, 0.0).any() and np.isclose(y, -10.0).any()
    unclipped = Agent(SPEC, small_config(gamma=0.9, clip_return=False))
    y_raw = unclipped.compute_targets(o2, g, r)
    assert y_raw.max() > 0.0 and y_raw.min() < -10.0
    np.testing.assert_allclose(y, np.clip(y_raw, -10.0, 0.0), atol=1e-6)  # same init (seed)


def test_polyak_update() -> None:
    agent, rng = fitted_agent(small_config(polyak=0.8), steps=0)
    agent.update(*batch(rng, 32))  # main != target now
    pairs = [(agent.actor, agent.actor_target), (agent.critic, agent.critic_target)]
    old = [[p.detach().clone() for p in t.parameters()] for _, t in pairs]
    main = [[p.detach().clone() for p in m.parameters()] for m, _ in pairs]
    assert any(not torch.equal(a, b) for a, b in zip(old[0], main[0]))
    agent.update_target()
    for (_, target), olds, mains in zip(pairs, old, main):
        for p, p_old, p_main in zip(target.parameters(), olds, mains):
            torch.testing.assert_close(p, 0.8 * p_old + 0.2 * p_main, rtol=0, atol=1e-7)


def test_weighted_loss_selects_one_transition() -> None:
    o, g, u, o2, r = batch(np.random.default_rng(3), 8)
    w = np.zeros(8, np.float32)
    w[5] = 8.0  # mean over 8 with weight 8 on one == that transition's squared error
    a = Agent(SPEC, small_config())
    b = Agent(SPEC, small_config())
    for agent in (a, b):
        agent.update_normalizers(o, g)
    info_w = a.update(o, g, u, o2, r, weights=w)
    info_1 = b.update(o[5:6], g[5:6], u[5:6], o2[5:6], r[5:6])
    assert info_w.critic_loss == pytest.approx(info_1.critic_loss, rel=1e-5)
    assert info_w.critic_loss > 1e-4
    # Same critic gradient, so the same critic afterwards.
    for pa, pb in zip(a.critic.parameters(), b.critic.parameters()):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6)


def test_bad_shapes_rejected() -> None:
    agent = Agent(SPEC, small_config())
    o, g, u, o2, r = batch(np.random.default_rng(4), 8)
    with pytest.raises(ValueError):
        agent.update(o, g, u[:, :3], o2, r)
    with pytest.raises(ValueError):
        agent.update(o, g, u, o2, r[:5])
    with pytest.raises(ValueError):
        agent.update(o, g, u, o2, r, weights=np.ones(3, np.float32))


def test_checkpoint_round_trip_weights_only() -> None:
    agent, rng = fitted_agent(small_config(), steps=5)
    buf = io.BytesIO()
    torch.save(agent.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    fresh = Agent(SPEC, small_config(), seed=123)
    o, g, u, o2, r = batch(rng, 50)
    assert not np.allclose(fresh.act(o, g), agent.act(o, g))
    fresh.load_state_dict(state)
    np.testing.assert_array_equal(fresh.act(o, g), agent.act(o, g))
    np.testing.assert_array_equal(fresh.q_value(o, g, u), agent.q_value(o, g, u))
    np.testing.assert_array_equal(fresh.compute_targets(o2, g, r), agent.compute_targets(o2, g, r))
    np.testing.assert_array_equal(fresh.obs_normalizer.std, agent.obs_normalizer.std)
    # Optimizer state restored too: the next update is identical.
    ia, ib = agent.update(o, g, u, o2, r), fresh.update(o, g, u, o2, r)
    assert ia.critic_loss == ib.critic_loss and ia.actor_loss == ib.actor_loss
    np.testing.assert_array_equal(fresh.act(o, g), agent.act(o, g))


def test_checkpoint_dimension_mismatch() -> None:
    state = Agent(SPEC, small_config()).state_dict()
    other = EpisodeSpec(env_id="x", horizon=50, obs_dim=10, goal_dim=3, action_dim=4)
    with pytest.raises(ValueError):
        Agent(other, small_config()).load_state_dict(state)


def test_actor_loss_value() -> None:
    agent, rng = fitted_agent(small_config(max_action=2.0, action_l2=0.5))
    o, g, u, o2, r = batch(rng, 32, max_action=2.0)
    pi = agent.act(o, g)
    expected = -agent.q_value(o, g, pi).mean() + 0.5 * np.mean((pi / 2.0) ** 2)
    info = agent.update(o, g, u, o2, r)
    assert info.actor_loss == pytest.approx(float(expected), rel=1e-5, abs=1e-6)


def test_device_cpu_and_auto_fall_back_to_cpu(monkeypatch) -> None:
    said: list[str] = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    agent = Agent(SPEC, small_config(device="auto"), log=said.append)
    assert agent.device == torch.device("cpu")
    assert len(said) == 1 and "CPU" in said[0]
    assert all(p.device.type == "cpu" for p in agent.actor.parameters())
    # auto on the CPU learns exactly as the default cpu path.
    rng = np.random.default_rng(3)
    b = batch(rng, 32)
    reference = Agent(SPEC, small_config())
    info_auto, info_cpu = agent.update(*b), reference.update(*b)
    np.testing.assert_array_equal(info_auto.td_errors, info_cpu.td_errors)
    assert info_auto.critic_loss == info_cpu.critic_loss


@pytest.mark.parametrize("name, reason", [("cuda", "no CUDA device"), ("cuda:0", "no CUDA device"),
                                          ("gpu", "cpu, cuda, cuda:N or auto"),
                                          ("meta", "cpu, cuda, cuda:N or auto")])
def test_device_refused_with_reason(monkeypatch, name: str, reason: str) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match=reason):
        Agent(SPEC, small_config(device=name))


def test_batch_mover_packs_one_transfer() -> None:
    """The accelerator path (pack into one reused host buffer, one copy, split) gives the same
    tensors as the CPU path; run here with the CPU as target so that CI needs no GPU."""
    from cdp_core.agent import BatchMover

    rng = np.random.default_rng(0)
    mover = BatchMover(torch.device("cpu"), pack=True)
    first = [rng.normal(size=(16, 7)).astype(np.float32), rng.normal(size=16),
             rng.normal(size=(16, 4)).astype(np.float64)]
    got_first = mover(*first)
    second = [a * 3 + 1 for a in first]
    got_second = mover(*second)  # reuses the buffer: the first call's tensors must survive
    direct = BatchMover(torch.device("cpu"))
    for arrays, got in ((first, got_first), (second, got_second)):
        expected = direct(*arrays)
        assert [tuple(t.shape) for t in got] == [(16, 7), (16, 1), (16, 4)]
        for e, g in zip(expected, got):
            np.testing.assert_array_equal(g.numpy(), e.numpy())


def test_agent_on_packing_path_learns_as_cpu_path() -> None:
    rng = np.random.default_rng(5)
    b = batch(rng, 32)
    packed, plain = Agent(SPEC, small_config()), Agent(SPEC, small_config())
    from cdp_core.agent import BatchMover

    packed._move = BatchMover(torch.device("cpu"), pack=True)
    for _ in range(3):
        a, p = packed.update(*b, weights=np.linspace(0.5, 1, 32)), plain.update(*b, weights=np.linspace(0.5, 1, 32))
        np.testing.assert_allclose(a.td_errors, p.td_errors, rtol=1e-6)
    np.testing.assert_allclose(packed.act(b[0], b[1]), plain.act(b[0], b[1]), rtol=1e-6)


# ---- the learners beyond DDPG and the network shapes ------------------------------------

MODERN = [dict(algorithm="td3"), dict(algorithm="sac"),
          dict(algorithm="td3", layer_norm=True, activation="gelu"),
          dict(algorithm="sac", layer_norm=True, activation="silu")]


@pytest.mark.parametrize("shape", [dict(layer_norm=True), dict(activation="gelu"),
                                   dict(activation="elu"), dict(activation="silu"),
                                   dict(activation="tanh"), dict(layer_norm=True, activation="gelu"),
                                   dict(algorithm="sac", layer_norm=True),
                                   dict(algorithm="td3")])
def test_snapshot_of_every_shape_acts_as_the_torch_actor(shape) -> None:
    agent, rng = fitted_agent(small_config(max_action=2.0, **shape), steps=4)
    snap = agent.snapshot(1)
    assert snap.layer_norm == shape.get("layer_norm", False)
    assert snap.activation == shape.get("activation", "relu")
    assert len(snap.weights) == flat_weight_count(snap.layer_sizes, snap.layer_norm)
    o, g, *_ = batch(rng, 64, max_action=2.0)
    np.testing.assert_allclose(NumpyActor(snap).act(o, g), agent.act(o, g), atol=2e-5)


def test_sac_snapshot_carries_the_mean_action_only() -> None:
    agent, rng = fitted_agent(small_config(algorithm="sac"), steps=3)
    last = [m for m in agent.actor.net if isinstance(m, torch.nn.Linear)][-1]
    assert last.out_features == 2 * SPEC.action_dim  # mean and log std
    assert agent.snapshot(0).layer_sizes[-1] == SPEC.action_dim
    o, g, *_ = batch(rng, 16)
    x = agent._inputs(o, g)
    with torch.no_grad():
        _, _, deterministic = agent.actor.sample(x, agent.generator)
    np.testing.assert_allclose(agent.act(o, g), deterministic.numpy(), atol=1e-6)


def test_sac_log_density_is_the_squashed_gaussians() -> None:
    actor = Actor([5, 16, 3], max_action=1.0, stochastic=True)
    x = torch.randn(200, 5)
    generator = torch.Generator().manual_seed(0)
    a, log_prob, _ = actor.sample(x, generator)
    # Independently, in float64: the Gaussian's density at the same draw, and the tanh's
    # Jacobian as log(sech^2) = -2 log cosh (no 1 - tanh^2 that rounds to 0 near +-1).
    out = actor.net(x).detach().double()
    mean, std = out[:, :3], out[:, 3:].clamp(*Actor.LOG_STD_RANGE).exp()
    pre = mean + std * torch.randn(mean.shape, generator=torch.Generator().manual_seed(0)).double()
    expected = (torch.distributions.Normal(mean, std).log_prob(pre)
                + 2 * torch.log(torch.cosh(pre))).sum(-1)
    np.testing.assert_allclose(a.detach().numpy(), torch.tanh(pre).numpy(), atol=1e-6)
    np.testing.assert_allclose(log_prob.detach().numpy(), expected.numpy(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("shape", MODERN, ids=lambda s: "-".join(map(str, s.values())))
def test_modern_learners_fit_a_fixed_batch(shape) -> None:
    agent, rng = fitted_agent(small_config(gamma=0.0, **shape), steps=0)  # y = r exactly
    o, g, u, o2, r = batch(rng, 128)
    first = agent.update(o, g, u, o2, r)
    for _ in range(300):
        last = agent.update(o, g, u, o2, r)
    assert last.critic_loss < 0.1 * first.critic_loss
    for critic in agent.critics:  # both critics learn, not just the first
        q = critic(agent._inputs(o, g), torch.from_numpy(u)).detach().numpy()
        assert np.mean((q - r) ** 2) < 0.1 * first.critic_loss * 2


def test_td3_targets_take_the_smaller_critic_with_clipped_noise() -> None:
    agent, rng = fitted_agent(small_config(algorithm="td3", target_noise=0.0), steps=3)
    o, g, u, o2, r = batch(rng, 64)
    x2 = agent._inputs(o2, g)
    with torch.no_grad():
        a2 = agent.actor_target(x2)
        v = torch.minimum(agent.critic_targets[0](x2, a2), agent.critic_targets[1](x2, a2))
    expected = np.clip(r + agent.gamma * v.numpy(), -agent.clip_return_value, 0)
    np.testing.assert_allclose(agent.compute_targets(o2, g, r), expected, atol=1e-6)
    # With noise the targets differ, and no more than the clipped noise can move them.
    noisy = Agent(SPEC, small_config(algorithm="td3", target_noise=0.2, target_noise_clip=0.5))
    noisy.load_state_dict(agent.state_dict() | {"config": asdict(noisy.config)})
    assert not np.allclose(noisy.compute_targets(o2, g, r), expected)


def test_td3_updates_its_actor_every_policy_delay_updates() -> None:
    agent, rng = fitted_agent(small_config(algorithm="td3", policy_delay=3), steps=0)
    o, g, u, o2, r = batch(rng, 32)
    changed = []
    for _ in range(6):
        before = agent.snapshot(0).weights
        info = agent.update(o, g, u, o2, r)
        changed.append(not np.array_equal(before, agent.snapshot(0).weights))
        assert info.actor_updated == changed[-1]
        assert info.actor_updated or info.actor_loss == 0.0
    assert changed == [False, False, True, False, False, True]
    assert agent.actor_updates == 2


def test_sac_temperature_moves_towards_the_entropy_target() -> None:
    # A target far below the initial policy's entropy: alpha falls; far above: alpha rises.
    low, rng = fitted_agent(small_config(algorithm="sac", target_entropy_per_dim=-50.0), steps=0)
    high, _ = fitted_agent(small_config(algorithm="sac", target_entropy_per_dim=50.0), steps=0)
    o, g, u, o2, r = batch(rng, 64)
    start = low.temperature
    for _ in range(20):
        low.update(o, g, u, o2, r)
        high.update(o, g, u, o2, r)
    assert low.temperature < start < high.temperature


@pytest.mark.parametrize("shape", MODERN, ids=lambda s: "-".join(map(str, s.values())))
def test_modern_checkpoint_round_trip_resumes_exactly(shape) -> None:
    agent, rng = fitted_agent(small_config(**shape), steps=5)
    buf = io.BytesIO()
    torch.save(agent.state_dict(), buf)
    buf.seek(0)
    fresh = Agent(SPEC, small_config(**shape), seed=9)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    assert fresh.updates == agent.updates == 5 and fresh.temperature == agent.temperature
    o, g, u, o2, r = batch(rng, 50)
    for _ in range(3):  # noise streams, optimizers, delay counters and temperature restored
        ia, ib = agent.update(o, g, u, o2, r), fresh.update(o, g, u, o2, r)
        assert (ia.critic_loss, ia.actor_loss) == (ib.critic_loss, ib.actor_loss)
    np.testing.assert_array_equal(fresh.act(o, g), agent.act(o, g))


def test_checkpoint_of_another_learner_or_shape_is_refused_with_the_reason() -> None:
    state = Agent(SPEC, small_config(algorithm="td3")).state_dict()
    with pytest.raises(ValueError, match="td3 learner; this one is sac"):
        Agent(SPEC, small_config(algorithm="sac")).load_state_dict(state)
    state = Agent(SPEC, small_config(layer_norm=True)).state_dict()
    with pytest.raises(ValueError, match="layer_norm=True"):
        Agent(SPEC, small_config()).load_state_dict(state)


@pytest.mark.parametrize("algorithm", ["td3", "sac"])
def test_modern_learners_take_per_weights(algorithm) -> None:
    agent, rng = fitted_agent(small_config(algorithm=algorithm), steps=0)
    o, g, u, o2, r = batch(rng, 32)
    weights = np.full(32, 0.25, np.float32)
    info = agent.update(o, g, u, o2, r, weights)
    assert info.mean_weight == pytest.approx(0.25) and info.td_errors.shape == (32,)


def test_unknown_algorithm_or_activation_refused() -> None:
    with pytest.raises(ValueError, match="algorithm must be one of ddpg, td3, sac"):
        AgentConfig(algorithm="ppo")
    with pytest.raises(ValueError, match="activation must be one of"):
        AgentConfig(activation="swish")
