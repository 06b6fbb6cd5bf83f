"""DDPG for goal-conditioned tasks, following openai baselines' HER implementation.

Read top to bottom: config, networks, agent (normalize -> targets -> losses -> steps ->
polyak), then export (snapshot for the env node) and checkpointing.
"""
from __future__ import annotations

import copy
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from cdp_core.normalizer import RunningNormalizer
from cdp_core.policy import PolicySnapshot
from cdp_core.config import DDPGConfig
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


def _mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        linear = nn.Linear(n_in, n_out)
        # Glorot-uniform weights and zero biases, the TF dense defaults baselines relies on.
        nn.init.xavier_uniform_(linear.weight)
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """pi(x) = max_action * tanh(MLP(x)), x = [o_norm, g_norm]."""

    def __init__(self, sizes: list[int], max_action: float) -> None:
        super().__init__()
        self.net = _mlp(sizes)
        self.max_action = max_action

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.net(x))

    def linears(self) -> list[nn.Linear]:
        """The Linear layers in input-to-output order (the PolicySnapshot layout)."""
        return [m for m in self.net if isinstance(m, nn.Linear)]


class Critic(nn.Module):
    """Q(x, u) = MLP([x, u / max_action])."""

    def __init__(self, sizes: list[int], max_action: float) -> None:
        super().__init__()
        self.net = _mlp(sizes)
        self.max_action = max_action

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x, u / self.max_action], dim=-1)).squeeze(-1)


def resolve_device(name: str, log: Callable[[str], None] | None = None) -> torch.device:
    """The torch device a DDPGConfig.device names; a clear error for one that cannot be used."""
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


class DDPGAgent:
    """Actor, critic, their targets and optimizers, and the obs/goal normalizers."""

    def __init__(self, spec: EpisodeSpec, config: DDPGConfig | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        self.spec = spec
        self.config = config = config if config is not None else DDPGConfig()
        self.device = resolve_device(config.device, log)
        self._move = BatchMover(self.device)
        self._gamma = config.gamma if config.gamma >= 0 else 1.0 - 1.0 / spec.horizon
        if not 0.0 <= self._gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self._gamma}")
        self.clip_return_value = 1.0 / (1.0 - self._gamma)

        in_dim = spec.obs_dim + spec.goal_dim
        hidden = [config.hidden_size] * config.hidden_layers
        self.actor_sizes = [in_dim, *hidden, spec.action_dim]
        # Seeded locally so that building an agent leaves the global torch RNG alone.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.actor = Actor(self.actor_sizes, config.max_action)
            self.critic = Critic([in_dim + spec.action_dim, *hidden, 1], config.max_action)
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_target = copy.deepcopy(self.critic)
        for p in (*self.actor_target.parameters(), *self.critic_target.parameters()):
            p.requires_grad_(False)
        # fused: one kernel per step instead of per-tensor ops (~0.4 ms/update saved on CPU).
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr, fused=True)

        self.obs_normalizer = RunningNormalizer(spec.obs_dim, config.norm_eps, config.clip_obs,
                                                config.norm_trim_episodes)
        self.goal_normalizer = RunningNormalizer(spec.goal_dim, config.norm_eps, config.clip_obs,
                                                 config.norm_trim_episodes)

    @property
    def gamma(self) -> float:
        """Discount factor in use (config.gamma or 1 - 1/T)."""
        return self._gamma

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

    def _targets(self, x2: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """y = r + gamma * Q_targ(x2, pi_targ(x2)), clipped to [-1/(1-gamma), 0]."""
        with torch.no_grad():
            y = r + self._gamma * self.critic_target(x2, self.actor_target(x2))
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
    ) -> UpdateInfo:
        """One Adam step on critic and actor from a batch of n transitions.

        weights (n,) scale each transition's squared TD error (importance sampling for PER).
        As in baselines, both gradients are taken at the same parameters before either step.
        """
        n = len(o)
        x_host, x2_host = self._normalized(o, g), self._normalized(o2, g)
        if np.shape(u) != (n, self.spec.action_dim) or np.size(r) != n:
            raise ValueError(f"u must be ({n}, {self.spec.action_dim}) and r ({n},); "
                             f"got {np.shape(u)}, {np.shape(r)}")
        if weights is not None and np.size(weights) != n:
            raise ValueError(f"weights must have {n} entries, got {np.shape(weights)}")
        host = [x_host, x2_host, u, np.reshape(r, -1)]
        if weights is not None:
            host.append(np.reshape(weights, -1))
        x, x2, u_t, r_t, *w_t = self._move(*host)
        r_t = r_t.reshape(-1)

        y = self._targets(x2, r_t)

        q = self.critic(x, u_t)
        td = y - q
        mean_weight = 1.0
        if not w_t:
            critic_loss = td.square().mean()
        else:
            w = w_t[0].reshape(-1)
            critic_loss = (w * td.square()).mean()
            mean_weight = float(w.mean())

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
            mean_weight=mean_weight,
        )

    def update_target(self) -> None:
        """target <- polyak * target + (1 - polyak) * main, in place."""
        p = self.config.polyak
        with torch.no_grad():
            for main, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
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
        """Q(o, g, u) of the main critic, float32 (n,)."""
        with torch.no_grad():
            x, u_t = self._move(self._normalized(o, g), u)
            return self.critic(x, u_t).cpu().numpy()

    def compute_targets(self, o2: np.ndarray, g: np.ndarray, r: np.ndarray) -> np.ndarray:
        """The critic targets update() would use for these transitions, float32 (n,)."""
        x2, r_t = self._move(self._normalized(o2, g), np.reshape(r, -1))
        return self._targets(x2, r_t.reshape(-1)).cpu().numpy()

    # ---- export and checkpoints ---------------------------------------------------------

    def snapshot(self, version: int) -> PolicySnapshot:
        """The actor and normalizer stats in the layout NumpyActor reads."""
        with torch.no_grad():
            flat = torch.cat(
                [p.reshape(-1) for lin in self.actor.linears() for p in (lin.weight, lin.bias)]
            )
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

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume; loadable with torch.load(..., weights_only=True)."""
        return {
            "spec": asdict(self.spec),
            "config": asdict(self.config),
            **_to_cpu({
                "actor": self.actor.state_dict(),
                "critic": self.critic.state_dict(),
                "actor_target": self.actor_target.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
            }),
            "obs_normalizer": self._normalizer_state(self.obs_normalizer),
            "goal_normalizer": self._normalizer_state(self.goal_normalizer),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores a :meth:`state_dict`; the spec's dimensions must match this agent's."""
        saved = state.get("spec", {})
        for key in ("obs_dim", "goal_dim", "action_dim"):
            if key in saved and saved[key] != getattr(self.spec, key):
                raise ValueError(f"checkpoint {key}={saved[key]} != agent's {getattr(self.spec, key)}")
        # Checked before anything is loaded, so a refused checkpoint changes nothing.
        for net in ("actor", "critic"):
            mine = {k: tuple(v.shape) for k, v in getattr(self, net).state_dict().items()}
            theirs = {k: tuple(v.shape) for k, v in state[net].items()}
            if mine != theirs:
                saved_config = state.get("config", {})
                raise ValueError(
                    f"checkpoint {net} network has other layer sizes than this agent's "
                    f"(checkpoint hidden_layers={saved_config.get('hidden_layers')}, "
                    f"hidden_size={saved_config.get('hidden_size')}; here "
                    f"{self.config.hidden_layers}, {self.config.hidden_size})")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self._load_normalizer(self.obs_normalizer, state["obs_normalizer"])
        self._load_normalizer(self.goal_normalizer, state["goal_normalizer"])
