"""Learning curves from progress.csv files: test success against environment steps and epochs.

    ros2 run cdp_tools plot RUN_DIR [RUN_DIR ...] [--out PREFIX] [--label NAME ...]

With one run the curves of that run; with several runs under one label (e.g. seeds of one
method), their mean with its 95% confidence band (exact bootstrap of the mean over seeds,
cdp_tools.results.mean_curve_band) and, dotted, the min-max range. Writes PREFIX_steps.png and PREFIX_epochs.png
(default PREFIX: the first run's folder + /curves).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from collections import OrderedDict

from cdp_core.training import read_csv
from cdp_tools.results import mean_curve_band


def load(run: str) -> list[dict[str, float]]:
    path = run if run.endswith(".csv") else os.path.join(run, "progress.csv")
    rows = read_csv(path)
    if not rows:
        raise ValueError(f"{path} has no epochs yet")
    return rows


def plot_groups(groups: "OrderedDict[str, list[list[dict]]]", out_prefix: str,
                title: str = "") -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for x, xlabel in (("env_steps", "environment steps"), ("epoch", "epoch")):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for label, runs in groups.items():
            xs, mean, low, high, lowest, highest = mean_curve_band(runs, x)
            many = len(runs) > 1
            line, = ax.plot(xs, mean, marker=".",
                            label=f"{label}: mean of {len(runs)} seeds" if many else label)
            if many:
                ax.fill_between(xs, low, high, color=line.get_color(), alpha=0.25,
                                label=f"{label}: 95% CI of the mean (bootstrap over seeds)")
                for edge in (lowest, highest):
                    ax.plot(xs, edge, color=line.get_color(), lw=0.8, ls=":",
                            label=f"{label}: min-max over seeds" if edge is lowest else None)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("test success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize="small")
        if title:
            ax.set_title(title)
        fig.tight_layout()
        path = f"{out_prefix}_{'steps' if x == 'env_steps' else 'epochs'}.png"
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def plot_correlation(seeds: "OrderedDict[int, list[dict]]", path: str, title: str) -> str:
    """Each seed's per-epoch Pearson r between complementary density and |TD error| of the
    trajectories a CDP learner trained on (the paper's Figure 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for seed, run in seeds.items():
        ax.plot([r["epoch"] for r in run], [r.get("density_td_correlation", math.nan)
                                            for r in run], marker=".", label=f"seed {seed}")
    ax.axhline(0, color="grey", lw=0.5)
    ax.set_xlabel("epoch")
    ax.set_ylabel("Pearson r (complementary density, |TD|)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="learning-curve PNGs from progress.csv files")
    ap.add_argument("runs", nargs="+", help="run folders (or progress.csv files)")
    ap.add_argument("--label", action="append", default=None,
                    help="label per run; runs sharing a label are averaged (default: folder)")
    ap.add_argument("--out", default=None, help="output path prefix")
    ap.add_argument("--title", default="")
    args = ap.parse_args(argv)
    labels = args.label or [os.path.basename(os.path.normpath(r)) for r in args.runs]
    if len(labels) != len(args.runs):
        print("give one --label per run", file=sys.stderr)
        return 2
    groups: OrderedDict[str, list] = OrderedDict()
    try:
        for run, label in zip(args.runs, labels):
            groups.setdefault(label, []).append(load(run))
    except (OSError, ValueError) as err:
        print(f"plot: {err}", file=sys.stderr)
        return 1
    first = args.runs[0] if not args.runs[0].endswith(".csv") else os.path.dirname(args.runs[0])
    for path in plot_groups(groups, args.out or os.path.join(first, "curves"), args.title):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
