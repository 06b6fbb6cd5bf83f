"""What one update of each learner costs on this machine, at a task's sizes, side by side:
the compute column of the learner comparison (docs/measurements.md, "Learners").

    scripts/bench.sh learners [--task FetchPush-v4] [--threads 2] [--updates 60]
                              [--out bench/results/learners.json]

Each recipe is an AgentConfig and a batch size; its updates run on fixed random batches of
the task's dimensions (the cost does not depend on the values), interleaved round by round
with the others' so that a machine's drift falls on all alike. Printed per recipe: the
median milliseconds per update, and at the ratio given its learner milliseconds and
sample-gradients per env step, against today's default (baselines' DDPG, 3x256, 40 updates of
2048 per 800 env steps).
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from cdp_core.agent import Agent, AgentConfig
from cdp_core.her import LaterSteps
from cdp_core.spec import EpisodeSpec
from cdp_tools.results import write_result

TASKS = {"FetchPush-v4": (25, 3, 4), "FetchPickAndPlace-v4": (25, 3, 4),
         "HandManipulateBlock-v1": (61, 7, 20), "FetchReach-v4": (10, 3, 4)}

# (name, AgentConfig fields, batch size, updates per env step)
RECIPES = [
    ("ddpg 3x256 (default)", {}, 2048, 40 / 800),
    ("ddpg 3x256 MHER(λ) n=2", {"n_step": 2}, 2048, 40 / 800),
    ("ddpg 3x256 MHER(λ) n=3", {"n_step": 3}, 2048, 40 / 800),
    ("ddpg 3x256 LN", {"layer_norm": True}, 512, 0.25),
    ("td3 3x256 LN", {"algorithm": "td3", "layer_norm": True}, 512, 0.25),
    ("sac 3x256 LN", {"algorithm": "sac", "layer_norm": True}, 512, 0.25),
    ("td3 3x256 LN b256", {"algorithm": "td3", "layer_norm": True}, 256, 0.5),
    ("td3 3x256 LN b1024", {"algorithm": "td3", "layer_norm": True}, 1024, 0.25),
    ("td3 3x512 LN b2048 (mrl-size)", {"algorithm": "td3", "layer_norm": True,
                                       "hidden_size": 512}, 2048, 0.5),
]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="FetchPush-v4", choices=sorted(TASKS))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--updates", type=int, default=60, help="timed updates per recipe")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default="")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    obs, goal, act = TASKS[args.task]
    spec = EpisodeSpec(env_id=args.task, horizon=50, obs_dim=obs, goal_dim=goal, action_dim=act)
    rng = np.random.default_rng(0)
    agents, batches = [], []
    for _, fields, size, _ in RECIPES:
        agent = Agent(spec, AgentConfig(**fields))
        o = rng.normal(size=(size, obs)).astype(np.float32)
        g = rng.normal(size=(size, goal)).astype(np.float32)
        agent.update_normalizers(o, g)
        k = agent.config.n_step - 1  # MHER: each transition's next k steps
        later = None if not k else LaterSteps.of(
            rng.normal(size=(size, k, obs)).astype(np.float32),
            -(rng.random((size, k)) < 0.5).astype(np.float32), rng.integers(0, 50, size), 50)
        batches.append((o, g, rng.uniform(-1, 1, (size, act)).astype(np.float32),
                        o + 0.01, -(rng.random(size) < 0.5).astype(np.float32), None, later))
        agents.append(agent)
        for _ in range(5):  # warm-up: allocator, Adam state
            agent.update(*batches[-1])
    times: list[list[float]] = [[] for _ in RECIPES]
    for _ in range(args.rounds):
        for i, agent in enumerate(agents):
            for _ in range(args.updates // args.rounds):
                start = time.perf_counter()
                agent.update(*batches[i])
                times[i].append(time.perf_counter() - start)
    base_ms = statistics.median(times[0]) * 1000 * RECIPES[0][3]
    print(f"{args.task}, torch {torch.__version__}, {args.threads} threads, median of "
          f"{args.updates} updates each")
    print(f"{'recipe':32s} {'ms/update':>9s} {'upd/step':>8s} {'grads/step':>10s} "
          f"{'learner ms/step':>15s} {'x default':>9s}")
    rows = []
    for (name, fields, size, ratio), t in zip(RECIPES, times):
        ms = statistics.median(t) * 1000
        per_step = ms * ratio
        rows.append({"recipe": name, "config": fields, "batch_size": size,
                     "updates_per_step": ratio, "ms_per_update": ms,
                     "sample_gradients_per_step": size * ratio, "learner_ms_per_step": per_step,
                     "times_default": per_step / base_ms})
        print(f"{name:32s} {ms:9.2f} {ratio:8.3f} {size * ratio:10.0f} {per_step:15.2f} "
              f"{per_step / base_ms:9.2f}")
    if args.out:
        write_result(args.out, {"task": args.task, "threads": args.threads, "recipes": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
