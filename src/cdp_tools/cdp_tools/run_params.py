"""Write a run's per-node ROS params files from its config (cdp_core.stack.StackConfig).

The config (layered files and --set overrides) is checked before any node starts: an unknown
key fails with the closest valid name, a shared value set for one node only, a derived value
set by hand, a wrong type or a value out of range fails with the reason. Every node's file
holds all its parameters, the derived ones included (StackConfig.node_params).
Writes RUN_DIR/params/<node>.yaml and the merged config RUN_DIR/config.yaml, creates the
run's key RUN_DIR/run.key unless it has one (a resumed run; a host given the key of a
multi-host run), and prints the node names, one per line. The params files are keyed by the
nodes' full names in the run's namespace (cdp_core.auth.namespace_of).
Usage: python -m cdp_tools.run_params CONFIG [CONFIG ...] RUN_DIR [--workers K]
           [--set node.param=value ...]
"""
from __future__ import annotations

import argparse
import os
import sys

import yaml

from cdp_core.auth import KEY_FILE, RunKeyError, ensure_run_key, load_run_key, namespace_of
from cdp_core.stack import ConfigError, StackConfig

__all__ = ["ConfigError", "StackConfig", "write_run_params", "read_node_params", "main"]


def write_run_params(stack: StackConfig, run_dir: str) -> list[str]:
    """The per-node params files of a run (and its merged config.yaml); the node names."""
    run_dir = os.path.abspath(run_dir)
    params_dir = os.path.join(run_dir, "params")
    os.makedirs(params_dir, exist_ok=True)
    namespace = namespace_of(ensure_run_key(run_dir))
    with open(os.path.join(run_dir, "config.yaml"), "w") as f:
        f.write("# The run's config: its layered files and --set overrides, merged.\n")
        yaml.safe_dump(stack.as_yaml(), f, sort_keys=False)
    names = []
    for name, params in stack.node_params().items():
        with open(os.path.join(params_dir, f"{name}.yaml"), "w") as f:
            yaml.safe_dump({f"{namespace}/{name}": {"ros__parameters": params}}, f,
                           sort_keys=True)
        names.append(name)
    return names


def read_node_params(run_dir: str, node: str) -> dict:
    """The parameters write_run_params wrote for a node (its file's one section)."""
    with open(os.path.join(run_dir, "params", f"{node}.yaml")) as f:
        (section,) = yaml.safe_load(f).values()
    return section["ros__parameters"]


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
        stack = StackConfig.load(paths, args.set, args.workers, run_dir=run_dir)
    except ConfigError as err:
        print(f"config refused: {err}", file=sys.stderr)
        return 2
    try:
        names = write_run_params(stack, run_dir)
    except RunKeyError as err:
        print(f"run key refused: {err}", file=sys.stderr)
        return 2
    for name in names:
        print(name)
    for note in stack.notes:
        print(f"[run] WARNING {note}", file=sys.stderr)
    if stack.drivers:
        key_file = os.path.join(os.path.abspath(run_dir), KEY_FILE)
        print(f"[run] the run's robot drivers ({', '.join(stack.drivers)}) deliver "
              f"{stack.episodes_per_cycle - stack.workers * stack.env.n_envs} episodes a cycle: "
              f"start each as node NAME with --ros-args -r __node:=NAME -r "
              f"__ns:={namespace_of(load_run_key(key_file))} -p run_key_file:={key_file} "
              "(docs/contract.md)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
