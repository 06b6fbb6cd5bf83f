"""Preloading a run: FetchPush-v4 started from a finished run's bag against a fresh run of the
same seed, steps of the run's own interaction to 50% (and 90%) test success, side by side.

    scripts/bench.sh preload --bag SOURCE_RUN/bag --run-dir DIR [--seed 0] [--epochs 8]
        [--fresh DIR/progress.csv | --run-fresh] [--existing] [--out bench/results/preload.json]

The preloaded run is `scripts/run.sh config/FetchPush-v4.yaml --set all.preload=BAG` (the
shipped config, seed --seed, stopping after the first epoch at 90%); the fresh one is run the
same way without the preload (--run-fresh), or read from an earlier run of that seed and
config (--fresh; its commit is reported). Env steps count only each run's own episodes; the
bag's are reported beside them.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys

from cdp_core.bag import read_metadata
from cdp_core.training import read_csv
from cdp_tools.results import write_result
from cdp_tools.runcmd import run_command

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def first_at(rows: list[dict], level: float) -> float | None:
    return next((float(r["env_steps"]) for r in rows if r["test_success_rate"] >= level), None)


def run(run_dir: str, seed: int, epochs: int, extra: list[str]) -> list[dict]:
    cmd = run_command(ROOT, ["config/FetchPush-v4.yaml"], run_dir,
                      {"all.seed": seed, "learner_node.n_epochs": epochs,
                       "learner_node.stop_success": 0.9}, extra)
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"run failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return read_csv(os.path.join(run_dir, "progress.csv"))


def code_of(run_dir: str) -> str:
    try:
        with open(os.path.join(run_dir, "code_version")) as f:  # "<time> start <commit>"
            return f.readline().split()[-1]
    except (OSError, IndexError):
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bag", required=True, help="a finished run's bag (scripts/run.sh --record)")
    ap.add_argument("--run-dir", required=True, help="folder of the preloaded run (new)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=8)
    side = ap.add_mutually_exclusive_group(required=True)
    side.add_argument("--fresh", help="progress.csv of a fresh run of the same seed and config")
    side.add_argument("--run-fresh", action="store_true", help="run the fresh one too")
    ap.add_argument("--existing", action="store_true",
                    help="read the preloaded run in --run-dir instead of running it")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "preload.json"))
    args = ap.parse_args(argv)
    bag = read_metadata(args.bag)
    episodes = sum(t.count for t in bag.topics.values() if t.type == "cdp_msgs/msg/Episode")
    if args.existing:
        preloaded = read_csv(os.path.join(args.run_dir, "progress.csv"))
    else:
        preloaded = run(args.run_dir, args.seed, args.epochs,
                        ["--set", f"all.preload={args.bag}"])
    if args.run_fresh:
        fresh_dir = args.run_dir.rstrip("/") + "-fresh"
        fresh = run(fresh_dir, args.seed, args.epochs * 3, [])
    else:
        fresh_dir = os.path.dirname(os.path.abspath(args.fresh))
        fresh = read_csv(args.fresh)
    result = {"bag": os.path.abspath(args.bag), "bag_episodes": episodes, "seed": args.seed}
    for name, rows, folder in (("preloaded", preloaded, args.run_dir), ("fresh", fresh, fresh_dir)):
        result[name] = {"run_dir": os.path.abspath(folder), "code": code_of(folder),
                        "success": [r["test_success_rate"] for r in rows],
                        "env_steps": [r["env_steps"] for r in rows],
                        "steps_to_50": first_at(rows, 0.5), "steps_to_90": first_at(rows, 0.9)}
        print(f"[preload] {name} ({result[name]['code']}): test success "
              + ", ".join(f"{s:.2f}" for s in result[name]["success"])
              + f"; 50% at {result[name]['steps_to_50']}, 90% at {result[name]['steps_to_90']}")
    print(f"[preload] the bag holds {episodes} episodes")
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
