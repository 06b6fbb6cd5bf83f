"""How goals drawn from the whole buffer meet CDP's per-trajectory priorities.

    scripts/bench.sh relabel_cdp [--env FetchPush-v4] [--episodes 400] [--batches 200]
        [--strategy future=0.4,actual=0.4,real=0.2] [--out bench/results/relabel_cdp.json]

A replay memory with CDP is filled with episodes of uniformly random actions, refitted once
(the V-GMM on the whole buffer, as at an epoch end), then asked for batches of 256 with the
mix. CDP's trajectory probabilities choose the transitions (o, u, o2, the reward's ag_{t+1});
an actual or achieved goal is drawn from any stored episode uniformly, so only the goal is
foreign. Printed: the share of goals taken from another episode than the transition's; the
mean replay probability, times the number of stored episodes (1 = uniform), of the
transitions' trajectories and of the foreign goals' episodes; the share of each that
moved the object (the rare trajectories CDP favours: |ag_T - ag_0| > the task's 0.05); and
for each goal source the share of its transitions rewarded 0 (the goal reached at t+1).
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from cdp_core.config import ReplayConfig, SharedConfig
from cdp_core.her import BUFFER_SOURCES, GOAL_SOURCES
from cdp_core.replay import ReplayMemory
from cdp_core.rollout import RolloutWorker
from cdp_tools.results import write_result

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MOVED = 0.05


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="FetchPush-v4")
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--batches", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--strategy", default="future=0.4,actual=0.4,real=0.2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "relabel_cdp.json"))
    args = ap.parse_args(argv)

    worker = RolloutWorker(args.env, 2, args.seed)
    spec = worker.spec
    shared = SharedConfig(env_id=args.env, seed=args.seed, replay_strategy=args.strategy)
    memory = ReplayMemory(spec, worker.task.success,
                          ReplayConfig(replay_method="cdp",
                                       capacity_transitions=args.episodes * spec.horizon),
                          shared=shared)
    start = time.monotonic()
    while memory.buffer.size < args.episodes:
        batch = worker.collect(None)
        for i in range(worker.n_envs):
            memory.add_episode(batch.episode(i))
    worker.close()
    collect_s = time.monotonic() - start
    report = memory.refit(0)
    n = memory.buffer.size
    probs = memory.probabilities()[:n] * n
    ag = memory.buffer.ag[:n]
    moved = np.linalg.norm(ag[:, -1] - ag[:, 0], axis=-1) > MOVED

    foreign, own_p, goal_p, own_moved, goal_moved = [], [], [], [], []
    by_source = {name: 0 for name in GOAL_SOURCES}
    reached = {name: 0 for name in GOAL_SOURCES}
    for _ in range(args.batches):
        b = memory.sample(args.batch_size)
        for code, name in enumerate(GOAL_SOURCES):
            by_source[name] += int((b.goal_source == code).sum())
            reached[name] += int((b.r[b.goal_source == code] == 0).sum())
        from_buffer = np.isin(b.goal_source, [GOAL_SOURCES.index(s) for s in BUFFER_SOURCES])
        other = b.goal_slot != b.slots
        foreign.append(other.mean())
        own_p.append(probs[b.slots].mean())
        own_moved.append(moved[b.slots].mean())
        if from_buffer.any():
            goal_p.append(probs[b.goal_slot[from_buffer]].mean())
            goal_moved.append(moved[b.goal_slot[from_buffer]].mean())
    result = {
        "env": args.env, "episodes": n, "strategy": memory.her.replay_strategy,
        "batches": args.batches, "batch_size": args.batch_size, "collect_s": collect_s,
        "refit": report.message, "max_probability_x_n": float(probs.max()),
        "episodes_moved_object": float(moved.mean()),
        "goal_sources": {k: v / (args.batches * args.batch_size) for k, v in by_source.items()},
        "reward_0_share_by_source": {k: reached[k] / v for k, v in by_source.items() if v},
        "foreign_goal_share": float(np.mean(foreign)),
        "transition_probability_x_n": float(np.mean(own_p)),
        "buffer_goal_probability_x_n": float(np.mean(goal_p)) if goal_p else None,
        "transitions_from_moved": float(np.mean(own_moved)),
        "buffer_goals_from_moved": float(np.mean(goal_moved)) if goal_moved else None,
    }
    for key, value in result.items():
        print(f"{key}: {value}")
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
