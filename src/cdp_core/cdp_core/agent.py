"""The learner's actor-critic for goal-conditioned tasks: DDPG as openai baselines' HER
implements it (the default, the CDP paper's learner), TD3 (Fujimoto et al. 2018) and SAC
(Haarnoja et al. 2018) with a learned temperature, on networks whose width, depth, LayerNorm
and activation are settings (AgentConfig).

Read top to bottom: networks, agent (normalize -> targets -> losses -> steps -> polyak),
then export (snapshot for the env node) and checkpointing.
"""
from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from cdp_core.her import LaterSteps
from cdp_core.normalizer import RunningNormalizer
from cdp_core.optim import Adam
from cdp_core.policy import LAYER_NORM_EPS, PolicySnapshot
from cdp_core.config import AgentConfig
from cdp_core.spec import EpisodeSpec


@dataclass
class UpdateInfo:
    """Result of one gradient step."""

    critic_loss: float
    actor_loss: float
    mean_q: float
    """Mean Q(o, g, u) over the batch, before the step."""
    td_errors: np.ndarray
    """|y - Q(o, g, u)| per transition, float32 (n,), before the step (for PER / analysis)."""
    mean_weight: float = 1.0
    """Mean importance weight the critic loss was scaled by (1 without weights): shows, in
    the learner's CSV, that PER's weights reached the loss."""
    actor_updated: bool = True
    """Whether this step moved the actor (td3: once per policy_delay updates): actor_loss is
    its loss then, and 0 otherwise, which the learner's mean leaves out."""


def _activation(name: str) -> nn.Module:
    return {"relu": nn.ReLU, "gelu": lambda: nn.GELU(approximate="tanh"), "elu": nn.ELU,
            "silu": nn.SiLU, "tanh": nn.Tanh}[name]()


def _mlp(sizes: list[int], layer_norm: bool = False, activation: str = "relu") -> nn.Sequential:
    """Linear layers with [LayerNorm and] the activation between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        linear = nn.Linear(n_in, n_out)
        # Glorot-uniform weights and zero biases, the TF dense defaults baselines relies on.
        nn.init.xavier_uniform_(linear.weight)
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if i < len(sizes) - 2:
            if layer_norm:
                layers.append(nn.LayerNorm(n_out, eps=LAYER_NORM_EPS))
            layers.append(_activation(activation))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """pi(x) = max_action * tanh(MLP(x)), x = [o_norm, g_norm]. A stochastic (SAC) actor's
    last layer has twice the outputs, mean then log std of the pre-tanh Gaussian; its
    deterministic action is tanh of the mean, which is what the snapshot carries."""

    LOG_STD_RANGE = (-20.0, 2.0)

    def __init__(self, sizes: list[int], max_action: float, layer_norm: bool = False,
                 activation: str = "relu", stochastic: bool = False) -> None:
        super().__init__()
        self.action_dim = sizes[-1]
        self.stochastic = stochastic
        self.net = _mlp([*sizes[:-1], sizes[-1] * (2 if stochastic else 1)], layer_norm,
                        activation)
        self.max_action = max_action

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)[..., : self.action_dim]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The deterministic action."""
        return self.max_action * torch.tanh(self.mean(x))

    def sample(self, x: torch.Tensor, generator: torch.Generator | None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """SAC: (a sampled action, its log density, the deterministic action)."""
        out = self.net(x)
        mean, log_std = out[..., : self.action_dim], out[..., self.action_dim:]
        std = log_std.clamp(*self.LOG_STD_RANGE).exp()
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        pre = mean + std * eps
        squashed = torch.tanh(pre)
        # Gaussian log density, then the tanh change of variables in its stable form
        # log(1 - tanh(z)^2) = 2 (log 2 - z - softplus(-2z)); max_action's scale is a constant.
        log_prob = (-0.5 * eps.square() - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - pre - F.softplus(-2 * pre))).sum(-1)
        return self.max_action * squashed, log_prob, self.max_action * torch.tanh(mean)

    def packed_parameters(self) -> list[torch.Tensor]:
        """The deterministic actor's parameters in the PolicySnapshot layout: per layer W, b
        (and a hidden layer's LayerNorm scale, shift); of a stochastic actor's last layer only
        the mean's rows."""
        out: list[torch.Tensor] = []
        modules = list(self.net)
        last = max(i for i, m in enumerate(modules) if isinstance(m, nn.Linear))
        for i, m in enumerate(modules):
            if isinstance(m, nn.Linear):
                if i == last:
                    out += [m.weight[: self.action_dim], m.bias[: self.action_dim]]
                else:
                    out += [m.weight, m.bias]
            elif isinstance(m, nn.LayerNorm):
                out += [m.weight, m.bias]
        return out


class Critic(nn.Module):
    """Q(x, u) = MLP([x, u / max_action])."""

    def __init__(self, sizes: list[int], max_action: float, layer_norm: bool = False,
                 activation: str = "relu") -> None:
        super().__init__()
        self.net = _mlp(sizes, layer_norm, activation)
        self.max_action = max_action

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x, u / self.max_action], dim=-1)).squeeze(-1)


def resolve_device(name: str, log: Callable[[str], None] | None = None) -> torch.device:
    """The torch device a AgentConfig.device names; a clear error for one that cannot be used."""
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if log is not None:
            log("device auto: no CUDA device is available here; the learner runs on the CPU")
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"device must be cpu, cuda, cuda:N or auto, got {name!r}") from e
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r}: this torch build or machine has no CUDA device "
                             "(torch.cuda.is_available() is False); use cpu or auto")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {name!r}: only {torch.cuda.device_count()} CUDA devices")
    elif device.type != "cpu":
        raise ValueError(f"device must be cpu, cuda, cuda:N or auto, got {name!r}")
    return device


class BatchMover:
    """Host arrays to device tensors. On the CPU the tensors share the arrays' memory. On an
    accelerator the arrays are packed into one reused pinned host buffer and sent in one
    asynchronous copy, then split on the device: one transfer per batch instead of five.
    `pack` forces either path (tests run the packing one on the CPU)."""

    def __init__(self, device: torch.device, pack: bool | None = None) -> None:
        self.device = device
        self.pack = device.type != "cpu" if pack is None else pack
        self._host: torch.Tensor | None = None
        self._copied = None  # CUDA event: the last copy out of the host buffer is done

    def __call__(self, *arrays: np.ndarray) -> list[torch.Tensor]:
        columns = [np.asarray(a, dtype=np.float32).reshape(len(a), -1) for a in arrays]
        if not self.pack:
            return [torch.from_numpy(np.ascontiguousarray(c)) for c in columns]
        n, widths = len(columns[0]), [c.shape[1] for c in columns]
        if self._host is None or self._host.shape != (n, sum(widths)):
            self._host = torch.empty((n, sum(widths)), dtype=torch.float32,
                                     pin_memory=self.device.type == "cuda")
        elif self._copied is not None:
            self._copied.synchronize()  # never overwrite memory an async copy still reads
        np.concatenate(columns, axis=1, out=self._host.numpy())
        packed = self._host.to(self.device, non_blocking=True)
        if self.device.type == "cuda":
            self._copied = torch.cuda.Event()
            self._copied.record()
        else:
            packed = packed.clone()  # the host buffer is reused by the next call
        return list(torch.split(packed, widths, dim=1))


def _to_cpu(state: Any) -> Any:
    """A state dict with every tensor on the host, so a checkpoint loads on any machine."""
    if isinstance(state, torch.Tensor):
        return state.detach().cpu()
    if isinstance(state, dict):
        return {k: _to_cpu(v) for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(_to_cpu(v) for v in state)
    return state


class Agent:
    """Actor, critic(s), their targets and optimizers, the obs/goal normalizers and, for SAC,
    the entropy temperature. One update() is one gradient step of the configured algorithm."""

    def __init__(self, spec: EpisodeSpec, config: AgentConfig | None = None,
                 log: Callable[[str], None] | None = None, seed: int = 0) -> None:
        """seed: of the networks' initialisation and the agent's noise (the run's seed,
        SharedConfig.seed)."""
        self.spec = spec
        self.config = config = config if config is not None else AgentConfig()
        self.algorithm = config.algorithm
        self.device = resolve_device(config.device, log)
        self._move = BatchMover(self.device)
        self._gamma = config.gamma if config.gamma >= 0 else 1.0 - 1.0 / spec.horizon
        if not 0.0 <= self._gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self._gamma}")
        self.clip_return_value = 1.0 / (1.0 - self._gamma)

        in_dim = spec.obs_dim + spec.goal_dim
        hidden = [config.hidden_size] * config.hidden_layers
        self.actor_sizes = [in_dim, *hidden, spec.action_dim]
        shape = dict(layer_norm=config.layer_norm, activation=config.activation)
        n_critics = 1 if self.algorithm == "ddpg" else 2
        # Seeded locally so that building an agent leaves the global torch RNG alone; the
        # actor first, then the critics, so DDPG's initial weights are as they always were.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.actor = Actor(self.actor_sizes, config.max_action,
                               stochastic=self.algorithm == "sac", **shape)
            self.critics = [Critic([in_dim + spec.action_dim, *hidden, 1], config.max_action,
                                   **shape) for _ in range(n_critics)]
        self.critic = self.critics[0]
        self.actor.to(self.device)
        for critic in self.critics:
            critic.to(self.device)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_targets = [copy.deepcopy(c) for c in self.critics]
        self.critic_target = self.critic_targets[0]
        for p in (*self.actor_target.parameters(),
                  *(q for t in self.critic_targets for q in t.parameters())):
            p.requires_grad_(False)
        # fused: one kernel per step instead of per-tensor ops (~0.4 ms/update saved on CPU).
        self.actor_opt = Adam(self.actor.parameters(), lr=config.actor_lr, fused=True)
        self.critic_opt = Adam(self._critic_parameters(), lr=config.critic_lr, fused=True)
        # The noise of TD3's target smoothing and SAC's sampling: its own seeded stream,
        # saved in checkpoints, so a resumed run draws what the uninterrupted one would.
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed + 1)
        self.updates = 0  # gradient steps taken: TD3's actor delay counts them
        if self.algorithm == "sac":
            self.log_temperature = torch.tensor(math.log(config.initial_temperature),
                                                device=self.device, requires_grad=True)
            self.temperature_opt = Adam([self.log_temperature], lr=config.temperature_lr)
            self.target_entropy = config.target_entropy_per_dim * spec.action_dim

        self.obs_normalizer = RunningNormalizer(spec.obs_dim, config.norm_eps, config.clip_obs,
                                                config.norm_trim_episodes)
        self.goal_normalizer = RunningNormalizer(spec.goal_dim, config.norm_eps, config.clip_obs,
                                                 config.norm_trim_episodes)

    def _critic_parameters(self) -> list[torch.Tensor]:
        return [p for c in self.critics for p in c.parameters()]

    @property
    def gamma(self) -> float:
        """Discount factor in use (config.gamma or 1 - 1/T)."""
        return self._gamma

    @property
    def temperature(self) -> float:
        """SAC's entropy temperature alpha (0 for the deterministic learners)."""
        return float(self.log_temperature.detach().exp()) if self.algorithm == "sac" else 0.0

    # ---- inputs -------------------------------------------------------------------------

    def update_normalizers(self, o: np.ndarray, g: np.ndarray) -> None:
        """Adds observations and goals to the statistics: (episodes, samples, dim), one
        block per episode (what the trimming counts), or (samples, dim), one episode."""
        self.obs_normalizer.update(o)
        self.goal_normalizer.update(g)

    def _normalized(self, o: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Normalized [o, g] on the host, float32 (n, obs_dim + goal_dim)."""
        o = np.asarray(o)
        g = np.asarray(g)
        if o.ndim != 2 or g.ndim != 2 or o.shape[0] != g.shape[0]:
            raise ValueError(f"o and g must be (n, dim) with the same n, got {o.shape}, {g.shape}")
        return np.concatenate([self.obs_normalizer.normalize(o), self.goal_normalizer.normalize(g)], 1)

    def _inputs(self, o: np.ndarray, g: np.ndarray) -> torch.Tensor:
        """Normalized [o, g] as a float32 tensor on the device."""
        return self._move(self._normalized(o, g))[0]

    def _next_value(self, x2: torch.Tensor) -> torch.Tensor:
        """V_targ(x2): ddpg Q_targ(x2, pi_targ(x2)); td3 the smaller target critic at
        pi_targ(x2) plus clipped noise; sac the smaller target critic at a sampled action,
        minus alpha log pi."""
        if self.algorithm == "ddpg":
            return self.critic_target(x2, self.actor_target(x2))
        if self.algorithm == "td3":
            c, m = self.config, self.config.max_action
            a2 = self.actor_target(x2)
            noise = torch.randn(a2.shape, generator=self.generator, device=a2.device)
            noise = (noise * (c.target_noise * m)).clamp_(-c.target_noise_clip * m,
                                                          c.target_noise_clip * m)
            a2 = (a2 + noise).clamp_(-m, m)
            return torch.minimum(*(t(x2, a2) for t in self.critic_targets))
        # sac: the current actor samples the next action, as SAC does
        a2, log_prob, _ = self.actor.sample(x2, self.generator)
        return (torch.minimum(*(t(x2, a2) for t in self.critic_targets))
                - self.log_temperature.exp() * log_prob)

    def _targets(self, x2: torch.Tensor, r: torch.Tensor, later=None) -> torch.Tensor:
        """y = r + gamma * V_targ(x2), clipped to [-1/(1-gamma), 0]. With `later` (the
        normalized inputs after steps t+1..t+n-1 (B, n-1, in), their rewards and validity,
        (B, n-1) each), MHER(lambda)'s target: the i-step returns y_i = sum_{k<i} gamma^k
        r_{t+k} + gamma^i V_targ(x_{t+i}), i = 1..n, each cut at the episode's end (a step
        past it repeats y of the last step inside), averaged with weights lambda^(i-1)."""
        with torch.no_grad():
            y = r + self._gamma * self._next_value(x2)
            if later is not None:
                x_later, r_later, valid = later
                b, k = r_later.shape
                v_later = self._next_value(x_later.reshape(b * k, -1)).reshape(b, k)
                lam = self.config.n_step_lambda
                ret, discount, last = r.clone(), 1.0, y
                total, weight = y.clone(), 1.0
                for j in range(k):
                    discount *= self._gamma
                    ret = ret + discount * r_later[:, j] * valid[:, j]
                    last = torch.where(valid[:, j] > 0,
                                       ret + discount * self._gamma * v_later[:, j], last)
                    weight *= lam
                    total += weight * last
                y = total / sum(lam ** i for i in range(k + 1))
            if self.config.clip_return:
                y = y.clamp_(-self.clip_return_value, 0.0)
        return y

    # ---- learning -----------------------------------------------------------------------

    def update(
        self,
        o: np.ndarray,
        g: np.ndarray,
        u: np.ndarray,
        o2: np.ndarray,
        r: np.ndarray,
        weights: np.ndarray | None = None,
        later: LaterSteps | None = None,
    ) -> UpdateInfo:
        """One gradient step of the configured algorithm from a batch of n transitions.

        weights (n,) scale each transition's squared TD error (importance sampling for PER).
        later: the next steps of each transition (cdp_core.her.LaterSteps) for MHER(lambda)'s
        multi-step target (config.n_step > 1); None: the one-step target.
        ddpg, as in baselines: both gradients are taken at the same parameters before either
        step. td3 and sac: the critics step first and the actor's loss uses the new critics;
        td3 steps its actor once per policy_delay updates, sac also steps its temperature.
        """
        n = len(o)
        x_host, x2_host = self._normalized(o, g), self._normalized(o2, g)
        if np.shape(u) != (n, self.spec.action_dim) or np.size(r) != n:
            raise ValueError(f"u must be ({n}, {self.spec.action_dim}) and r ({n},); "
                             f"got {np.shape(u)}, {np.shape(r)}")
        if weights is not None and np.size(weights) != n:
            raise ValueError(f"weights must have {n} entries, got {np.shape(weights)}")
        host = [x_host, x2_host, u, np.reshape(r, -1)]
        if later is not None:
            k = self.config.n_step - 1
            if (np.shape(later.o) != (n, k, self.spec.obs_dim)
                    or np.shape(later.r) != (n, k) or np.shape(later.valid) != (n, k)):
                raise ValueError(f"later steps must be ({n}, {k}, {self.spec.obs_dim}) and "
                                 f"({n}, {k}) for n_step {self.config.n_step}; got "
                                 f"{np.shape(later.o)}, {np.shape(later.r)}")
            g_rep = np.repeat(g, k, axis=0)
            # One row per transition (the mover packs columns of equal length).
            host += [self._normalized(np.reshape(later.o, (n * k, -1)), g_rep).reshape(n, -1),
                     np.asarray(later.r, np.float32),
                     np.asarray(later.valid, np.float32)]
        if weights is not None:
            host.append(np.reshape(weights, -1))
        x, x2, u_t, r_t, *rest = self._move(*host)
        r_t = r_t.reshape(-1)
        later_t = None
        if later is not None:
            x_later, r_later, valid, *rest = rest
            later_t = (x_later.reshape(n, k, -1), r_later.reshape(n, k), valid.reshape(n, k))
        w = rest[0].reshape(-1) if rest else None
        self.updates += 1
        if self.algorithm == "ddpg":
            return self._ddpg_step(x, x2, u_t, r_t, w, later_t)
        return self._twin_step(x, x2, u_t, r_t, w, later_t)

    def _critic_loss(self, td: torch.Tensor, w: torch.Tensor | None) -> torch.Tensor:
        return td.square().mean() if w is None else (w * td.square()).mean()

    def _ddpg_step(self, x, x2, u_t, r_t, w, later=None) -> UpdateInfo:
        y = self._targets(x2, r_t, later)
        q = self.critic(x, u_t)
        td = y - q
        critic_loss = self._critic_loss(td, w)

        pi = self.actor(x)
        # Critic params frozen for the actor loss: no wasted gradient and none leaks into
        # the critic's own step.
        self.critic.requires_grad_(False)
        try:
            action_penalty = (pi / self.config.max_action).square().mean()
            actor_loss = -self.critic(x, pi).mean() + self.config.action_l2 * action_penalty
        finally:
            self.critic.requires_grad_(True)

        self.critic_opt.zero_grad(set_to_none=True)
        self.actor_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        actor_loss.backward()
        self.critic_opt.step()
        self.actor_opt.step()
        return UpdateInfo(
            critic_loss=float(critic_loss.detach()),
            actor_loss=float(actor_loss.detach()),
            mean_q=float(q.detach().mean()),
            td_errors=td.detach().abs().cpu().numpy(),
            mean_weight=1.0 if w is None else float(w.mean()),
        )

    def _twin_step(self, x, x2, u_t, r_t, w, later=None) -> UpdateInfo:
        y = self._targets(x2, r_t, later)
        qs = [critic(x, u_t) for critic in self.critics]
        tds = [y - q for q in qs]
        critic_loss = sum(self._critic_loss(td, w) for td in tds)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        actor_loss = torch.zeros((), device=self.device)
        actor_updated = self.algorithm == "sac" or self.updates % self.config.policy_delay == 0
        if actor_updated:
            for critic in self.critics:
                critic.requires_grad_(False)
            try:
                if self.algorithm == "td3":
                    pi = self.actor(x)
                    q_pi, penalty_of = self.critic(x, pi), pi
                    entropy_term = 0.0
                else:
                    pi, log_prob, penalty_of = self.actor.sample(x, self.generator)
                    q_pi = torch.minimum(*(critic(x, pi) for critic in self.critics))
                    entropy_term = (self.log_temperature.exp().detach() * log_prob).mean()
                action_penalty = (penalty_of / self.config.max_action).square().mean()
                actor_loss = (-q_pi.mean() + entropy_term
                              + self.config.action_l2 * action_penalty)
            finally:
                for critic in self.critics:
                    critic.requires_grad_(True)
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            if self.algorithm == "sac":
                temperature_loss = -(self.log_temperature
                                     * (log_prob.detach() + self.target_entropy)).mean()
                self.temperature_opt.zero_grad(set_to_none=True)
                temperature_loss.backward()
                self.temperature_opt.step()
        return UpdateInfo(
            critic_loss=float(critic_loss.detach()) / len(self.critics),
            actor_loss=float(actor_loss.detach()),
            mean_q=float(qs[0].detach().mean()),
            td_errors=tds[0].detach().abs().cpu().numpy(),
            mean_weight=1.0 if w is None else float(w.mean()),
            actor_updated=actor_updated,
        )

    @property
    def actor_updates(self) -> int:
        """Steps that moved the actor so far (td3's delayed ones; every update otherwise)."""
        if self.algorithm == "td3":
            return self.updates // self.config.policy_delay
        return self.updates

    def update_target(self) -> None:
        """target <- polyak * target + (1 - polyak) * main, in place (SAC has no target actor
        in use, and keeps one anyway: the checkpoint layout is the same for all)."""
        p = self.config.polyak
        pairs = [(self.actor, self.actor_target), *zip(self.critics, self.critic_targets)]
        with torch.no_grad():
            for main, target in pairs:
                t_params = list(target.parameters())
                torch._foreach_mul_(t_params, p)
                torch._foreach_add_(t_params, list(main.parameters()), alpha=1.0 - p)

    # ---- evaluation ---------------------------------------------------------------------

    def act(self, o: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Deterministic actions (n, action_dim) float32; 1-D o, g give a 1-D action."""
        single = np.ndim(o) == 1
        with torch.no_grad():
            u = self.actor(self._inputs(np.atleast_2d(o), np.atleast_2d(g))).cpu().numpy()
        return u[0] if single else u

    def q_value(self, o: np.ndarray, g: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Q(o, g, u) of the (first) main critic, float32 (n,)."""
        with torch.no_grad():
            x, u_t = self._move(self._normalized(o, g), u)
            return self.critic(x, u_t).cpu().numpy()

    def compute_targets(self, o2: np.ndarray, g: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Critic targets of these transitions as update() computes them, float32 (n,)
        (td3's and sac's draw noise: each call gives another sample)."""
        x2, r_t = self._move(self._normalized(o2, g), np.reshape(r, -1))
        return self._targets(x2, r_t.reshape(-1)).cpu().numpy()

    # ---- export and checkpoints ---------------------------------------------------------

    def snapshot(self, version: int) -> PolicySnapshot:
        """The deterministic actor and normalizer stats in the layout NumpyActor reads."""
        with torch.no_grad():
            flat = torch.cat([p.reshape(-1) for p in self.actor.packed_parameters()])
        return PolicySnapshot(
            version=int(version),
            env_id=self.spec.env_id,
            layer_sizes=list(self.actor_sizes),
            weights=flat.cpu().numpy().astype(np.float32, copy=True),
            obs_mean=self.obs_normalizer.mean,
            obs_std=self.obs_normalizer.std,
            goal_mean=self.goal_normalizer.mean,
            goal_std=self.goal_normalizer.std,
            clip_obs=float(self.config.clip_obs),
            max_action=float(self.config.max_action),
            activation=self.config.activation,
            layer_norm=bool(self.config.layer_norm),
        )

    @staticmethod
    def _normalizer_state(norm: RunningNormalizer) -> dict[str, Any]:
        # Tensors and numbers only: torch.load(weights_only=True) rejects numpy arrays.
        return {key: torch.from_numpy(value) if isinstance(value, np.ndarray) else value
                for key, value in norm.state_dict().items()}

    @staticmethod
    def _load_normalizer(norm: RunningNormalizer, state: dict[str, Any]) -> None:
        norm.load_state_dict({key: value.numpy() if isinstance(value, torch.Tensor) else value
                              for key, value in state.items()})

    def _networks(self) -> dict[str, Any]:
        """Every module and optimizer with state, by its checkpoint key (the first critic
        keeps the key 'critic' it always had, so older checkpoints load)."""
        nets: dict[str, Any] = {"actor": self.actor, "actor_target": self.actor_target,
                                "actor_opt": self.actor_opt, "critic_opt": self.critic_opt}
        for i, (critic, target) in enumerate(zip(self.critics, self.critic_targets)):
            suffix = "" if i == 0 else f"_{i + 1}"
            nets[f"critic{suffix}"], nets[f"critic{suffix}_target"] = critic, target
        if self.algorithm == "sac":
            nets["temperature_opt"] = self.temperature_opt
        return nets

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume; loadable with torch.load(..., weights_only=True)."""
        extra = {"updates": self.updates, "generator": self.generator.get_state()}
        if self.algorithm == "sac":
            extra["log_temperature"] = self.log_temperature.detach()
        return {
            "spec": asdict(self.spec),
            "config": asdict(self.config),
            **_to_cpu({key: net.state_dict() for key, net in self._networks().items()}),
            **_to_cpu(extra),
            "obs_normalizer": self._normalizer_state(self.obs_normalizer),
            "goal_normalizer": self._normalizer_state(self.goal_normalizer),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores a :meth:`state_dict`; the spec's dimensions, the algorithm and the
        networks' shapes must match this agent's."""
        saved = state.get("spec", {})
        for key in ("obs_dim", "goal_dim", "action_dim"):
            if key in saved and saved[key] != getattr(self.spec, key):
                raise ValueError(f"checkpoint {key}={saved[key]} != agent's {getattr(self.spec, key)}")
        saved_config = state.get("config", {})
        theirs_algorithm = saved_config.get("algorithm", "ddpg")
        if theirs_algorithm != self.algorithm:
            raise ValueError(f"checkpoint of a {theirs_algorithm} learner; this one is "
                             f"{self.algorithm}")
        # Checked before anything is loaded, so a refused checkpoint changes nothing.
        for net in ("actor", *(k for k in self._networks() if k.startswith("critic")
                               and not k.endswith(("_target", "_opt")))):
            mine = {k: tuple(v.shape) for k, v in self._networks()[net].state_dict().items()}
            theirs = {k: tuple(v.shape) for k, v in state.get(net, {}).items()}
            if mine != theirs:
                raise ValueError(
                    f"checkpoint {net} network has other layer sizes than this agent's "
                    f"(checkpoint hidden_layers={saved_config.get('hidden_layers')}, "
                    f"hidden_size={saved_config.get('hidden_size')}, layer_norm="
                    f"{saved_config.get('layer_norm', False)}; here {self.config.hidden_layers}, "
                    f"{self.config.hidden_size}, {self.config.layer_norm})")
        for key, net in self._networks().items():
            net.load_state_dict(state[key])
        self.updates = int(state.get("updates", 0))
        if "generator" in state:
            self.generator.set_state(state["generator"])
        if self.algorithm == "sac":
            with torch.no_grad():
                self.log_temperature.copy_(state["log_temperature"])
        self._load_normalizer(self.obs_normalizer, state["obs_normalizer"])
        self._load_normalizer(self.goal_normalizer, state["goal_normalizer"])
