"""Expand a stack config (config/*.yaml) into one ROS params file per node of a run.

The config is an ordinary ROS params file keyed by node name (env_node, replay_node,
learner_node, and /** for shared values) plus a `run` section read only here (workers: the
number of env nodes). Env node i is started as env_node_<i>, so its section is re-keyed, and
the values that follow from the worker count are derived here, in one place:
  episodes_per_cycle = workers x n_envs,  test_rollouts = ceil(test_episodes / workers),
  env seeds = seed + 1000 i.
Prints the node names, one per line.
Usage: python run_params.py CONFIG RUN_DIR [--workers K] [--set node.param=value ...]
"""
from __future__ import annotations

import argparse
import math
import os
import sys

import yaml


def parse_value(text: str):
    return yaml.safe_load(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("run_dir")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--set", action="append", default=[],
                    help="override NODE.PARAM=VALUE (NODE: env_node, replay_node, learner_node, all)")
    args = ap.parse_args(argv)
    with open(args.config) as f:
        config = yaml.safe_load(f) or {}

    def section(name):
        return dict((config.get(name) or {}).get("ros__parameters") or {})

    shared = section("/**")
    run = section("run")
    nodes = {n: section(n) for n in ("env_node", "replay_node", "learner_node")}
    for item in args.set:
        key, _, value = item.partition("=")
        node, _, param = key.partition(".")
        if not value or not param or node not in (*nodes, "all", "run"):
            print(f"bad --set {item!r}: use NODE.PARAM=VALUE", file=sys.stderr)
            return 2
        target = shared if node == "all" else run if node == "run" else nodes[node]
        target[param] = parse_value(value)
    workers = args.workers if args.workers is not None else int(run.get("workers", 1))
    if workers < 1:
        print("workers must be >= 1", file=sys.stderr)
        return 2
    n_envs = int(nodes["env_node"].get("n_envs", 2))
    test_episodes = int(nodes["learner_node"].get("test_episodes", 10))
    seed = int(shared.get("seed", 0))

    params_dir = os.path.join(args.run_dir, "params")
    os.makedirs(params_dir, exist_ok=True)

    def write(name, values):
        with open(os.path.join(params_dir, f"{name}.yaml"), "w") as f:
            yaml.safe_dump({name: {"ros__parameters": {**shared, **values}}}, f, sort_keys=True)
        print(name)

    write("replay_node", nodes["replay_node"])
    learner = dict(nodes["learner_node"])
    learner["episodes_per_cycle"] = workers * n_envs
    learner["run_dir"] = os.path.abspath(args.run_dir)
    write("learner_node", learner)
    for i in range(workers):
        env = dict(nodes["env_node"])
        env["seed"] = seed + 1000 * (i + 1)
        env["test_rollouts"] = math.ceil(test_episodes / workers)
        write(f"env_node_{i}", env)
    return 0


if __name__ == "__main__":
    sys.exit(main())
