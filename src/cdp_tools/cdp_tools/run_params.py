"""Expand a stack config into one ROS params file per node of a run.

A stack config is one or more ROS params files keyed by node name (env_node, replay_node,
learner_node, and /** for values every node gets) plus a `run` section read only here
(workers: the number of env nodes). Files are layered the ROS way, the later wins: a base
file per task (config/FetchPush-v4.yaml) and a small one per method on top
(config/methods/cdp.yaml). Parameters a config leaves out take the nodes' own defaults
(their config dataclasses). Env node i is started as env_node_<i>, so its section is
re-keyed, and the values that follow from the worker count are derived here, in one place:
  episodes_per_cycle = workers x n_envs,  test_rollouts = ceil(test_episodes / workers),
  env seeds = seed + 1000 (i + 1),  the replay checkpoint = RUN_DIR/checkpoints/replay.npz,
  per_beta_steps (when not set) = n_epochs x n_cycles x n_batches, so PER's beta reaches 1
  at the end of the run.
Writes RUN_DIR/params/<node>.yaml and the merged config RUN_DIR/config.yaml; prints the
node names, one per line.
Usage: python -m cdp_tools.run_params CONFIG [CONFIG ...] RUN_DIR [--workers K]
           [--set node.param=value ...]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass

import yaml

from cdp_core.training import TrainerConfig

NODES = ("env_node", "replay_node", "learner_node")


class ConfigError(ValueError):
    """A config or --set override the run script cannot use."""


@dataclass
class RunConfig:
    """A stack config's sections after layering and --set overrides (values as the nodes
    will get them; what is absent takes the node's default)."""

    shared: dict  # the /** section: parameters every node gets
    run: dict  # read only here (workers)
    nodes: dict  # env_node, replay_node, learner_node sections

    @property
    def workers(self) -> int:
        return int(self.run.get("workers", 1))

    def param(self, node: str, name: str, default):
        """A node's parameter: its own section, else the shared one, else `default`."""
        return self.nodes[node].get(name, self.shared.get(name, default))

    def learner(self, name: str):
        return self.param("learner_node", name, getattr(TrainerConfig, name))

    @property
    def episodes_per_cycle(self) -> int:
        from cdp_core.rollout import EnvNodeConfig

        return self.workers * int(self.param("env_node", "n_envs", EnvNodeConfig.n_envs))

    def env_steps_per_epoch(self) -> int:
        """Environment steps per training epoch (the task's horizon from its registration)."""
        from cdp_core.envs import horizon_of  # gymnasium: only callers that need T pay for it

        return (int(self.learner("n_cycles")) * self.episodes_per_cycle
                * horizon_of(self.shared["env_id"]))

    def as_yaml(self) -> dict:
        out = {"run": {"ros__parameters": dict(self.run)},
               "/**": {"ros__parameters": dict(self.shared)}}
        out.update({n: {"ros__parameters": dict(v)} for n, v in self.nodes.items()})
        return out


def load_config(paths, overrides: list[str] = (), workers: int | None = None) -> RunConfig:
    """Read one stack config or several layered ones (later files win) and apply
    NODE.PARAM=VALUE overrides (NODE: env_node, replay_node, learner_node, all = the shared
    section, run)."""
    paths = [paths] if isinstance(paths, str) else list(paths)
    cfg = RunConfig({}, {}, {n: {} for n in NODES})
    for path in paths:
        with open(path) as f:
            layer = yaml.safe_load(f) or {}
        unknown = set(layer) - {"run", "/**", *NODES}
        if unknown:
            raise ConfigError(f"{path}: unknown sections {sorted(unknown)}; use run, /**, "
                              f"{', '.join(NODES)}")
        for name, target in (("/**", cfg.shared), ("run", cfg.run), *cfg.nodes.items()):
            target.update((layer.get(name) or {}).get("ros__parameters") or {})
    for item in overrides:
        key, _, value = item.partition("=")
        node, _, param = key.partition(".")
        if not value or not param or node not in (*cfg.nodes, "all", "run"):
            raise ConfigError(f"bad --set {item!r}: use NODE.PARAM=VALUE")
        target = cfg.shared if node == "all" else cfg.run if node == "run" else cfg.nodes[node]
        target[param] = yaml.safe_load(value)
    if workers is not None:
        cfg.run["workers"] = workers
    if cfg.workers < 1:
        raise ConfigError("workers must be >= 1")
    if "env_id" not in cfg.shared:
        raise ConfigError("the config names no task: set env_id in its /** section")
    return cfg


def write_run_params(cfg: RunConfig, run_dir: str) -> list[str]:
    """The per-node params files of a run (and its merged config.yaml); the node names."""
    run_dir = os.path.abspath(run_dir)
    params_dir = os.path.join(run_dir, "params")
    os.makedirs(params_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.yaml"), "w") as f:
        f.write("# The run's config: its layered files and --set overrides, merged.\n")
        yaml.safe_dump(cfg.as_yaml(), f, sort_keys=False)
    names = []

    def write(name, values):
        with open(os.path.join(params_dir, f"{name}.yaml"), "w") as f:
            yaml.safe_dump({name: {"ros__parameters": {**cfg.shared, **values}}}, f,
                           sort_keys=True)
        names.append(name)

    replay = dict(cfg.nodes["replay_node"])
    replay.setdefault("checkpoint_path", os.path.join(run_dir, "checkpoints", "replay.npz"))
    if "per_beta_steps" not in replay:
        replay["per_beta_steps"] = (int(cfg.learner("n_epochs")) * int(cfg.learner("n_cycles"))
                                    * int(cfg.learner("n_batches")))
    write("replay_node", replay)
    learner = dict(cfg.nodes["learner_node"])
    learner["episodes_per_cycle"] = cfg.episodes_per_cycle
    learner["run_dir"] = run_dir
    write("learner_node", learner)
    seed = int(cfg.shared.get("seed", 0))
    for i in range(cfg.workers):
        env = dict(cfg.nodes["env_node"])
        env["seed"] = seed + 1000 * (i + 1)
        env["test_rollouts"] = math.ceil(int(cfg.learner("test_episodes")) / cfg.workers)
        write(f"env_node_{i}", env)
    return names


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="+", metavar="CONFIG ... RUN_DIR")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--set", action="append", default=[],
                    help="override NODE.PARAM=VALUE (NODE: env_node, replay_node, learner_node, "
                         "all, run)")
    args = ap.parse_args(argv)
    if len(args.configs) < 2:
        ap.error("give at least one CONFIG and the RUN_DIR")
    *paths, run_dir = args.configs
    try:
        cfg = load_config(paths, args.set, args.workers)
    except (ConfigError, OSError) as err:
        print(err, file=sys.stderr)
        return 2
    for name in write_run_params(cfg, run_dir):
        print(name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
