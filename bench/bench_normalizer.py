"""What trimming the most extreme episodes does to the normalizers, on a recorded run's
genuine episodes and with a handful of in-bound extreme ones added.

    python -m cdp_tools.bag export RUN_DIR/bag episodes.npz
    scripts/bench.sh normalizer episodes.npz [--trims 0,5,10,20] [--out bench/results/normalizer.json]

The episodes go through the normalizers in their recorded order, 16 a cycle, each
contributing T HER-relabelled samples as in the learner (cdp_core.her.normalizer_blocks;
the relabelling draws are the same for every trim). Printed per epoch (800 episodes): for each
trim, the largest |std / plain std - 1| and |mean - plain mean| / plain std over the
dimensions, where plain is trim 0 (HER's statistics). Then the attack: `--poison` episodes
with every value at the task's bounds (observations at +max_abs_observation, goals at
+max_abs_goal) inserted after the first epoch, and the same measures against the run
without them, for trim 0 and the trims given.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from cdp_core.her import normalizer_blocks, relabel_probability
from cdp_core.normalizer import RunningNormalizer
from cdp_core.spec import TaskSpec
from cdp_tools.results import write_result

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CYCLE = 16
EPOCH = 800


def relabelled(arrays, rng, future_p):
    """Per cycle: (o, g) blocks of shape (episodes, T, dim), drawn once for all trims."""
    o, ag, g, u = (arrays[k] for k in ("observations", "achieved_goals", "desired_goals",
                                       "actions"))
    no_reward = lambda achieved, goal: np.zeros(len(goal))  # noqa: E731 (unused here)
    for start in range(0, len(u), CYCLE):
        sl = slice(start, start + CYCLE)
        yield normalizer_blocks(o[sl], ag[sl], g[sl], u[sl], future_p, no_reward, rng)


def difference(norm, ref):
    """(largest |std/ref std - 1|, largest |mean - ref mean| / ref std) over dimensions."""
    return (float(np.abs(norm.std / ref.std - 1).max()),
            float((np.abs(norm.mean - ref.mean) / ref.std).max()))


def run(cycles, trims, poison=None, eps=0.01):
    """Feeds every trim's (obs, goal) normalizers; returns them and per-epoch snapshots."""
    dims = cycles[0][0].shape[2], cycles[0][1].shape[2]
    norms = {t: [RunningNormalizer(d, eps, trim=t) for d in dims] for t in trims}
    epochs = []
    for k, (o, g) in enumerate(cycles):
        if poison is not None and k * CYCLE == EPOCH:
            for obs_norm, goal_norm in norms.values():
                obs_norm.update(poison[0])
                goal_norm.update(poison[1])
        for obs_norm, goal_norm in norms.values():
            obs_norm.update(o)
            goal_norm.update(g)
        if ((k + 1) * CYCLE) % EPOCH == 0 or k == len(cycles) - 1:
            epochs.append({t: [(n.mean.copy(), n.std.copy()) for n in pair]
                           for t, pair in norms.items()})
    return norms, epochs


class Snapshot:
    def __init__(self, mean, std):
        self.mean, self.std = mean, std


def compare(epochs_a, epochs_b, t_a, t_b):
    """Per epoch: the worst of obs and goal differences of trim t_a in a against t_b in b."""
    rows = []
    for a, b in zip(epochs_a, epochs_b):
        worst = [difference(Snapshot(*a[t_a][i]), Snapshot(*b[t_b][i])) for i in (0, 1)]
        rows.append((max(w[0] for w in worst), max(w[1] for w in worst)))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episodes", help="an npz written by `python -m cdp_tools.bag export`")
    ap.add_argument("--trims", default="0,5,10,20")
    ap.add_argument("--poison", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "normalizer.json"))
    args = ap.parse_args(argv)
    trims = sorted({0, *(int(t) for t in args.trims.split(","))})
    with np.load(args.episodes, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    if "task_spec" not in arrays:
        print("the npz holds no task_spec (export it from a bag the stack recorded)",
              file=sys.stderr)
        return 2
    bounds = TaskSpec.from_dict(json.loads(str(arrays["task_spec"]))).episode
    cycles = list(relabelled(arrays, np.random.default_rng(args.seed),
                             relabel_probability("future", 4)))
    T, obs_dim = arrays["actions"].shape[1], arrays["observations"].shape[2]
    goal_dim = arrays["achieved_goals"].shape[2]
    poison = (np.full((args.poison, T, obs_dim), bounds.max_abs_observation),
              np.full((args.poison, T, goal_dim), bounds.max_abs_goal))
    _, clean = run(cycles, trims)
    _, attacked = run(cycles, trims, poison)
    result = {"episodes_file": os.path.abspath(args.episodes), "env_id": str(arrays["env_id"]),
              "episodes": int(len(arrays["actions"])), "poison_episodes": args.poison,
              "poison_values": [bounds.max_abs_observation,
                                                bounds.max_abs_goal],
              "genuine_vs_plain": {}, "poisoned_vs_clean": {}}
    print(f"{result['env_id']}: {result['episodes']} recorded episodes, {EPOCH} an epoch")
    print("genuine episodes, each trim against plain (trim 0): max |std ratio - 1|, "
          "max |mean shift| in plain stds")
    for t in trims[1:]:
        rows = compare(clean, clean, t, 0)
        result["genuine_vs_plain"][t] = rows
        print(f"  trim {t:2d}: " + "  ".join(f"{s:.2f}/{m:.2f}" for s, m in rows))
    print(f"{args.poison} episodes at the bounds after epoch 0, each trim against itself "
          "without them")
    for t in trims:
        rows = compare(attacked, clean, t, t)
        result["poisoned_vs_clean"][t] = rows
        print(f"  trim {t:2d}: " + "  ".join(f"{s:.3g}/{m:.3g}" for s, m in rows))
    write_result(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
