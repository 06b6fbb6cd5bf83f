"""A/B of a FetchPush-v4 stack epoch: this checkout against another one (a baseline commit),
runs alternating in one bench run on this machine, so that both see the same load.

    scripts/bench.sh ab --baseline /path/to/checkout [--pairs 2] [--cycles 10] [--epochs 3]
                        [--out bench/results/ab.json] [--this-args=--record]

Each run is `scripts/run.sh config/FetchPush-v4.yaml` of its own checkout with the same
overrides (n_cycles an epoch, n_epochs), on a ROS domain of its own; epoch 0 (start-up)
is left out. Prints each run's epoch times, both means and their ratio (this / baseline),
and writes the figures to --out (bench/results/ab.json). The baseline checkout must have been set up
(scripts/setup.sh) and is not changed.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np

from cdp_core.training import read_csv
from cdp_tools.results import write_result
from cdp_tools.runcmd import run_command

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def commit_of(checkout: str) -> str:
    out = subprocess.run(["git", "-C", checkout, "rev-parse", "--short=12", "HEAD"],
                         capture_output=True, text=True)
    return out.stdout.strip() or "unknown"


def one_run(checkout: str, run_dir: str, cycles: int, epochs: int, domain: int,
            extra: list[str] = ()) -> list[float]:
    """Epoch times (s) of epochs 1.. of one run of `checkout`'s stack."""
    cmd = run_command(checkout, ["config/FetchPush-v4.yaml"], run_dir,
                      {"learner_node.n_cycles": cycles, "learner_node.n_epochs": epochs}, extra)
    # The checkout's own environment: no variable of this process's venv leaks into it.
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("AMENT", "COLCON", "CDP_", "_ROS_WHEELS"))
           and k not in ("PYTHONPATH", "LD_LIBRARY_PATH", "VIRTUAL_ENV", "CMAKE_PREFIX_PATH")}
    env["PATH"] = ":".join(p for p in env.get("PATH", "").split(":") if ".venv" not in p)
    env["ROS_DOMAIN_ID"] = str(domain)
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
    if out.returncode != 0:
        raise RuntimeError(f"{checkout}: run failed\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    rows = read_csv(os.path.join(run_dir, "progress.csv"))
    return [r["epoch_time_s"] for r in rows[1:]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="the other checkout (set up)")
    ap.add_argument("--pairs", type=int, default=2, help="baseline/this runs, alternating")
    ap.add_argument("--cycles", type=int, default=10, help="cycles an epoch")
    ap.add_argument("--epochs", type=int, default=3, help="epochs a run (epoch 0 left out)")
    ap.add_argument("--domain", type=int, default=71, help="ROS domain of the first run")
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "results", "ab.json"),
                    help="where the figures go (JSON)")
    ap.add_argument("--this-args", default="",
                    help="run.sh arguments of this side only, e.g. --this-args=--record "
                         "(with --baseline . an A/B of one option)")
    args = ap.parse_args(argv)
    baseline = os.path.abspath(args.baseline)
    sides = {"baseline": baseline, "this": ROOT}
    times: dict[str, list[list[float]]] = {"baseline": [], "this": []}
    with tempfile.TemporaryDirectory() as tmp:
        for pair in range(args.pairs):
            for k, (name, checkout) in enumerate(sides.items()):
                run_dir = os.path.join(tmp, f"{name}{pair}")
                epochs = one_run(checkout, run_dir, args.cycles, args.epochs,
                                 args.domain + 2 * pair + k,
                                 args.this_args.split() if name == "this" else [])
                times[name].append(epochs)
                print(f"[ab] {name} ({commit_of(checkout)}) run {pair}: epochs "
                      + ", ".join(f"{t:.2f}" for t in epochs) + " s", flush=True)
    means = {name: float(np.mean([t for run in runs for t in run])) for name, runs in times.items()}
    result = {"baseline": baseline, "baseline_commit": commit_of(baseline),
              "this_commit": commit_of(ROOT), "cycles_per_epoch": args.cycles,
              "epochs_per_run": args.epochs, "this_args": args.this_args,
              "epoch_s": times, "mean_epoch_s": means,
              "ratio_this_over_baseline": means["this"] / means["baseline"]}
    print(f"[ab] mean epoch: baseline {means['baseline']:.2f} s, this {means['this']:.2f} s, "
          f"ratio {result['ratio_this_over_baseline']:.3f}")
    write_result(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
