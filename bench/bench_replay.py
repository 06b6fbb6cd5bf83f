"""Replay-method benchmark (CDP and PER against uniform HER), measured in one run:

1. full-stack epoch wall time of cdp and per as ratios to uniform's (real processes through
   scripts/run.sh, the FetchPush config's shape; targets: CDP <= 1.05, PER <= 1.3);
2. V-GMM refit time against buffer size, for Fetch (153-dim) and Hand (707-dim) trajectories,
   with the paper's settings and with the documented bounds (max_fit_samples, max_iter);
3. sampling cost per batch for each method at a full Fetch buffer (and PER's priority update).

Usage: scripts/bench.sh replay [--quick] [--skip-stack] [--stack-only] [--rounds N] [--methods M,...]
                               [--task ENV_ID]
Prints tables and writes bench/results/replay.json (replay-hand.json for a Hand --task).

--task HandManipulate...-v1 runs the full-stack part on a Hand task instead: the paper's
Hand config (config/paper/HandManipulateBlock-v1.yaml) with the task's id, on this machine's
layout (2 env nodes x 2 envs, the paper's batch of 256 a worker: 512, 2 torch threads) with
the paper's density settings, and 20 test episodes an epoch (the same for every method).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


from cdp_core.density import DensityConfig, TrajectoryDensityModel
from cdp_core.episode import EpisodeArrays
from cdp_core.replay import ReplayConfig, ReplayMemory
from cdp_core.spec import EpisodeSpec
from cdp_core.training import read_csv
from cdp_tools.runcmd import run_command

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

FETCH = EpisodeSpec("FetchPush-v4", horizon=50, obs_dim=25, goal_dim=3, action_dim=4)
HAND = EpisodeSpec("HandManipulateBlock-v1", horizon=100, obs_dim=61, goal_dim=7, action_dim=20)


def synthetic_achieved_goals(spec: EpisodeSpec, n: int, rng: np.random.Generator) -> np.ndarray:
    """Achieved-goal trajectories shaped like a learning agent's buffer: most objects stay
    where they start (plus sensor-scale noise), a fifth are pushed along a random direction.
    Quaternion parts (Hand) drift and are renormalised."""
    T1 = spec.horizon + 1
    start = rng.uniform(-0.15, 0.15, (n, 1, spec.goal_dim))
    progress = np.linspace(0, 1, T1)[None, :, None]
    moved = rng.random((n, 1, 1)) < 0.2
    direction = rng.normal(0, 0.1, (n, 1, spec.goal_dim))
    ag = start + moved * progress * direction + rng.normal(0, 1e-3, (n, T1, spec.goal_dim))
    if spec.goal_dim == 7:
        ag[..., 3:] += 1.0
        ag[..., 3:] /= np.linalg.norm(ag[..., 3:], axis=-1, keepdims=True)
    return ag.astype(np.float32)


STACK_METHODS = ("uniform", "cdp", "per")


BREAKDOWN = ("train_s", "wait_batches_s", "wait_episodes_s", "refit_time_s")


def task_args(task: str) -> tuple[list[str], list[str]]:
    """(base config, extra run.sh arguments) of the full-stack part for a task."""
    if not task.startswith("Hand"):
        return [os.path.join(ROOT, "config", f"{task}.yaml")], []
    return ([os.path.join(ROOT, "config", "paper", "HandManipulateBlock-v1.yaml")],
            ["--workers", "2", "--set", f"all.env_id={task}",
             "--set", "learner_node.batch_size=512", "--set", "learner_node.torch_threads=2",
             "--set", "learner_node.test_episodes=20"])


def stack_epochs(tmp: str, variant: str, round_index: int, quick: bool,
                 task: str = "FetchPush-v4") -> list[dict]:
    """Epochs 1.. of one run; variant: a method, optionally with overrides, e.g.
    cdp+replay_node.refit_niceness=10."""
    method, *sets = variant.split("+")
    run_dir = os.path.join(tmp, f"{len(os.listdir(tmp))}-{method}-{round_index}")
    configs, extra = task_args(task)
    for item in sets:
        extra += ["--set", item]
    if method != "uniform":
        configs.append(os.path.join(ROOT, "config", "methods", f"{method}.yaml"))
    cmd = run_command(ROOT, configs, run_dir, {"learner_node.n_cycles": 4 if quick else 15,
                                               "learner_node.n_epochs": 3 if quick else 5},
                      extra)
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    if out.returncode != 0:
        raise RuntimeError(out.stdout + out.stderr)
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    return rows[1:]  # epoch 0 includes start-up


def stack_ratios(rounds: int, quick: bool, task: str = "FetchPush-v4",
                 methods: tuple[str, ...] = STACK_METHODS) -> dict:
    """Epoch times of each method over `rounds` rounds, the method order rotated each round
    so that slow drifts of the machine fall on every method alike."""
    epochs: dict[str, list[float]] = {m: [] for m in methods}
    parts: dict[str, dict[str, list[float]]] = {m: {k: [] for k in BREAKDOWN}
                                                for m in methods}
    per_round: list[dict[str, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            order = methods[r % len(methods):] + methods[: r % len(methods)]
            means = {}
            for m in order:
                rows = stack_epochs(tmp, m, r, quick, task)
                times = [row["epoch_time_s"] for row in rows]
                epochs[m] += times
                for k in BREAKDOWN:
                    parts[m][k] += [row[k] for row in rows]
                means[m] = float(np.mean(times))
                print(f"  round {r} {m:<8} {means[m]:6.1f} s/epoch "
                      f"({', '.join(f'{t:.1f}' for t in times)})", flush=True)
            per_round.append({m: means[m] / means[methods[0]] for m in methods})
    base = float(np.mean(epochs[methods[0]]))
    return {
        "stack_task": task,
        "epoch_times_s": epochs,
        "epoch_s": {m: float(np.mean(t)) for m, t in epochs.items()},
        "epoch_ratio": {m: float(np.mean(t)) / base for m, t in epochs.items()},
        "epoch_ratio_per_round": per_round,
        # Where the learner's epoch went (means): its own updates, waiting for SampleBatch
        # answers, waiting for episodes; and the replay node's refit (beside training).
        "epoch_breakdown_s": {m: {k: float(np.mean(v)) for k, v in parts[m].items()}
                              for m in methods},
    }


def refit_times(spec: EpisodeSpec, sizes: list[int], settings: dict[str, DensityConfig],
                rng: np.random.Generator) -> list[dict]:
    rows = []
    for n in sizes:
        features = synthetic_achieved_goals(spec, n, rng).reshape(n, -1)
        for label, config in settings.items():
            model = TrajectoryDensityModel(config)
            report = model.fit(features)
            start = time.perf_counter()
            model.log_density(features)
            score_s = time.perf_counter() - start
            rows.append({"task": spec.env_id, "dim": features.shape[1], "trajectories": n,
                         "settings": label, "fit_s": report.fit_time_s,
                         "iterations": report.iterations, "converged": report.converged,
                         "score_all_s": score_s})
            print(f"  {spec.env_id:<24} {features.shape[1]:>4}-dim {n:>6} traj  {label:<22} "
                  f"fit {report.fit_time_s:7.2f} s  {report.iterations:3d} it  "
                  f"{'converged' if report.converged else 'max_iter'}  score {score_s:.2f} s",
                  flush=True)
    return rows


def sampling_costs(quick: bool) -> list[dict]:
    rng = np.random.default_rng(0)
    n_episodes = 2000 if quick else 20_000  # a full 1e6-transition Fetch buffer
    ag = synthetic_achieved_goals(FETCH, n_episodes, rng)
    zeros_o = np.zeros((FETCH.horizon + 1, FETCH.obs_dim), np.float32)
    rows = []

    def reward(ag2, g):
        return -(np.linalg.norm(ag2 - g, axis=-1) > 0.05).astype(np.float32)

    for method in ("uniform", "cdp", "per"):
        memory = ReplayMemory(FETCH, reward, ReplayConfig(replay_method=method))
        for i in range(n_episodes):
            memory.add_episode(EpisodeArrays(zeros_o, ag[i], ag[i, 1:], np.zeros((50, 4), np.float32),
                                             np.zeros(50, bool)))
        if method == "cdp":
            memory.refit(0)
        for batch_size in (256, 2048):
            memory.sample(batch_size)
            reps = 50 if quick else 200
            start = time.perf_counter()
            for _ in range(reps):
                batch = memory.sample(batch_size)
            sample_ms = (time.perf_counter() - start) / reps * 1e3
            update_ms = float("nan")
            if method == "per":
                td = rng.random(batch_size)
                start = time.perf_counter()
                for _ in range(reps):
                    memory.update_priorities(batch.slots, batch.t, td)
                update_ms = (time.perf_counter() - start) / reps * 1e3
            rows.append({"method": method, "batch": batch_size, "episodes": n_episodes,
                         "sample_ms": sample_ms, "priority_update_ms": update_ms})
            print(f"  {method:<8} batch {batch_size:>5}: sample {sample_ms:6.3f} ms"
                  + (f", priority update {update_ms:.3f} ms" if method == "per" else ""),
                  flush=True)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--skip-stack", action="store_true", help="skip the full-stack epoch ratios")
    ap.add_argument("--stack-only", action="store_true",
                    help="only the full-stack epoch ratios (no sampling or refit tables)")
    ap.add_argument("--methods", default=",".join(STACK_METHODS),
                    help="full-stack variants, the first the baseline of the ratios: methods, "
                         "each optionally with +NODE.PARAM=VALUE overrides")
    ap.add_argument("--task", default="FetchPush-v4",
                    help="task of the full-stack part (a HandManipulate*-v1 id: the paper's "
                         "Hand config on 2 env nodes)")
    ap.add_argument("--rounds", type=int, default=2,
                    help="full-stack rounds (each runs every method once, order rotated)")
    args = ap.parse_args()
    results: dict = {"machine": f"{os.cpu_count()} cores"}

    if not args.stack_only:
        print("sampling cost per batch (in-process, full buffer):", flush=True)
        results["sampling"] = sampling_costs(args.quick)

        print("refit time against buffer size:", flush=True)
        rng = np.random.default_rng(1)
        paper = DensityConfig()
        fetch_sizes = [1000, 5000] if args.quick else [1000, 5000, 20_000]
        hand_sizes = [1000] if args.quick else [1000, 5000, 10_000, 20_000]
        results["refit"] = refit_times(FETCH, fetch_sizes, {"paper": paper}, rng)
        results["refit"] += refit_times(HAND, hand_sizes, {
            "paper": paper,
            "max_fit_samples=5000": DensityConfig(max_fit_samples=5000),
            "max_iter=20": DensityConfig(max_iter=20),
        }, rng)

    if not args.skip_stack:
        print(f"full-stack epoch time ({args.task}, {args.rounds} rounds):", flush=True)
        methods = tuple(args.methods.split(","))
        results.update(stack_ratios(args.rounds, args.quick, args.task, methods))
        for m in methods:
            rounds = ", ".join(f"{r[m]:.3f}" for r in results["epoch_ratio_per_round"])
            print(f"  {m:<8} {results['epoch_s'][m]:7.1f} s/epoch over "
                  f"{len(results['epoch_times_s'][m])} epochs: ratio to {methods[0]} "
                  f"{results['epoch_ratio'][m]:.3f} (per round: {rounds})", flush=True)
        for m in methods:
            b = results["epoch_breakdown_s"][m]
            print(f"  {m:<8} per epoch: learner updates {b['train_s']:.1f} s, waiting for "
                  f"batches {b['wait_batches_s']:.1f} s, for episodes {b['wait_episodes_s']:.1f}"
                  f" s; refit {b['refit_time_s']:.2f} s", flush=True)
    os.makedirs(os.path.join(ROOT, "bench", "results"), exist_ok=True)
    name = "replay-hand.json" if args.task.startswith("Hand") else "replay.json"
    with open(os.path.join(ROOT, "bench", "results", name), "w") as f:
        json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
