"""Expand a stack config (config/*.yaml) into one ROS params file per node of a run.

The config is an ordinary ROS params file keyed by node name (env_node, replay_node,
learner_node, and /** for shared values) plus a `run` section read only here (workers: the
number of env nodes). Env node i is started as env_node_<i>, so its section is re-keyed, and
the values that follow from the worker count are derived here, in one place:
  episodes_per_cycle = workers x n_envs,  test_rollouts = ceil(test_episodes / workers),
  env seeds = seed + 1000 i,  the replay checkpoint = RUN_DIR/checkpoints/replay.npz.
Prints the node names, one per line.
Usage: python run_params.py CONFIG RUN_DIR [--workers K] [--set node.param=value ...]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass

import yaml


def parse_value(text: str):
    return yaml.safe_load(text)


class ConfigError(ValueError):
    """A config or --set override the run script cannot use."""


@dataclass
class RunConfig:
    """A stack config's sections after --set overrides (values as the nodes will get them)."""

    shared: dict  # the /** section: parameters every node gets
    run: dict  # read only here (workers)
    nodes: dict  # env_node, replay_node, learner_node sections

    @property
    def workers(self) -> int:
        return int(self.run.get("workers", 1))

    @property
    def episodes_per_cycle(self) -> int:
        return self.workers * int(self.nodes["env_node"].get("n_envs", 2))

    def learner(self, name: str, default):
        return self.nodes["learner_node"].get(name, default)

    def env_steps_per_epoch(self) -> int:
        """Environment steps per training epoch (the task's horizon from its registration)."""
        from cdp_core.envs import horizon_of  # gymnasium: only callers that need T pay for it

        return (int(self.learner("n_cycles", 50)) * self.episodes_per_cycle
                * horizon_of(self.shared["env_id"]))


def load_config(path: str, overrides: list[str] = (), workers: int | None = None) -> RunConfig:
    """Read a stack config and apply NODE.PARAM=VALUE overrides (NODE: env_node,
    replay_node, learner_node, all = the shared section, run)."""
    with open(path) as f:
        config = yaml.safe_load(f) or {}

    def section(name):
        return dict((config.get(name) or {}).get("ros__parameters") or {})

    cfg = RunConfig(section("/**"), section("run"),
                    {n: section(n) for n in ("env_node", "replay_node", "learner_node")})
    for item in overrides:
        key, _, value = item.partition("=")
        node, _, param = key.partition(".")
        if not value or not param or node not in (*cfg.nodes, "all", "run"):
            raise ConfigError(f"bad --set {item!r}: use NODE.PARAM=VALUE")
        target = cfg.shared if node == "all" else cfg.run if node == "run" else cfg.nodes[node]
        target[param] = parse_value(value)
    if workers is not None:
        cfg.run["workers"] = workers
    if cfg.workers < 1:
        raise ConfigError("workers must be >= 1")
    return cfg


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("run_dir")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--set", action="append", default=[],
                    help="override NODE.PARAM=VALUE (NODE: env_node, replay_node, learner_node, all)")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, args.set, args.workers)
    except ConfigError as err:
        print(err, file=sys.stderr)
        return 2
    test_episodes = int(cfg.learner("test_episodes", 10))
    seed = int(cfg.shared.get("seed", 0))

    params_dir = os.path.join(args.run_dir, "params")
    os.makedirs(params_dir, exist_ok=True)

    def write(name, values):
        with open(os.path.join(params_dir, f"{name}.yaml"), "w") as f:
            yaml.safe_dump({name: {"ros__parameters": {**cfg.shared, **values}}}, f,
                           sort_keys=True)
        print(name)

    replay = dict(cfg.nodes["replay_node"])
    replay.setdefault("checkpoint_path",
                      os.path.join(os.path.abspath(args.run_dir), "checkpoints", "replay.npz"))
    write("replay_node", replay)
    learner = dict(cfg.nodes["learner_node"])
    learner["episodes_per_cycle"] = cfg.episodes_per_cycle
    learner["run_dir"] = os.path.abspath(args.run_dir)
    write("learner_node", learner)
    for i in range(cfg.workers):
        env = dict(cfg.nodes["env_node"])
        env["seed"] = seed + 1000 * (i + 1)
        env["test_rollouts"] = math.ceil(test_episodes / cfg.workers)
        write(f"env_node_{i}", env)
    return 0


if __name__ == "__main__":
    sys.exit(main())
