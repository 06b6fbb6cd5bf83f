"""Replay methods: which stored transitions a batch holds. The contract, in one place.

A sampler sees the replay memory only through a MemoryView (sizes, the task's horizon, the
replay config, trajectory features) and never locks anything: ReplayMemory owns the lock and
calls every method below with it held, except `refit_compute`, which it calls without the
lock so that storing and sampling go on during a long fit. One refit runs at a time (the
memory refuses a second).

    stored(slot)                 an episode was written to `slot` (new or overwriting)
    draw(batch_size, rng)        -> Draw: slots, time steps, optional importance weights
                                    and the method's own per-transition extras (by name)
    update_priorities(s, t, td)  the learner's |TD errors| (PER); the memory has checked
                                    shapes, finiteness, signs and bounds already
    probabilities()              (capacity,) replay probability per slot, if the method has them
    refit_begin(epoch)           -> work for refit_compute, or a RefitReport when there is
                                    nothing to fit (a uniform method, too few episodes)
    refit_compute(work)          -> a result (no lock: a V-GMM fit takes seconds to minutes)
    refit_commit(epoch, work, result) -> RefitReport (swap the result in)
    state() / check_state(...) / restore(...)   the sampler's part of a checkpoint

A new method is one Sampler subclass, named in a config by where it lives:
`replay_method: package.module:Class` (importable where the replay node runs). Its settings,
if it has any, are a dataclass named by the class's `settings` attribute: they are the replay
node's parameters `method.<field>`, checked like every other parameter, and the sampler gets
them as `self.settings`. `register_sampler(name, cls)` gives a class a short name in one
process (tests, LocalStack). UniformSampler (DDPG+HER), CdpSampler (+
Curiosity-Driven Prioritization) and PerSampler (+ Prioritized Experience Replay) are the
three shipped.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .config import METHOD_SETTINGS_PREFIX, ReplayConfig
from .density import TrajectoryDensityModel, complementary_density, log_sum_density
from .her import sample_uniform
from .priorities import RankPrioritizer
from .sumtree import PrioritizedTransitionSampler


class RequestRefused(ValueError):
    """A sampling, priority or refit request that cannot be served; the message says why."""


class NothingStoredYet(RequestRefused):
    """A well-formed batch request that came before the first episode was stored: not the
    requester's fault (a learner sees episodes on the topic as the replay node does, and may
    ask first), so it is answered "not yet" rather than logged as a rejection."""


@dataclass
class RefitReport:
    stored_episodes: int
    stored_transitions: int
    fit_time_s: float = 0.0
    fit_iterations: int = 0
    converged: bool = False
    effective_components: int = 0
    fit_samples: int = 0
    lower_bound: float = 0.0
    log_density_min: float = 0.0
    log_density_mean: float = 0.0
    log_density_max: float = 0.0
    max_probability: float = 0.0
    effective_trajectories: float = 0.0
    fitted: bool = False
    message: str = ""
    success: bool = True
    """False: the refit was asked of a buffer it cannot serve (e.g. an empty one)."""


@dataclass
class Draw:
    """A sampler's answer to draw(): which transitions, and what the learner needs with them."""

    slots: np.ndarray
    t: np.ndarray
    weights: np.ndarray | None = None
    """Importance weights (PER); None: all 1."""
    extras: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    """The method's own per-transition values by name, batch_size each: they travel with the
    batch (SampleBatch extra_names/extra_values) for the learner's reports. CDP:
    COMPLEMENTARY_DENSITY."""


COMPLEMENTARY_DENSITY = "complementary_density"
"""CDP's extra: the complementary density of each transition's trajectory, which the learner
correlates with its TD errors (EpochStats)."""


class MemoryView(Protocol):
    """What a sampler may read of the replay memory."""

    capacity: int  # episodes the buffer holds at most
    horizon: int  # steps per episode (T)
    config: ReplayConfig
    method: str

    @property
    def size(self) -> int: ...  # episodes stored now (slots 0..size-1)

    @property
    def transitions(self) -> int: ...  # size x horizon

    @property
    def stored_total(self) -> int: ...  # episodes ever stored (slot = index % capacity)

    def trajectory_features(self, slots: np.ndarray | None = None) -> np.ndarray: ...


class Sampler:
    """The contract (see the module docstring), with uniform replay as its behaviour."""

    fits_model = False
    """refit fits a model, which a checkpoint does not keep (a restored buffer is refitted)."""
    keeps_td_priorities = False
    """update_priorities is served (else the memory refuses the request)."""

    settings: type | None = None
    """The dataclass of the method's own settings (parameters method.<field>), or None."""

    def __init__(self, memory: MemoryView, settings=None):
        self.memory = memory
        self.settings = settings

    def stored(self, slot: int) -> None:
        pass

    def draw(self, batch_size: int, rng: np.random.Generator) -> Draw:
        slots, t = sample_uniform(self.memory.size, self.memory.horizon, batch_size, rng)
        return Draw(slots, t)

    def update_priorities(self, slots: np.ndarray, t: np.ndarray, td_errors: np.ndarray) -> None:
        raise RequestRefused(f"replay_method {self.memory.method!r} keeps no TD priorities")

    def probabilities(self) -> np.ndarray:
        raise RequestRefused(f"replay_method {self.memory.method!r} keeps no trajectory "
                             "priorities")

    def refit_begin(self, epoch: int):
        m = self.memory
        return RefitReport(m.size, m.transitions,
                           message=f"epoch {epoch}: {m.method} replay fits no model")

    def refit_compute(self, work):
        return None

    def refit_commit(self, epoch: int, work, result) -> RefitReport:
        raise NotImplementedError  # only reached when refit_begin returned work

    def state(self) -> tuple[dict, dict]:
        """(arrays, metadata) for a checkpoint."""
        return {}, {}

    def check_state(self, arrays: dict, meta: dict, n: int) -> str:
        """Why a checkpoint's sampler state cannot be restored ('' if it can)."""
        return ""

    def restore(self, arrays: dict, meta: dict, n: int) -> None:
        """Load `state`, after the buffer is restored with n episodes."""


class UniformSampler(Sampler):
    """DDPG+HER: every stored transition equally likely."""


class CdpSampler(Sampler):
    """CDP (the paper's Method): trajectories drawn with probability proportional to the rank
    of their complementary density under a V-GMM fitted on the whole buffer at each epoch
    end; the time step within a trajectory uniform, as HER's. Uniform until the first fit.
    The model is not checkpointed: a restored buffer is refitted (fits_model)."""

    fits_model = True

    def __init__(self, memory: MemoryView, settings=None):
        super().__init__(memory, settings)
        capacity = memory.capacity
        self.density = TrajectoryDensityModel(memory.config.density)
        self.prioritizer = RankPrioritizer(capacity, memory.config.rank_exponent)
        self.complementary = np.full(capacity, np.nan, np.float32)
        self.log_normalizer: float | None = None
        # Slots stored since the last refit and not yet scored: they are scored together
        # before the next draw (one model call and one re-rank per burst of episodes
        # instead of one per episode; each re-rank is O(N log N)).
        self.unscored = np.zeros(capacity, bool)

    def stored(self, slot: int) -> None:
        self.prioritizer.set_size(self.memory.size)
        if self.log_normalizer is not None:
            self.unscored[slot] = True

    def _score_unscored(self) -> None:
        """Score the episodes stored since the last refit by the current model, on the
        scale of that refit."""
        slots = np.flatnonzero(self.unscored)
        if not slots.size:
            return
        self.unscored[slots] = False
        log_density = self.density.log_density(self.memory.trajectory_features(slots))
        comp = complementary_density(log_density, self.log_normalizer)
        self.prioritizer.assign(slots, comp, log_density)
        self.complementary[slots] = comp

    def probabilities(self) -> np.ndarray:
        self._score_unscored()
        return self.prioritizer.probabilities()

    def draw(self, batch_size: int, rng: np.random.Generator) -> Draw:
        self._score_unscored()
        slots = self.prioritizer.sample(batch_size, rng)
        t = rng.integers(0, self.memory.horizon, batch_size)
        extras = ({COMPLEMENTARY_DENSITY: self.complementary[slots]}
                  if self.log_normalizer is not None else {})
        return Draw(slots, t, None, extras)

    def refit_begin(self, epoch: int):
        m = self.memory
        n_components = m.config.density.n_components
        if m.size == 0:
            return RefitReport(0, 0, success=False,
                               message=f"epoch {epoch}: the buffer is empty; nothing to fit")
        if m.size < n_components:
            return RefitReport(
                m.size, m.transitions,
                message=f"epoch {epoch}: {m.size} stored trajectories are too few to fit a "
                        f"{n_components}-component density model")
        return m.size, m.stored_total, m.trajectory_features().copy()

    def refit_compute(self, work):
        _, _, features = work
        fit = self.density.fit(features)
        return fit, self.density.log_density(features)

    def refit_commit(self, epoch: int, work, result) -> RefitReport:
        size, stored_before, _ = work
        fit, log_density = result
        m = self.memory
        full = np.empty(m.size, np.float64)
        full[:size] = log_density
        # Episodes stored during the fit (new slots or overwritten ones): score them too.
        stored_since = m.stored_total - stored_before
        if stored_since:
            changed = np.unique((stored_before + np.arange(stored_since)) % m.capacity)
            full[changed] = self.density.log_density(m.trajectory_features(changed))
        comp = complementary_density(full)
        self.unscored[:] = False  # every filled slot is scored above
        self.prioritizer.set_size(m.size)
        snapshot = self.prioritizer.refresh(np.arange(m.size), comp, full)
        self.complementary[: m.size] = comp
        self.log_normalizer = log_sum_density(full)
        probs = snapshot.probs
        return RefitReport(
            m.size, m.transitions, fit_time_s=fit.fit_time_s, fit_iterations=fit.iterations,
            converged=fit.converged, effective_components=fit.effective_components,
            fit_samples=fit.fit_samples, lower_bound=fit.lower_bound,
            log_density_min=float(full.min()), log_density_mean=float(full.mean()),
            log_density_max=float(full.max()), max_probability=float(probs.max()),
            effective_trajectories=float(1.0 / np.square(probs).sum()), fitted=True,
            message=(f"epoch {epoch}: fitted on {fit.fit_samples} trajectories in "
                     f"{fit.fit_time_s:.2f} s, {fit.iterations} iterations"
                     + ("" if fit.converged else " (not converged)")
                     + "".join(f"; sklearn: {w}" for w in fit.warnings[:2])))

    def restore(self, arrays: dict, meta: dict, n: int) -> None:
        self.prioritizer.set_size(n)


class PerSampler(Sampler):
    """PER (Schaul et al. 2016, proportional) over stored transitions: priority
    (|TD| + eps)^alpha from the learner's TD errors, importance weights with beta annealed
    to 1; new transitions at the largest priority so far."""

    keeps_td_priorities = True

    def __init__(self, memory: MemoryView, settings=None):
        super().__init__(memory, settings)
        c = memory.config
        self.max_td = c.per_max_td or float(memory.horizon)
        self.per = PrioritizedTransitionSampler(memory.capacity * memory.horizon, c.per_alpha,
                                                c.per_beta0, c.per_beta_steps, c.per_eps)

    def stored(self, slot: int) -> None:
        T = self.memory.horizon
        self.per.add(slot * T + np.arange(T))

    def draw(self, batch_size: int, rng: np.random.Generator) -> Draw:
        T = self.memory.horizon
        index, w = self.per.sample(batch_size, self.memory.transitions, rng)
        return Draw(index // T, index % T, w.astype(np.float32))

    def update_priorities(self, slots: np.ndarray, t: np.ndarray, td_errors: np.ndarray) -> None:
        self.per.update_priorities(slots * self.memory.horizon + t,
                                   np.minimum(td_errors, self.max_td))

    def state(self) -> tuple[dict, dict]:
        index = np.arange(self.memory.size * self.memory.horizon)
        return ({"per_priorities": self.per.tree.get(index)},
                {"per_max_priority": self.per.max_priority, "per_steps": self.per.steps})

    def check_state(self, arrays: dict, meta: dict, n: int) -> str:
        pri = arrays.get("per_priorities")
        expected = (n * self.memory.horizon,)
        if pri is None or pri.shape != expected:
            return f"per_priorities is {'missing' if pri is None else pri.shape}, expected {expected}"
        if not (np.isfinite(pri).all() and (pri > 0).all()):
            return "PER priorities must be finite and positive"
        return ""

    def restore(self, arrays: dict, meta: dict, n: int) -> None:
        self.per.restore(arrays["per_priorities"], meta["per_max_priority"], meta["per_steps"])


SAMPLERS: dict[str, type[Sampler]] = {"uniform": UniformSampler, "cdp": CdpSampler,
                                      "per": PerSampler}


def register_sampler(name: str, cls: type[Sampler]) -> None:
    """Make a replay method available by name (replay_method: NAME) in this process."""
    if not (isinstance(cls, type) and issubclass(cls, Sampler)):
        raise TypeError(f"{cls!r} is not a Sampler subclass")
    if name in SAMPLERS and SAMPLERS[name] is not cls:
        raise ValueError(f"replay method {name!r} is already registered ({SAMPLERS[name].__name__})")
    SAMPLERS[name] = cls


def sampler_class(method: str) -> type[Sampler]:
    """The Sampler class a replay_method names: a registered name (uniform, cdp, per, ...)
    or `package.module:Class`, imported. ValueError with the reason otherwise."""
    if method in SAMPLERS:
        return SAMPLERS[method]
    module_name, colon, class_name = method.partition(":")
    if not colon:
        raise ValueError(f"unknown replay_method {method!r}: the named methods are "
                         f"{', '.join(SAMPLERS)}, and one from a package is written "
                         "package.module:Class")
    if not module_name or not class_name.isidentifier():
        raise ValueError(f"replay_method {method!r}: write package.module:Class")
    import importlib

    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"replay_method {method!r}: cannot import {module_name} ({err}); "
                         "it must be importable where the replay node runs (PYTHONPATH or "
                         "an installed package)") from None
    cls = getattr(module, class_name, None)
    if not (isinstance(cls, type) and issubclass(cls, Sampler)):
        raise ValueError(f"replay_method {method!r}: {module_name} has no Sampler subclass "
                         f"{class_name} (a method is a subclass of cdp_core.samplers.Sampler)")
    if cls.settings is not None and not dataclasses.is_dataclass(cls.settings):
        raise ValueError(f"replay_method {method!r}: {class_name}.settings must be a dataclass "
                         f"or None, not {cls.settings!r}")
    return cls


def method_settings(cls: type[Sampler], values: dict):
    """cls's settings from {field: value} (None for a method without settings); ValueError
    naming an unknown field, or the settings' own reason for a bad value."""
    if cls.settings is None:
        if values:
            raise ValueError(f"{cls.__name__} has no settings, so {METHOD_SETTINGS_PREFIX}"
                             f"{next(iter(values))} is not a parameter")
        return None
    known = {f.name for f in dataclasses.fields(cls.settings)}
    for name in values:
        if name not in known:
            raise ValueError(f"{METHOD_SETTINGS_PREFIX}{name} is not a setting of "
                             f"{cls.__name__}; its settings are "
                             + ", ".join(METHOD_SETTINGS_PREFIX + k for k in sorted(known)))
    try:
        return cls.settings(**values)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{cls.__name__}'s settings: {err}") from None


def settings_from_params(method: str, params: dict):
    """The settings of replay_method `method` from parameters named method.<field> (others
    in params ignored): what LocalStack does with StackConfig.method_settings."""
    values = {k[len(METHOD_SETTINGS_PREFIX):]: v for k, v in params.items()
              if k.startswith(METHOD_SETTINGS_PREFIX)}
    return method_settings(sampler_class(method), values)
