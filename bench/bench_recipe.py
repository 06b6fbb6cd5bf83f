"""The recipe search's candidates (config/learners/relabel, explore, targets, recipe) in one
process: each layered on a task's base config, trained by the in-process Trainer
(cdp_core.local.LocalStack, the loop the learner node runs), its test success per epoch and
compute printed.

    scripts/bench.sh recipe [--task FetchReach-v4] [--epochs 2] [--candidates base,recipe]
        [--set all.replay_strategy=...] [--out bench/results/recipe_smoke.json]

On FetchReach (the default) it is a smoke test of the levers end to end: the warm-up and the
initial random steps are scaled to its 1,000 env steps an epoch (`--set` overrides,
applied to every candidate). The search itself goes through the real stack, one seed to
0.32M env steps on FetchPush: `scripts/bench.sh suite run --suite push-recipe` (and
`push-recipe-2x`, the recipe at 199.7 sample-gradients per env step).
"""
from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time

from cdp_core.local import LocalStack
from cdp_core.stack import StackConfig
from cdp_core.training import read_csv
from cdp_tools.results import write_result

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CANDIDATES = ("base", "relabel", "explore", "targets", "recipe")
# On FetchReach (1,000 env steps an epoch): the candidates' warm-up and initial random steps
# scaled down, for the candidates that set them.
REACH_WARMUP = "all.replay_strategy=future=0.4,actual=0.4,warmup=500"
REACH_RANDOM_START = "env_node.initial_random_steps=200"


def run_candidate(task: str, candidate: str, epochs: int, sets: list[str], run_dir: str):
    files = [os.path.join(ROOT, "config", f"{task}.yaml")]
    if candidate != "base":
        files.append(os.path.join(ROOT, "config", "learners", f"{candidate}.yaml"))
    overrides = [f"learner_node.n_epochs={epochs}", "learner_node.tensorboard=false",
                 "learner_node.torch_threads=1"]
    if sets is None:  # FetchReach's scaling, where the candidate sets a warm-up / random start
        given = StackConfig.load(files, run_dir=run_dir)
        sets = ([REACH_WARMUP] if "warmup" in given.shared.replay_strategy else []) + (
            [REACH_RANDOM_START] if given.env.initial_random_steps else [])
    config = StackConfig.load(files, overrides + list(sets), run_dir=run_dir)
    stack = LocalStack(config)
    start = time.monotonic()
    try:
        trainer = stack.trainer(logging.getLogger(f"recipe.{candidate}"))
        try:
            trainer.run()
        finally:
            trainer.close()
    finally:
        stack.close()
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    return {"candidate": candidate, "replay_strategy": config.shared.replay_strategy,
            "random_eps": config.env.random_eps, "noise_eps": config.env.noise_eps,
            "initial_random_steps": config.env.initial_random_steps,
            "target_update_interval": config.trainer.target_update_interval,
            "polyak": config.agent.polyak, "action_l2": config.agent.action_l2,
            "test_success": [r["test_success_rate"] for r in rows],
            "env_steps": [int(r["env_steps"]) for r in rows],
            "sample_gradients_per_step": [r.get("sample_gradients_per_step") for r in rows],
            "wall_s": time.monotonic() - start}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="FetchReach-v4")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--candidates", default=",".join(CANDIDATES))
    ap.add_argument("--set", action="append", default=None, dest="sets",
                    help="an override for every candidate (default on FetchReach: the "
                         "warm-up and initial random steps scaled to its epochs)")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "recipe_smoke.json"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    sets = args.sets if args.sets is not None or args.task == "FetchReach-v4" else []
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for candidate in args.candidates.split(","):
            r = run_candidate(args.task, candidate, args.epochs, sets,
                              os.path.join(tmp, candidate))
            results.append(r)
            print(f"{candidate}: test success {r['test_success']} at env steps "
                  f"{r['env_steps']}, sample-gradients per env step "
                  f"{r['sample_gradients_per_step']}, {r['wall_s']:.0f} s "
                  f"({r['replay_strategy']}, random_eps {r['random_eps']}, initial random "
                  f"{r['initial_random_steps']}, targets every {r['target_update_interval']} "
                  f"by {1 - r['polyak']:.2f}, action_l2 {r['action_l2']})")
    write_result(args.out, {"task": args.task, "epochs": args.epochs,
                            "sets": sets if sets is not None else "FetchReach scaling",
                            "candidates": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
