"""Numpy-only deterministic actor and HER exploration, for the env node (no torch there).

The learner ships its actor as a :class:`PolicySnapshot`: one flat float32 weight vector plus
the normalizer statistics, so that one message carries everything needed to act.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


LAYER_NORM_EPS = 1e-5
"""The LayerNorm epsilon of the actor (torch's default), part of the PolicyParams contract."""


def _gelu_tanh(x: np.ndarray) -> np.ndarray:
    return 0.5 * x * (1.0 + np.tanh(np.float32(0.7978845608028654) * (x + 0.044715 * x * x * x)))


def _elu(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0)))


def _silu(x: np.ndarray) -> np.ndarray:
    return x / (1.0 + np.exp(-x))


ACTIVATION_FUNCTIONS = {
    "relu": lambda x: np.maximum(x, 0),
    "gelu": _gelu_tanh,  # torch's nn.GELU(approximate="tanh")
    "elu": _elu,
    "silu": _silu,
    "tanh": np.tanh,
}
"""The hidden activations an actor may use, as numpy functions (cdp_core.config.ACTIVATIONS)."""


def flat_weight_count(layer_sizes: Sequence[int], layer_norm: bool = False) -> int:
    """Number of floats in the flat weight vector of an MLP with these layer sizes (with
    LayerNorm: a scale and a shift per hidden unit besides)."""
    sizes = [int(s) for s in layer_sizes]
    count = sum(o * i + o for i, o in zip(sizes[:-1], sizes[1:]))
    return count + (2 * sum(sizes[1:-1]) if layer_norm else 0)


@dataclass
class PolicySnapshot:
    """A versioned copy of the actor.

    weights: float32, layer by layer W_i (out, in) row-major then b_i (out,) -- the order of
    torch's ``nn.Linear`` parameters, so packing is a plain concatenation -- and, with
    layer_norm, after each hidden layer's b_i its LayerNorm scale (out,) and shift (out,).
    obs_mean/obs_std/goal_mean/goal_std: normalizer statistics the actor was trained with.
    clip_obs: normalized inputs are clipped to +-clip_obs. max_action: output scale.
    activation: the hidden layers' (ACTIVATION_FUNCTIONS). layer_norm: each hidden layer is
    activation(LayerNorm(W x + b)), the LayerNorm over the layer's units with eps 1e-5.
    """

    version: int
    env_id: str
    layer_sizes: list[int]
    weights: np.ndarray
    obs_mean: np.ndarray
    obs_std: np.ndarray
    goal_mean: np.ndarray
    goal_std: np.ndarray
    clip_obs: float
    max_action: float
    activation: str = "relu"
    layer_norm: bool = False

    def validate(self) -> None:
        """Raises ValueError describing the first inconsistency found."""
        sizes = list(self.layer_sizes)
        if len(sizes) < 2:
            raise ValueError(f"layer_sizes needs at least input and output sizes, got {sizes}")
        if any(int(s) <= 0 for s in sizes):
            raise ValueError(f"layer sizes must be positive, got {sizes}")
        arrays = {
            "weights": self.weights,
            "obs_mean": self.obs_mean,
            "obs_std": self.obs_std,
            "goal_mean": self.goal_mean,
            "goal_std": self.goal_std,
        }
        for name, arr in arrays.items():
            if np.ndim(arr) != 1:
                raise ValueError(f"{name} must be 1-D, got shape {np.shape(arr)}")
        if self.activation not in ACTIVATION_FUNCTIONS:
            raise ValueError(f"unknown activation {self.activation!r} (known: "
                             f"{', '.join(ACTIVATION_FUNCTIONS)})")
        expected = flat_weight_count(sizes, self.layer_norm)
        if len(self.weights) != expected:
            raise ValueError(
                f"weights has {len(self.weights)} values; layer_sizes {sizes} need {expected}"
                + (" with layer_norm" if self.layer_norm else "")
            )
        obs_dim, goal_dim = len(self.obs_mean), len(self.goal_mean)
        if len(self.obs_std) != obs_dim:
            raise ValueError(f"obs_std has length {len(self.obs_std)}, obs_mean {obs_dim}")
        if len(self.goal_std) != goal_dim:
            raise ValueError(f"goal_std has length {len(self.goal_std)}, goal_mean {goal_dim}")
        if obs_dim + goal_dim != sizes[0]:
            raise ValueError(
                f"input size {sizes[0]} != obs_dim {obs_dim} + goal_dim {goal_dim}"
            )
        for name, arr in arrays.items():
            if not np.isfinite(arr).all():
                raise ValueError(f"{name} contains non-finite values")
        if not (np.isfinite(self.clip_obs) and np.isfinite(self.max_action)):
            raise ValueError("clip_obs and max_action must be finite")
        if (np.asarray(self.obs_std) <= 0).any() or (np.asarray(self.goal_std) <= 0).any():
            raise ValueError("normalizer std values must be positive")
        if self.clip_obs <= 0:
            raise ValueError(f"clip_obs must be positive, got {self.clip_obs}")
        if self.max_action <= 0:
            raise ValueError(f"max_action must be positive, got {self.max_action}")


class NumpyActor:
    """Evaluates a :class:`PolicySnapshot` with numpy: hidden layers activation(W x + b), or
    activation(LayerNorm(W x + b)), then a tanh output scaled by max_action."""

    def __init__(self, snapshot: PolicySnapshot) -> None:
        snapshot.validate()
        self.snapshot = snapshot
        self.version = int(snapshot.version)
        sizes = [int(s) for s in snapshot.layer_sizes]
        flat = np.ascontiguousarray(snapshot.weights, dtype=np.float32)
        # Views into one buffer: unpacking costs nothing and keeps the weights together.
        self._layers: list[tuple[np.ndarray, np.ndarray]] = []
        self._norms: list[tuple[np.ndarray, np.ndarray] | None] = []
        pos = 0
        for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            w = flat[pos : pos + n_out * n_in].reshape(n_out, n_in)
            pos += n_out * n_in
            b = flat[pos : pos + n_out]
            pos += n_out
            self._layers.append((w, b))
            if snapshot.layer_norm and i < len(sizes) - 2:
                self._norms.append((flat[pos : pos + n_out], flat[pos + n_out : pos + 2 * n_out]))
                pos += 2 * n_out
            else:
                self._norms.append(None)
        self._activation = ACTIVATION_FUNCTIONS[snapshot.activation]
        self._obs_mean = np.asarray(snapshot.obs_mean, np.float32)
        self._obs_std = np.asarray(snapshot.obs_std, np.float32)
        self._goal_mean = np.asarray(snapshot.goal_mean, np.float32)
        self._goal_std = np.asarray(snapshot.goal_std, np.float32)
        self._clip = np.float32(snapshot.clip_obs)
        self._max_action = np.float32(snapshot.max_action)
        self.obs_dim = len(self._obs_mean)
        self.goal_dim = len(self._goal_mean)
        self.action_dim = sizes[-1]

    def act(self, o: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Deterministic actions: (n, obs_dim), (n, goal_dim) -> (n, action_dim) float32.

        1-D o and g (one env) give a 1-D action.
        """
        o = np.asarray(o, np.float32)
        g = np.asarray(g, np.float32)
        single = o.ndim == 1
        o2, g2 = np.atleast_2d(o), np.atleast_2d(g)
        if o2.ndim != 2 or o2.shape[1] != self.obs_dim:
            raise ValueError(f"o must have shape (n, {self.obs_dim}), got {o.shape}")
        if g2.ndim != 2 or g2.shape != (o2.shape[0], self.goal_dim):
            raise ValueError(f"g must have shape ({o2.shape[0]}, {self.goal_dim}), got {g.shape}")
        on = np.clip((o2 - self._obs_mean) / self._obs_std, -self._clip, self._clip)
        gn = np.clip((g2 - self._goal_mean) / self._goal_std, -self._clip, self._clip)
        x = np.concatenate([on, gn], axis=1)
        last = len(self._layers) - 1
        for i, ((w, b), norm) in enumerate(zip(self._layers, self._norms)):
            x = x @ w.T + b
            if i == last:
                break
            if norm is not None:
                mean = x.mean(axis=1, keepdims=True)
                var = np.square(x - mean).mean(axis=1, keepdims=True)
                x = (x - mean) / np.sqrt(var + np.float32(LAYER_NORM_EPS)) * norm[0] + norm[1]
            x = self._activation(x)
        u = np.tanh(x) * self._max_action
        return u[0] if single else u


def actor_for_task(snapshot: PolicySnapshot, spec) -> NumpyActor:
    """The actor of a received policy, or ValueError with the reason it cannot act in the
    task of `spec` (another task, or networks of the wrong input or output size)."""
    if snapshot.env_id != spec.env_id:
        raise ValueError(f"policy for {snapshot.env_id!r}, this node runs {spec.env_id!r}")
    sizes = list(snapshot.layer_sizes)
    if sizes[0] != spec.obs_dim + spec.goal_dim or sizes[-1] != spec.action_dim:
        raise ValueError(f"layer sizes {sizes} do not fit the task (input "
                         f"{spec.obs_dim + spec.goal_dim}, output {spec.action_dim})")
    return NumpyActor(snapshot)


def exploration_actions(
    deterministic_actions: np.ndarray,
    rng: np.random.Generator,
    noise_eps: float,
    random_eps: float,
    max_action: float,
) -> np.ndarray:
    """HER exploration: Gaussian noise (std noise_eps*max_action), clip to +-max_action, then
    each row independently replaced with probability random_eps by a uniform random action.

    Accepts (n, action_dim) or a single (action_dim,) action; returns float32 of that shape.
    """
    if noise_eps < 0 or not 0.0 <= random_eps <= 1.0 or max_action <= 0:
        raise ValueError(
            f"need noise_eps >= 0, 0 <= random_eps <= 1, max_action > 0; "
            f"got {noise_eps}, {random_eps}, {max_action}"
        )
    u = np.asarray(deterministic_actions, np.float32)
    single = u.ndim == 1
    u = np.atleast_2d(u)
    noisy = u + (noise_eps * max_action) * rng.standard_normal(u.shape, dtype=np.float32)
    np.clip(noisy, -max_action, max_action, out=noisy)
    replace = rng.random(u.shape[0]) < random_eps
    n_replace = int(replace.sum())
    if n_replace:
        # Draw only for the replaced rows; whole rows, so a random action is uniform in the box.
        noisy[replace] = rng.uniform(-max_action, max_action, size=(n_replace, u.shape[1]))
    return noisy[0] if single else noisy
