"""One description of a run, derived once (no ROS): StackConfig.

A run is K env nodes, the replay node and the learner. Its config is one or more ROS params
files keyed by section, layered the ROS way (a later file wins), plus NODE.PARAM=VALUE
overrides (scripts/run.sh --set):

    run           workers: the number of env nodes; drivers, driver_episodes_per_cycle: the
                  run's robot drivers (episode senders that are not our env nodes) and the
                  episodes a cycle they deliver in all (docs/contract.md)
    /**           the values every node shares (cdp_core.config.SharedConfig); `all` in --set
    env_node      EnvNodeConfig
    replay_node   ReplayNodeConfig and ReplayConfig (density.* for its DensityConfig)
    learner_node  TrainerConfig, AgentConfig and LearnerNodeConfig

Every key must name a field of its section (a typo fails with the closest valid name), a
shared value can be set only in /** (so no node can hold another value than the rest), each
value must have its field's type and range, and the values that follow from others are
derived here and nowhere else (node_params writes them into each node's parameters):

    episodes_per_cycle = workers x n_envs + driver_episodes_per_cycle
    test_rollouts = ceil(test_episodes / workers) (with no env node, the drivers run the tests)
    env node i's seed  = seed + 1000 (i + 1), + 7919 x restarts when it is restarted
    its test worker's  = its seed + 1_000_003  checkpoint_path = RUN_DIR/checkpoints/replay.npz
    per_beta_steps (unless set) = the run's updates, n_epochs x n_cycles x n_batches or
        floor(updates_per_step x its env steps) (PER's beta reaches 1 at the end)
    the replay node's max_epoch = n_epochs - 1 (a RefitDensity for a later epoch is refused)
    every node's run_key_file = RUN_DIR/run.key, episode_senders = env_node_0..K-1
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import os
import signal
from dataclasses import dataclass, field, fields

import yaml

from .training import updates_due
from .auth import KEY_FILE
from .config import (BUILTIN_REPLAY_METHODS, METHOD_SETTINGS_PREFIX,
                     TEST_SEED_OFFSET, AgentConfig, EnvNodeConfig, LearnerNodeConfig, ReplayConfig,
                     ReplayNodeConfig, RunIdentityConfig, SharedConfig, TrainerConfig,
                     YAML_FORM, shared_names)

SECTIONS: dict[str, tuple[type, ...]] = {
    "env_node": (EnvNodeConfig, RunIdentityConfig),
    "replay_node": (ReplayNodeConfig, ReplayConfig, RunIdentityConfig),
    "learner_node": (TrainerConfig, AgentConfig, LearnerNodeConfig, RunIdentityConfig),
}
NODE_SECTIONS = tuple(SECTIONS)
SHARED = tuple(f.name for f in fields(SharedConfig))
RUN_KEYS = ("workers", "drivers", "driver_episodes_per_cycle")
DERIVED = {
    ("learner_node", "episodes_per_cycle"): "run.workers x env_node.n_envs + "
                                             "run.driver_episodes_per_cycle",
    ("learner_node", "run_dir"): "the run folder (scripts/run.sh --run-dir)",
    ("env_node", "test_rollouts"): "learner_node.test_episodes shared out over run.workers",
    ("replay_node", "max_epoch"): "learner_node.n_epochs",
    **{(section, "run_key_file"): "the run folder (RUN_DIR/run.key, made at the run's start)"
       for section in ("env_node", "replay_node", "learner_node")},
    **{(section, "episode_senders"): "run.workers and run.drivers (the run's env nodes "
                                     "and robot drivers)"
       for section in ("env_node", "replay_node", "learner_node")},
}
FIXED = {("learner_node", "max_action"): "the task's (every supported action space is [-1, 1])"}

ENV_SEED_STRIDE = 1000  # env node i: seed + 1000 (i + 1)
RESTART_SEED_STRIDE = 7919  # a prime: a restarted env node's seeds never meet another node's


class ConfigError(ValueError):
    """A config or override that cannot describe a run; the message says why."""


def check_task_of(env_id: str, env_config: EnvNodeConfig, where: str) -> None:
    """ConfigError unless the env nodes can make env_id and state its TaskSpec (a goal env
    whose success can be told): found before any node starts, not by four crashes of each."""
    from .envs import make_env  # gymnasium: only a check of the task pays for it

    try:
        env = make_env(env_id, env_kwargs=env_config.task.kwargs)
        try:
            env_config.task.task_of(env, env_id)
        finally:
            env.close()
    except ValueError as err:
        raise ConfigError(f"{where}: {err}") from None


def check_preload(preload: str, where: str) -> tuple[str, list[str]]:
    """The preload bags as absolute paths (the nodes may run elsewhere in the tree), and a
    note for each bag that is cut short (what the run will take from it); ConfigError
    unless each is a bag that holds Episodes, and one that a cut leaves none of."""
    from .bag import BagError, read_metadata, readable_counts
    from .config import bag_paths

    paths, notes = [], []
    for path in bag_paths(preload):
        try:
            info = read_metadata(path)
            counts, cut = readable_counts(path)
        except BagError as err:
            raise ConfigError(f"{where}: {err}") from None
        episode_topics = [t.name for t in info.topics.values() if t.type == "cdp_msgs/msg/Episode"]
        if not episode_topics:
            raise ConfigError(f"{where}: {path} holds no cdp_msgs/msg/Episode topic "
                              f"(its topics: {', '.join(info.topics) or 'none'})")
        if cut is not None:
            episodes = sum(counts.get(t, 0) for t in episode_topics)
            if not episodes:
                raise ConfigError(f"{where}: {cut.describe(path)}; no episode of it can be read")
            notes.append(f"preload: {cut.describe(path)}; the run takes its {episodes} intact "
                         "episodes")
        paths.append(os.path.abspath(path))
    return ",".join(paths), notes


def env_seed(seed: int, index: int, restarts: int = 0) -> int:
    """The seed of env node `index` of a run seeded `seed`, after `restarts` restarts."""
    return restarted_seed(seed + ENV_SEED_STRIDE * (index + 1), restarts)


# What stops a node of the run, and the run itself: Ctrl-C's SIGINT, and SIGTERM (run.sh's
# stop of its supervisor, `timeout`, a service manager).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

# A node's exit statuses for a full disk, which the supervisor tells from a crash:
# EXIT_DISK_FULL, it could not go on (a write it cannot do without, at its start): started
# again once the run folder has room, never counted as a failure; EXIT_UNSAVED, the learner
# trained to the end but could not write its results in time: the run ends, named.
EXIT_DISK_FULL = 75  # EX_TEMPFAIL
EXIT_UNSAVED = 74  # EX_IOERR
# The /diagnostics key under which a node names the writes that fail now ("" when none).
WRITE_FAULT_KEY = "write_fault"

ENV_NODE_PREFIX = "env_node_"


def env_node_name(index: int) -> str:
    """The name of a run's env node `index` (the run script starts env_node_0 ... _{K-1})."""
    return f"{ENV_NODE_PREFIX}{index}"


def is_env_node(name: str) -> bool:
    return name.startswith(ENV_NODE_PREFIX)


def restarted_seed(node_seed: int, restarts: int) -> int:
    """An env node's seed after `restarts` restarts (a fresh stream each: a restarted node
    does not repeat the episodes of its first life)."""
    return node_seed + RESTART_SEED_STRIDE * restarts


def seed_of_tester(node_seed: int) -> int:
    """The seed of an env node's test worker."""
    return node_seed + TEST_SEED_OFFSET


# ---- the parameters of a section, from its dataclasses ----------------------------------

def _field_default(f: dataclasses.Field):
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


@dataclass(frozen=True)
class Param:
    """One parameter: its dotted name, the dataclass that holds it, its default and how a
    YAML value of another type may be written into it (config.YAML_FORM)."""

    name: str
    owner: type
    default: object
    yaml_form: str = ""

    @classmethod
    def of(cls, f: dataclasses.Field, name: str, owner: type) -> "Param":
        return cls(name, owner, _field_default(f), f.metadata.get(YAML_FORM, ""))


def section_params(section: str) -> dict[str, Param]:
    """{parameter name: Param} of a node section: every field of its dataclasses, nested
    dataclass fields as `field.subfield` (density.n_components), and the shared values the
    node declares (set in /** only)."""
    out: dict[str, Param] = {}

    def add(cls, owner, prefix=""):
        for f in fields(cls):
            default = _field_default(f)
            if dataclasses.is_dataclass(default):
                add(type(default), owner, f"{prefix}{f.name}.")
            else:
                out.setdefault(prefix + f.name, Param.of(f, prefix + f.name, owner))

    for cls in SECTIONS[section]:
        add(cls, cls)
    declared = shared_names(section)
    for f in fields(SharedConfig):  # every node declares these from SharedConfig
        if f.name in declared:
            out.setdefault(f.name, Param.of(f, f.name, SharedConfig))
    return out


def _suggest(key: str, valid) -> str:
    close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.6)
    return f' (did you mean {close[0]}?)' if close else ""


def _coerce(where: str, value, default, yaml_form: str = ""):
    """value as the type of its field's default (or in the field's YAML form), or
    ConfigError."""
    kind = type(default)
    if kind is bool:
        if isinstance(value, bool):
            return value
    elif kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif kind is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif kind is str:
        if isinstance(value, str):
            return value
        if (yaml_form == "list" and isinstance(value, list)
                and all(isinstance(v, str) for v in value)):
            return ",".join(value)
        if yaml_form == "json" and isinstance(value, dict):
            import json

            return json.dumps(value)
    elif kind is list:
        if isinstance(value, list) and all(isinstance(v, str) for v in value):
            return list(value)
    name = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
            list: "a list of strings"}.get(kind, kind.__name__)
    raise ConfigError(f"{where} must be {name}, not {value!r}")


def _nest(flat: dict) -> dict:
    """{'density.n_components': 3, 'seed': 0} -> {'density': {'n_components': 3}, 'seed': 0}"""
    out: dict = {}
    for key, value in flat.items():
        head, dot, rest = key.partition(".")
        if dot:
            out.setdefault(head, {})[rest] = value
        else:
            out[key] = value
    return out


def _flatten(config, prefix: str = "") -> dict:
    out = {}
    for f in fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out.update(_flatten(value, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = copy.copy(value)
    return out


def _build(cls, values: dict, section: str):
    """cls from the flat values of its own fields (others ignored); a value out of range
    fails with the dataclass's reason, named by its section."""
    own = {f.name for f in fields(cls)}
    nested = _nest({k: v for k, v in values.items() if k.partition(".")[0] in own})
    try:
        return cls(**nested)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{section}: {err}") from None


# ---- the run's description ---------------------------------------------------------------

@dataclass
class StackConfig:
    """A run, described once: the shared values, the worker layout and every node's
    config, with each derived value filled in. Build it with StackConfig.load (config files
    and overrides) or StackConfig.from_sections (dicts); node_params() gives each node's
    parameters and LocalStack runs it in one process."""

    shared: SharedConfig = field(default_factory=SharedConfig)
    workers: int = 1
    drivers: list[str] = field(default_factory=list)
    env: EnvNodeConfig = field(default_factory=EnvNodeConfig)
    replay_node: ReplayNodeConfig = field(default_factory=ReplayNodeConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    learner_node: LearnerNodeConfig = field(default_factory=LearnerNodeConfig)
    identity: RunIdentityConfig = field(default_factory=RunIdentityConfig)
    given: dict = field(default_factory=dict)
    """The sections as the config files and overrides gave them (the run's config.yaml)."""
    notes: list[str] = field(default_factory=list)
    method_settings: dict = field(default_factory=dict)
    """The replay method's own settings as the replay node's parameters (method.<field>:
    value), for a method from a package that has settings (cdp_core.samplers)."""
    """What the person starting the run must know that is no error (a cut preload bag and
    what is taken from it); the run script prints them."""

    # -- building --

    @classmethod
    def load(cls, paths, overrides=(), workers: int | None = None,
             run_dir: str = "runs/latest", check_task: bool = True) -> "StackConfig":
        """Layer config files (later wins), apply NODE.PARAM=VALUE overrides (NODE: a node
        section, `all` for /**, or `run`) and derive the rest; ConfigError says what is wrong
        and where, before any node starts."""
        paths = [paths] if isinstance(paths, str) else list(paths)
        given = {name: {} for name in ("run", "/**", *NODE_SECTIONS)}
        origin: dict[tuple[str, str], str] = {}
        for path in paths:
            try:
                with open(path) as f:
                    layer = yaml.safe_load(f) or {}
            except OSError as err:
                raise ConfigError(f"cannot read config {path}: {err.strerror}") from None
            except yaml.YAMLError as err:
                raise ConfigError(f"{path} is not valid YAML: {err}") from None
            if not isinstance(layer, dict):
                raise ConfigError(f"{path}: a config maps sections to ros__parameters")
            for name, body in layer.items():
                if name not in given:
                    raise ConfigError(f"{path}: unknown section {name!r}{_suggest(str(name), given)};"
                                      f" the sections are run, /**, {', '.join(NODE_SECTIONS)}")
                params = (body or {}).get("ros__parameters") if isinstance(body, dict) else None
                if not isinstance(params, dict):
                    raise ConfigError(f"{path}: section {name!r} holds no ros__parameters mapping")
                for key, value in params.items():
                    given[name][str(key)] = value
                    origin[(name, str(key))] = path
        for item in overrides:
            key, eq, text = item.partition("=")
            node, dot, param = key.partition(".")
            section = {"all": "/**"}.get(node, node)
            if not eq or not text or not dot or not param or section not in given:
                raise ConfigError(f"bad --set {item!r}: use NODE.PARAM=VALUE with NODE one of "
                                  f"{', '.join(NODE_SECTIONS)}, all (every node) or run")
            try:
                given[section][param] = yaml.safe_load(text)
            except yaml.YAMLError as err:
                raise ConfigError(f"bad --set {item!r}: {err}") from None
            origin[(section, param)] = f"--set {item}"
        if workers is not None:
            given["run"]["workers"] = workers
            origin[("run", "workers")] = "--workers"
        return cls.from_sections(given, run_dir=run_dir, origin=origin, check_task=check_task)

    @classmethod
    def from_sections(cls, given: dict, run_dir: str = "runs/latest", origin: dict | None = None,
                      check_task: bool = True) -> "StackConfig":
        """From {section: {param: value}} (the sections of load); see load."""
        origin = origin or {}
        given = {name: dict(given.get(name) or {}) for name in ("run", "/**", *NODE_SECTIONS)}

        def where(section, key):
            src = origin.get((section, key))
            return f"{section}.{key}" + (f" ({src})" if src else "")

        for key in given["run"]:
            if key not in RUN_KEYS:
                raise ConfigError(f"unknown parameter {where('run', key)}"
                                  f"{_suggest(key, RUN_KEYS)}; run holds {', '.join(RUN_KEYS)}")
        for key in given["/**"]:
            if key not in SHARED:
                home = [s for s in NODE_SECTIONS if key in section_params(s)]
                raise ConfigError(
                    f"{where('/**', key)} is not a value the nodes share"
                    + (f": it is {home[0]}'s, set it in that section" if home
                       else f"{_suggest(key, SHARED)}; shared values are {', '.join(SHARED)}"))
        for section in NODE_SECTIONS:
            valid = section_params(section)
            for key in given[section]:
                if key in SHARED:
                    raise ConfigError(
                        f"{where(section, key)}: {key} is shared by every node of a run (the "
                        "replay node's batches and the learner's statistics must agree), so it "
                        f"is set once, in the /** section (--set all.{key}=...), not per node")
                if (section, key) in DERIVED:
                    raise ConfigError(f"{where(section, key)} is derived, not set: it follows "
                                      f"from {DERIVED[(section, key)]}")
                if (section, key) in FIXED:
                    raise ConfigError(f"{where(section, key)} is not a parameter: it is "
                                      f"{FIXED[(section, key)]}")
                if section == "replay_node" and key.startswith(METHOD_SETTINGS_PREFIX):
                    continue  # the method's own: checked once the method is loaded
                if key not in valid:
                    raise ConfigError(f"unknown parameter {where(section, key)}"
                                      f"{_suggest(key, valid)}")
                given[section][key] = _coerce(where(section, key), given[section][key],
                                              valid[key].default, valid[key].yaml_form)
        shared = {f.name: Param.of(f, f.name, SharedConfig) for f in fields(SharedConfig)}
        shared_values = {k: _coerce(where("/**", k), v, shared[k].default, shared[k].yaml_form)
                         for k, v in given["/**"].items()}
        workers_value = _coerce(where("run", "workers"), given["run"].get("workers", 1), 1)
        drivers = _coerce(where("run", "drivers"), given["run"].get("drivers", []), [])
        driver_episodes = _coerce(where("run", "driver_episodes_per_cycle"),
                                  given["run"].get("driver_episodes_per_cycle", 0), 0)
        if workers_value < (0 if drivers else 1):
            raise ConfigError(f"{where('run', 'workers')} must be >= 1, not {workers_value}"
                              + ("" if drivers else " (0 only for a run of robot drivers: "
                                 "run.drivers)"))
        if bool(drivers) != (driver_episodes > 0) or driver_episodes < 0:
            raise ConfigError(f"{where('run', 'drivers')} and {where('run', 'driver_episodes_per_cycle')}"
                              " go together: name the drivers and the episodes a cycle they "
                              f"deliver in all (> 0), not {drivers} and {driver_episodes}")
        bad = [d for d in drivers if not d.isidentifier() or is_env_node(d)
               or d in NODE_SECTIONS]
        if bad or len(set(drivers)) != len(drivers):
            raise ConfigError(f"{where('run', 'drivers')}: driver names must be distinct ROS node "
                              f"names, none of the stack's own, not {drivers}")
        if "env_id" not in shared_values:
            raise ConfigError("the config names no task: set env_id in its /** section")
        try:
            shared = SharedConfig(**shared_values)
        except ValueError as err:
            raise ConfigError(f"/**: {err}") from None
        notes: list[str] = []
        if shared.preload:
            preload, notes = check_preload(shared.preload, where("/**", "preload"))
            shared = dataclasses.replace(shared, preload=preload)

        method = given["replay_node"].get("replay_method", ReplayConfig.replay_method)
        given_settings = {k[len(METHOD_SETTINGS_PREFIX):]: v
                          for k, v in given["replay_node"].items()
                          if k.startswith(METHOD_SETTINGS_PREFIX)}
        method_values: dict = {}
        if method not in BUILTIN_REPLAY_METHODS or given_settings:
            # sklearn: only for a method from elsewhere, or settings given to one of ours
            from .samplers import SAMPLERS, method_settings, sampler_class

            if method not in SAMPLERS and ":" not in method:
                raise ConfigError(f"{where('replay_node', 'replay_method')}: unknown "
                                  f"replay_method {method!r}{_suggest(method, SAMPLERS)}; "
                                  f"the methods are {', '.join(SAMPLERS)}, and one from a "
                                  "package is written package.module:Class")
            try:
                sampler = sampler_class(method)
                valid = ({} if sampler.settings is None else
                         {f.name: Param.of(f, METHOD_SETTINGS_PREFIX + f.name, sampler.settings)
                          for f in fields(sampler.settings)})
                for name, value in given_settings.items():
                    if name in valid:  # an unknown one: method_settings names it
                        given_settings[name] = _coerce(
                            where("replay_node", valid[name].name), value, valid[name].default,
                            valid[name].yaml_form)
                settings = method_settings(sampler, given_settings)
            except ValueError as err:
                raise ConfigError(f"{where('replay_node', 'replay_method')}: {err}") from None
            if settings is not None:
                method_values = {METHOD_SETTINGS_PREFIX + k: v
                                 for k, v in dataclasses.asdict(settings).items()}

        run_dir = os.path.abspath(run_dir)
        common = dataclasses.asdict(shared)
        env_values = {**common, **given["env_node"]}
        env = _build(EnvNodeConfig, env_values, "env_node")
        if check_task and workers_value:  # with no env node the task is the drivers'
            check_task_of(shared.env_id, env, where('/**', 'env_id'))
        learner_values = {**common, **given["learner_node"]}
        trainer = _build(TrainerConfig, {**learner_values, "run_dir": run_dir,
                                         "episodes_per_cycle": (workers_value * env.n_envs
                                                                + driver_episodes)},
                         "learner_node")
        env = dataclasses.replace(
            env, test_rollouts=math.ceil(trainer.test_episodes / max(1, workers_value)))
        replay_values = {**common, **given["replay_node"]}
        replay_values.setdefault("checkpoint_path",
                                 os.path.join(run_dir, "checkpoints", "replay.npz"))
        replay_values["max_epoch"] = trainer.n_epochs - 1
        if "per_beta_steps" not in replay_values:
            if trainer.updates_per_step > 0:
                from .envs import horizon_of  # gymnasium: only for a ratio-paced learner

                steps = (trainer.n_epochs * trainer.n_cycles * trainer.episodes_per_cycle
                         * horizon_of(shared.env_id))
                updates = updates_due(steps, trainer.updates_per_step)
            else:
                updates = trainer.n_epochs * trainer.n_cycles * trainer.n_batches
            replay_values["per_beta_steps"] = max(1, updates)
        identity = RunIdentityConfig(
            run_key_file=os.path.join(run_dir, KEY_FILE),
            episode_senders=",".join([env_node_name(i) for i in range(workers_value)] + drivers))
        return cls(shared=shared, workers=workers_value, drivers=drivers, env=env,
                   identity=identity,
                   replay_node=_build(ReplayNodeConfig, replay_values, "replay_node"),
                   replay=_build(ReplayConfig, replay_values, "replay_node"),
                   trainer=trainer, agent=_build(AgentConfig, learner_values, "learner_node"),
                   learner_node=_build(LearnerNodeConfig, learner_values, "learner_node"),
                   given={k: v for k, v in given.items()}, notes=notes,
                   method_settings=method_values)

    # -- what follows from it --

    @property
    def episodes_per_cycle(self) -> int:
        return self.trainer.episodes_per_cycle

    def env_seed(self, index: int, restarts: int = 0) -> int:
        return env_seed(self.shared.seed, index, restarts)

    def env_node_names(self) -> list[str]:
        return [env_node_name(i) for i in range(self.workers)]

    def env_steps_per_epoch(self) -> int:
        """Environment steps per training epoch (the task's horizon from its registration)."""
        from .envs import horizon_of  # gymnasium: only callers that need T pay for it

        return self.trainer.n_cycles * self.episodes_per_cycle * horizon_of(self.shared.env_id)

    def node_params(self) -> dict[str, dict]:
        """{node name: its parameters}: every parameter each node declares, derived values
        included, in the order the run starts them (replay node, learner, env nodes)."""
        shared = _flatten(self.shared)
        replay = {**_flatten(self.replay_node), **_flatten(self.replay), **self.method_settings}
        agent = _flatten(self.agent)
        agent.pop("max_action")
        learner = {**_flatten(self.trainer), **agent, **_flatten(self.learner_node)}
        identity = _flatten(self.identity)
        out = {"replay_node": {**shared, **replay, **identity},
               "learner_node": {**shared, **learner, **identity}}
        env_shared = {k: shared[k] for k in shared_names("env_node")}
        for i, name in enumerate(self.env_node_names()):
            out[name] = {**env_shared, **_flatten(self.env), "seed": self.env_seed(i),
                         **identity}
        return out

    def as_yaml(self) -> dict:
        """The config as given (files and overrides merged), keyed as a params file."""
        return {name: {"ros__parameters": dict(values)} for name, values in self.given.items()}
