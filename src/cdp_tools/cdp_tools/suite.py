"""Experiment suite: method x task x seed through the real stack, and the paper's tables/plots.

    scripts/bench.sh suite all    [--suite NAME]   # run what is left, then report
    scripts/bench.sh suite run    [--suite NAME] [--only METHOD|TASK ...] [--max-runs N]
    scripts/bench.sh suite report [--suite NAME] [--out docs/results/NAME] [--from-archive]

`run` goes through the runs of a suite in order, each with scripts/run.sh in its own folder
runs/suite-NAME/<task>/<method>/seed<k>/ (config, per-epoch CSV, checkpoints, logs).
Resumable: a finished run is skipped, a run stopped mid-way continues from its last
checkpoint (--resume), so a long suite can be run in parts (--max-runs, --only) or stopped
with Ctrl-C at any time. Each run is capped at the suite's environment steps.

`report` aggregates whatever has finished into PNG learning curves (test success against
environment steps and against epochs: the mean over seeds with its 95% bootstrap band and the
min-max range), the paper's Table 1
layout (best and final test success, training wall time), the sample-efficiency table
(environment steps to first reach 50/90/99% mean test success, and HER's steps over CDP's),
and the density/TD-error correlation over training, plus a results page (results.md). The
statistics are cdp_tools.results'.
"""
from __future__ import annotations

import argparse
import functools
import math
import os
import re
import shutil
import subprocess
import sys
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from cdp_core.training import read_csv
from cdp_tools.results import (LEVELS, comparison_lines, first_reach, fmt_mean_sd,
                               fmt_ratio, fmt_seed_steps, fmt_steps)
from cdp_core.stack import StackConfig
from cdp_tools import runcmd

# The repository the suite runs in: scripts/env.sh exports CDP_ROOT; bench/suite.py passes it.
ROOT = os.environ.get("CDP_ROOT") or os.getcwd()

REPLAY_LABELS = {"her": "+HER", "cdp": "+HER+CDP", "per": "+HER+PER", "ddpg": ""}
LEARNER_LABELS = {"": "DDPG", "td3": "TD3", "sac": "SAC"}


def split_method(method: str) -> tuple[str, str]:
    """'td3-cdp' -> ('td3', 'cdp'): the learner (config/learners/<learner>.yaml; '' the
    task config's own, DDPG) and the replay method (config/methods/<method>.yaml; 'her' the
    task config's own, uniform)."""
    learner, _, replay = method.rpartition("-")
    return learner, replay


def pair_labels(a: str, b: str) -> tuple[str, str]:
    """Names of two compared methods: HER and CDP for the paper's pair on DDPG (as the
    reports always named them), the full labels otherwise."""
    if not split_method(a)[0] and not split_method(b)[0]:
        short = {"her": "HER", "cdp": "CDP", "per": "PER", "ddpg": "DDPG"}
        return short[a], short[b]
    return method_label(a), method_label(b)


def method_label(method: str) -> str:
    """'td3-cdp' -> 'TD3+HER+CDP', 'her' -> 'DDPG+HER'."""
    learner, replay = split_method(method)
    name = LEARNER_LABELS.get(learner, learner.upper())
    return name + REPLAY_LABELS[replay] if replay != "ddpg" or learner else "DDPG"


# Sizes of a smoke run: 3 cycles of 4 episodes and 4 small updates an epoch, 4 test episodes.
SMOKE_SETS = ("--set", "env_node.n_envs=4", "--set", "learner_node.n_cycles=3",
              "--set", "learner_node.n_batches=4", "--set", "learner_node.batch_size=256",
              "--set", "learner_node.test_episodes=4", "--set", "learner_node.torch_threads=1")


@dataclass(frozen=True)
class Suite:
    name: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    max_env_steps: int
    config_dir: str = "config"
    epochs: int = 0
    """Epochs a run gets; 0: the config's, capped by max_env_steps."""
    run_args: tuple[str, ...] = ()
    """Extra scripts/run.sh arguments for every run (e.g. a smoke suite's small sizes)."""
    note: str = ""
    """A paragraph the results page shows first (what the suite is, what replaces it)."""
    borrowed: tuple[tuple[str, str], ...] = ()
    """(method, suite): that method's runs are another suite's archived ones
    (docs/results/<suite>/runs), compared here at the same seeds and never run again."""
    comparisons: tuple[tuple[str, str], ...] = (("her", "cdp"),)
    """(method A, method B) pairs the report tests against each other (A's steps over B's)."""

    def config(self, task: str, method: str) -> tuple[str, ...]:
        """The run's layered config files: the task's base (DDPG+HER), the learner's
        (config/learners) and the replay method's (config/methods)."""
        learner, replay = split_method(method)
        files = [os.path.join(ROOT, self.config_dir, f"{task}.yaml")]
        if learner:
            files.append(os.path.join(ROOT, "config", "learners", f"{learner}.yaml"))
        if replay != "her":
            files.append(os.path.join(ROOT, "config", "methods", f"{replay}.yaml"))
        return tuple(files)

    def lender(self, method: str) -> str | None:
        """The suite whose archived runs serve as this method's, if any."""
        return dict(self.borrowed).get(method)


SUITES = {
    # Sized for this 2-core machine: about 40 minutes a run, 9 runs.
    "push": Suite("push", ("FetchPush-v4",), ("her", "cdp", "per"), (0, 1, 2), 600_000,
                  note="Appendix: the first comparison, from 2026-12-12 and 2026-12-13, with 10 "
                       "test episodes an epoch (each point +-0.1 to 0.16) and 3 seeds, before "
                       "runs recorded their commit. The 5-seed comparison with 100 test "
                       "episodes an epoch, [push-5seeds](../push-5seeds/results.md), replaces "
                       "it; see [the results page](../README.md)."),
    # The FetchPush comparison on this machine: HER against CDP over 5 seeds, with 100
    # test episodes an epoch (about 70 minutes a run), and PickAndPlace at its own budget.
    "push-5seeds": Suite("push-5seeds", ("FetchPush-v4",), ("her", "cdp"), (0, 1, 2, 3, 4),
                         600_000),
    # The budget: twice the steps HER's seed 0 took to first reach 50% test success (0.6M at
    # epoch 14, 2026-12-14), so that HER reaches it with margin and CDP has room to be ahead.
    "pickandplace": Suite("pickandplace", ("FetchPickAndPlace-v4",), ("her", "cdp"), (0, 1, 2, 3, 4),
                          1_200_000),
    # A maze, beyond the paper's tasks: the config's 30 epochs, 0.9M steps. The budget run (HER
    # seed 0, 2026-12-18) never reached 50% in them (0.05-0.2 for 13 epochs, then 0.25-0.4), so
    # the budget is not twice HER's steps to 50% as for PickAndPlace: the comparison asks
    # whether CDP gets further than HER in the same steps. The budget run is HER seed 0.
    "pointmaze": Suite("pointmaze", ("PointMaze_UMaze-v3",), ("her", "cdp"), (0, 1, 2),
                       900_000),
    # The learners on FetchPush at equal env steps: today's DDPG+HER (push-5seeds' archived
    # runs, seeds 0-2), TD3 on LayerNorm networks at 0.25 updates of 512 per env step
    # (config/learners/td3.yaml), and TD3 with CDP. 0.4M steps, 10 epochs: the target is 90%
    # within 0.25M. About 65 minutes a run on this machine.
    "push-learners": Suite("push-learners", ("FetchPush-v4",), ("her", "td3-her", "td3-cdp"),
                           (0, 1, 2), 400_000, borrowed=(("her", "push-5seeds"),),
                           comparisons=(("her", "td3-her"), ("td3-her", "td3-cdp"))),
    # The update-to-data trade-off of that recipe, seed 0, beside push-learners' 0.25.
    "push-ratio-0.125": Suite("push-ratio-0.125", ("FetchPush-v4",), ("td3-her",), (0,), 400_000,
                              run_args=("--set", "learner_node.updates_per_step=0.125")),
    "push-ratio-0.5": Suite("push-ratio-0.5", ("FetchPush-v4",), ("td3-her",), (0,), 400_000,
                            run_args=("--set", "learner_node.updates_per_step=0.5")),
    # Today's DDPG+HER at twice its updates (80 of 2048 per 800 env steps, 0.1 per env step,
    # 205 sample-gradients): whether compute buys env steps with the learner that learns
    # here, beside push-5seeds' seed 0 at 40 (0.44M steps to 50%). Planned at 0.4M, at 0.27
    # there (2026-12-22), so resumed to push-5seeds' 0.6M to see its steps to 50%.
    "push-ddpg-ratio-0.1": Suite("push-ddpg-ratio-0.1", ("FetchPush-v4",), ("her",), (0,),
                                 600_000, run_args=("--set", "learner_node.n_batches=80")),
    # And at half its updates (20 of 2048 per 800 env steps, 0.025 per env step, 51
    # sample-gradients): the third point of that curve.
    "push-ddpg-ratio-0.025": Suite("push-ddpg-ratio-0.025", ("FetchPush-v4",), ("her",), (0,),
                                   600_000, run_args=("--set", "learner_node.n_batches=20")),
    # The paper's scale (19 workers, 200 epochs, six tasks): for bigger machines / several hosts.
    "paper": Suite("paper", ("FetchPush-v4", "FetchPickAndPlace-v4", "FetchSlide-v4",
                             "HandManipulateEgg-v1", "HandManipulateBlock-v1",
                             "HandManipulatePen-v1"),
                   ("her", "cdp", "per"), (0, 1, 2, 3, 4), 10**12, "config/paper"),
    # A few minutes: checks the runner and the report end to end.
    "smoke": Suite("smoke", ("FetchReach-v4",), ("her", "cdp"), (0, 1), 4_000),
    # Every paper task x method through the stack for 2 tiny epochs (one env node, small
    # batches, CDP's refits on 153-dim Fetch and 707-dim Hand trajectories included): fails
    # if any run does not finish. About 6 minutes on this machine (2026-12-13).
    "paper-smoke": Suite("paper-smoke", ("FetchPush-v4", "FetchPickAndPlace-v4", "FetchSlide-v4",
                                         "HandManipulateEgg-v1", "HandManipulateBlock-v1",
                                         "HandManipulatePen-v1"),
                         ("her", "cdp", "per"), (0,), 10**12, "config/paper", epochs=2,
                         run_args=("--workers", "1", *SMOKE_SETS)),
    # The tasks beyond the paper's six (HandReach, a point maze, an ant maze), each with HER
    # and CDP, 2 tiny epochs at paper-smoke's sizes: fails if any run does not finish.
    "tasks-smoke": Suite("tasks-smoke", ("HandReach-v3", "PointMaze_UMaze-v3",
                                         "AntMaze_UMaze-v5"),
                         ("her", "cdp"), (0,), 10**12, epochs=2,
                         run_args=("--workers", "1", *SMOKE_SETS)),
}


RUNS_ROOT = os.path.join(ROOT, "runs")


ARCHIVE: str | None = None
"""A report's archive folder (docs/results/NAME/runs) to read the runs from instead."""


def run_dir(suite: Suite, task: str, method: str, seed: int) -> str:
    lender = suite.lender(method)
    if lender is not None:
        return os.path.join(ROOT, "docs", "results", lender, "runs", task,
                            split_method(method)[1], f"seed{seed}")
    if ARCHIVE is not None:
        return os.path.join(ARCHIVE, task, method, f"seed{seed}")
    return os.path.join(RUNS_ROOT, f"suite-{suite.name}", task, method, f"seed{seed}")


def planned_runs(suite: Suite, only: list[str] = ()):
    """(task, method, seed) in run order. Seed-major: a suite run in parts has every method
    at seed 0 before any seed 1, so partial results already compare the methods."""
    for seed in suite.seeds:
        for task in suite.tasks:
            for method in suite.methods:
                if not only or method in only or task in only:
                    yield task, method, seed


def steps_per_epoch(config_paths: tuple[str, ...]) -> tuple[int, int]:
    """(environment steps per epoch, epochs in the config) from a stack config."""
    stack = StackConfig.load(list(config_paths))
    return stack.env_steps_per_epoch(), stack.trainer.n_epochs


@functools.lru_cache(maxsize=None)
def planned_epochs(suite: Suite, config_paths: tuple[str, ...]) -> int:
    """Epochs a run of this config gets: the config's own, capped by the suite's env steps.
    Cached: a report asks for every run, and each answer reads YAML and the task registry."""
    if suite.epochs:
        return suite.epochs
    per_epoch, configured = steps_per_epoch(config_paths)
    return max(1, min(configured, suite.max_env_steps // per_epoch))


def run_progress(suite: Suite, task: str, method: str, seed: int) -> tuple[list[dict], int]:
    """(the run's CSV rows so far, the epochs it is planned to have); finished when equal."""
    path = os.path.join(run_dir(suite, task, method, seed), "progress.csv")
    rows = read_csv(path) if os.path.exists(path) else []
    return rows, planned_epochs(suite, suite.config(task, method))


def run_command(suite: Suite, task: str, method: str, seed: int, epochs: int,
                resume: bool) -> list[str]:
    return runcmd.run_command(ROOT, suite.config(task, method),
                              run_dir(suite, task, method, seed),
                              {"all.seed": seed, "learner_node.n_epochs": epochs},
                              [*suite.run_args, *(["--resume"] if resume else [])])


def run_suite(suite: Suite, only: list[str], max_runs: int | None) -> int:
    done_now = 0
    for task, method, seed in planned_runs(suite, only):
        rows, epochs = run_progress(suite, task, method, seed)
        folder = run_dir(suite, task, method, seed)
        if suite.lender(method) is not None:
            print(f"[suite] {task} {method} seed {seed}: archived in suite "
                  f"{suite.lender(method)} ({len(rows)} epochs)")
            continue
        if len(rows) >= epochs:
            print(f"[suite] {task} {method} seed {seed}: done ({epochs} epochs)")
            continue
        if max_runs is not None and done_now >= max_runs:
            print("[suite] --max-runs reached; run again to continue")
            return 0
        resume = os.path.exists(os.path.join(folder, "checkpoints", "latest.pt"))
        print(f"[suite] {task} {method} seed {seed}: {'resuming' if resume else 'starting'}"
              f" ({epochs} epochs) in {folder}", flush=True)
        code = subprocess.call(run_command(suite, task, method, seed, epochs, resume))
        if code != 0:
            print(f"[suite] run failed (exit {code}); rerun the suite to retry it",
                  file=sys.stderr)
            return code
        done_now += 1
    print("[suite] all runs done")
    return 0


# ---- report -----------------------------------------------------------------------------

def collect(suite: Suite) -> "OrderedDict[tuple[str, str], OrderedDict[int, list[dict]]]":
    """{(task, method): {seed: CSV rows}} for every run with at least one epoch."""
    runs: OrderedDict = OrderedDict()
    for task in suite.tasks:
        for method in suite.methods:
            for seed in suite.seeds:
                path = os.path.join(run_dir(suite, task, method, seed), "progress.csv")
                rows = read_csv(path) if os.path.exists(path) else []
                if rows:
                    runs.setdefault((task, method), OrderedDict())[seed] = rows
    return runs


def run_status(suite: Suite) -> list[str]:
    """What of the suite has run: finished, stopped part-way (epochs so far) or not started."""
    finished, partial, missing = [], [], []
    for task, method, seed in planned_runs(suite):
        name = f"{task} {method_label(method)} seed {seed}"
        rows, epochs = run_progress(suite, task, method, seed)
        if len(rows) >= epochs:
            finished.append(name)
        elif rows:
            partial.append(f"{name} ({len(rows)} of {epochs} epochs)")
        else:
            missing.append(name)
    total = len(finished) + len(partial) + len(missing)
    lines = [f"Runs finished: {len(finished)} of {total} planned."]
    if partial:
        lines.append("Stopped part-way (in the per-run table with the epochs they have; the "
                     "curves and Table 1 summarise finished runs only, once a method has one): "
                     + "; ".join(partial) + ".")
    if missing:
        lines.append("Not run yet: " + "; ".join(missing) + ".")
    return lines


def compute_cells(kept: list[list[dict]]) -> str:
    """What the runs' learners spent per env step, averaged over runs: updates, sample-
    gradients and CPU-ms (n/a for runs from before those columns), and wall-ms in updates."""
    def mean_of(column: str, scale: float = 1.0) -> str:
        values = [np.mean([r[column] for r in run]) for run in kept
                  if all(math.isfinite(r.get(column, math.nan)) for r in run)]
        return f"{scale * np.mean(values):.3g}" if len(values) == len(kept) else "n/a"

    updates = np.mean([run[-1]["updates"] / run[-1]["env_steps"] for run in kept])
    train = np.mean([1000 * sum(r["train_s"] for r in run) / run[-1]["env_steps"]
                     for run in kept])
    return (f"{updates:.3g} | {mean_of('sample_gradients_per_step')} | "
            f"{mean_of('learner_cpu_s_per_step', 1000)} | {train:.3g}")


def code_versions(folder: str) -> list[str]:
    """The commits a run's starts and resumes used (scripts/run.sh writes code_version)."""
    path = os.path.join(folder, "code_version")
    if not os.path.exists(path):
        return ["not recorded"]
    with open(path) as f:
        commits = [line.split(maxsplit=2)[2].strip() for line in f if len(line.split()) >= 3]
    return list(dict.fromkeys(commits)) or ["not recorded"]


def code_lines(suite: Suite) -> list[str]:
    """Which code the suite's runs used; more than one version is called out."""
    used = OrderedDict()
    for task, method, seed in planned_runs(suite):
        folder = run_dir(suite, task, method, seed)
        if os.path.exists(os.path.join(folder, "progress.csv")):
            for commit in code_versions(folder):
                used.setdefault(commit, []).append(f"{task} {method} seed {seed}")
    if list(used) == ["not recorded"]:
        return ["Code: not recorded (these runs predate scripts/run.sh's code_version file)."]
    if len(used) == 1:
        return [f"Code: every run, from its start to its last resume, at commit `{next(iter(used))}`."]
    return ["Code: the runs used more than one code version, so their comparison mixes them: "
            + "; ".join(f"`{c}` ({', '.join(names)})" for c, names in used.items()) + "."]


def test_share(run: list[dict]) -> str:
    """Mean seconds an epoch spent testing and their share of the epoch (runs from before the
    learner timed its tests have no test_s)."""
    tested = [r for r in run if math.isfinite(r.get("test_s", math.nan))]
    if not tested:
        return "n/a"
    seconds = np.mean([r["test_s"] for r in tested])
    return f"{seconds:.1f} s ({seconds / np.mean([r['epoch_time_s'] for r in tested]):.1%})"


def evaluate_final(folder: str, episodes: int, video: str | None = None) -> float:
    """Success rate of a run's last checkpoint over `episodes` test episodes, fresh ones
    beside the learner's per-epoch tests (its config's test_episodes), through the evaluate
    executable. Cached in the run folder until the checkpoint changes; nan when there is no
    checkpoint."""
    checkpoint = os.path.join(folder, "checkpoints", "latest.pt")
    cache = os.path.join(folder, f"final_eval_{episodes}.txt")
    if episodes < 1:
        return math.nan
    if not os.path.exists(checkpoint):  # a run restored from an archive keeps its figure
        if os.path.exists(cache):
            with open(cache) as f:
                return float(f.read())
        return math.nan
    fresh = os.path.exists(cache) and os.path.getmtime(cache) >= os.path.getmtime(checkpoint)
    if fresh and (video is None or os.path.exists(video)):
        with open(cache) as f:
            return float(f.read())
    cmd = ["ros2", "run", "cdp_learner_node", "evaluate", checkpoint, "--episodes", str(episodes)]
    if video:
        cmd += ["--video", video, "--video-episodes", "2", "--size", "320", "320"]
    out = subprocess.run(cmd, capture_output=True, text=True)
    found = re.search(r"success rate ([0-9.]+) over (\d+) episodes", out.stdout)
    if out.returncode != 0 or not found:
        print(f"[suite] evaluate failed for {checkpoint}: {out.stderr[-500:]}", file=sys.stderr)
        return math.nan
    with open(cache, "w") as f:
        f.write(found.group(1))
    return float(found.group(1))


ARCHIVED = ("progress.csv", "config.yaml", "code_version")


def clip_for(out: str, task: str, method: str, seeds: list[int],
             folders: list[str]) -> tuple[int, str, bool] | None:
    """(seed, video path, whether to render it) for a method's video of its final policy:
    the first seed with a video still as new as its checkpoint, else the first seed with a
    checkpoint. Runs restored from an archive have no checkpoint, so their video is kept."""
    for seed, folder in zip(seeds, folders):
        checkpoint = os.path.join(folder, "checkpoints", "latest.pt")
        clip = os.path.join(out, f"{task}_{method}_seed{seed}.mp4")
        if os.path.exists(clip) and (not os.path.exists(checkpoint)
                                     or os.path.getmtime(clip) >= os.path.getmtime(checkpoint)):
            return seed, clip, False
        if os.path.exists(checkpoint):
            return seed, clip, True
    return None


def archive_runs(suite: Suite, out: str) -> None:
    """Copy each finished run's small raw files (CSV, config, final evaluation) next to the
    report, so the figures can be re-plotted and a fresh checkout can continue the suite:
    copying out/runs/* back into runs/suite-NAME/ makes `run` skip the archived runs. Runs
    still going are left out: without their checkpoints they could not be continued."""
    for task, method, seed in planned_runs(suite):
        rows, epochs = run_progress(suite, task, method, seed)
        if len(rows) < epochs:
            continue
        folder = run_dir(suite, task, method, seed)
        names = [n for n in os.listdir(folder) if n in ARCHIVED or n.startswith("final_eval_")]
        target = os.path.join(out, "runs", task, method, f"seed{seed}")
        os.makedirs(target, exist_ok=True)
        for name in names:
            shutil.copy2(os.path.join(folder, name), os.path.join(target, name))


def report(suite: Suite, out: str, eval_episodes: int = 100, videos: bool = True) -> int:
    from cdp_tools.plot import plot_groups
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = collect(suite)
    if not runs:
        print(f"[suite] no results under {RUNS_ROOT}/suite-{suite.name} yet", file=sys.stderr)
        return 1
    os.makedirs(out, exist_ok=True)
    page = os.path.relpath(out, ROOT)
    lines = [f"# Suite `{suite.name}`: results on this machine", "",
             *([f"> {suite.note}", ""] if suite.note else []),
             "Regenerate this page from its archived runs (a fresh clone is enough; videos and "
             "final evaluations are kept from the archive):", "",
             f"    scripts/bench.sh suite report --suite {suite.name} --from-archive"
             + ("" if page == os.path.join("docs", "results", suite.name) else f" --out {page}"),
             "",
             f"The runs came from `scripts/bench.sh suite run --suite {suite.name}`.", "",
             *run_status(suite), "", *code_lines(suite), ""]
    table1 = ["| task | method | seeds | epochs | best test success | final test success "
              f"| final policy, {eval_episodes} episodes | training wall time (h) |",
              "|---|---|---|---|---|---|---|---|"]
    clips = []
    eff = ["| task | method | seeds | steps to 50% | steps to 90% | steps to 99% | updates per "
           "env step | sample-gradients per env step | learner CPU-ms per env step | training "
           "wall-ms per env step |", "|---|---|---|---|---|---|---|---|---|---|"]
    eff_seeds = ["| task | method | seeds | steps to 50% | steps to 90% | steps to 99% |",
                 "|---|---|---|---|---|---|"]
    per_run = ["| task | method | seed | epochs | steps to 50% | steps to 90% | steps to 99% "
               f"| best | final | final policy, {eval_episodes} episodes | s/epoch (mean) | of it testing "
               "| wall time (h) | commit |",
               "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    ratios = []
    stats_lines: list[str] = []
    for task in suite.tasks:
        methods = [m for m in suite.methods if (task, m) in runs]
        if not methods:
            continue
        finished = {m: [seed for seed, rows in runs[(task, m)].items()
                        if len(rows) >= planned_epochs(suite, suite.config(task, m))]
                    for m in methods}
        # One comparison, one set of seeds: the curves, Table 1, the sample-efficiency tables
        # and the statistics all use the seeds every method of the task has finished. Before
        # any is common, each method shows its finished runs (or, before any finished, all
        # so far: a mean curve is cut to its shortest run, so a stopped run would cut it).
        common = sorted(set.intersection(*(set(finished[m]) for m in methods)))
        compared = {m: common or finished[m] or list(runs[(task, m)]) for m in methods}
        outside = [f"{method_label(m)} seed {k}" for m in methods for k in finished[m]
                   if k not in compared[m]]
        groups = OrderedDict((method_label(m), [runs[(task, m)][k] for k in compared[m]])
                             for m in methods)
        for path in plot_groups(groups, os.path.join(out, f"{task}_curves"), title=task):
            lines.append(f"![{task}]({os.path.basename(path)})")
        lines.append("")
        lines.append(f"Seeds compared: {', '.join(map(str, common))} (finished by every method)."
                     if common else "Seeds compared: no seed is finished by every method yet; "
                     "each method shows its own runs.")
        if outside:
            lines.append("Finished, but outside the comparison until every method has that "
                         "seed (in the per-run table only): " + ", ".join(outside) + ".")
        lines.append("")
        reach = {}
        for method in methods:
            seeds, rs = list(runs[(task, method)]), list(runs[(task, method)].values())
            folders = [run_dir(suite, task, method, seed) for seed in seeds]
            video_seed, video, render = ((videos and clip_for(out, task, method, seeds, folders))
                                         or (None, None, False))
            evaluated = {seed: evaluate_final(f, eval_episodes,
                                              video if render and seed == video_seed else None)
                         for seed, f in zip(seeds, folders)}
            for seed, run, folder in zip(seeds, rs, folders):
                score = evaluated[seed]
                per_run.append(
                    f"| {task} | {method_label(method)} | {seed} | {len(run)} | "
                    + " | ".join(fmt_steps(first_reach([run], level)) for level in LEVELS)
                    + f" | {np.nanmax([r['test_success_rate'] for r in run]):.2f} | "
                    f"{run[-1]['test_success_rate']:.2f} | "
                    + (f"{score:.2f}" if math.isfinite(score) else "n/a")
                    + f" | {np.mean([r['epoch_time_s'] for r in run]):.1f} | "
                    + test_share(run) + " | "
                    f"{run[-1]['wall_time_s'] / 3600:.2f} | "
                    + ", ".join(code_versions(folder)) + " |")
            if video and os.path.exists(video):
                clips.append(f"[{task} {method_label(method)}, seed {video_seed}]"
                             f"({os.path.basename(video)})")
            kept = [runs[(task, method)][k] for k in compared[method]]
            table1.append(
                f"| {task} | {method_label(method)} | {', '.join(map(str, compared[method]))} | "
                f"{min(len(r) for r in kept)} | "
                f"{fmt_mean_sd([np.nanmax([r['test_success_rate'] for r in run]) for run in kept])} | "
                f"{fmt_mean_sd([run[-1]['test_success_rate'] for run in kept])} | "
                f"{fmt_mean_sd([evaluated[k] for k in compared[method]])} | "
                f"{fmt_mean_sd([run[-1]['wall_time_s'] for run in kept], 2, 3600)} |")
            reach[method] = [first_reach(kept, level) for level in LEVELS]
            row_start = f"| {task} | {method_label(method)} | {', '.join(map(str, compared[method]))} | "
            eff.append(row_start + " | ".join(fmt_steps(x) for x in reach[method]) + " | "
                       + compute_cells(kept) + " |")
            eff_seeds.append(row_start + " | ".join(
                fmt_seed_steps([first_reach([r], level) for r in kept]) for level in LEVELS) + " |")
        for a, b in suite.comparisons:
            if a in reach and b in reach:
                labels = pair_labels(a, b)
                ratios.append((task, labels, list(zip(reach[a], reach[b]))))
                stats_lines += comparison_lines(task, [runs[(task, a)][k] for k in compared[a]],
                                                [runs[(task, b)][k] for k in compared[b]], labels)
        cdp = next((m for m in methods if split_method(m)[1] == "cdp"), None)
        if cdp is not None:
            fig, ax = plt.subplots(figsize=(6.4, 3.6))
            for k in compared[cdp]:
                run = runs[(task, cdp)][k]
                ax.plot([r["epoch"] for r in run], [r.get("density_td_correlation", math.nan)
                                                    for r in run], marker=".", label=f"seed {k}")
            ax.axhline(0, color="grey", lw=0.5)
            ax.set_xlabel("epoch")
            ax.set_ylabel("Pearson r (complementary density, |TD|)")
            ax.set_title(f"{task}: density vs TD error of trained trajectories")
            ax.legend()
            fig.tight_layout()
            path = os.path.join(out, f"{task}_correlation.png")
            fig.savefig(path, dpi=120)
            plt.close(fig)
            corr = [r.get("density_td_correlation", math.nan)
                    for k in compared[cdp] for r in runs[(task, cdp)][k]]
            lines.append(f"![{task} correlation]({os.path.basename(path)})")
            finite = [c for c in corr if math.isfinite(c)]
            mean = f"{np.mean(finite):.3f}" if finite else "n/a (no finite values)"
            lines.append(f"\nMean correlation over the compared CDP seeds' epochs: {mean} "
                         "(the paper's Figure 4 reports about 0.7).\n")
    lines += ["", "## Table 1 layout", "",
              "Best and final test success are the learner's per-epoch tests (the config's "
              "test_episodes, e.g. 100 for FetchPush); the "
              f"final policy column evaluates each run's last checkpoint on {eval_episodes} "
              "episodes (`ros2 run cdp_learner_node evaluate`). Mean ± sample standard deviation "
              "(n - 1 in the denominator) over the seeds listed.", "", *table1, ""]
    if clips:
        lines += ["Videos of final policies (2 test episodes each): " + ", ".join(clips) + ".", ""]
    lines += ["## Sample efficiency", "",
              "Environment steps at which the mean test success over seeds first reaches a "
              "level; each method over the same seeds, those every method of the task has "
              "finished.",
              "", *eff, "",
              "Each seed's own steps to the level: mean ± sample standard deviation over the "
              "seeds that reached it within the budget, and how many did.", "", *eff_seeds, ""]
    for task, labels, r in ratios:
        lines += [f"{labels[0]}'s environment steps over {labels[1]}'s (above 1: "
                  f"{labels[1]} is more sample-efficient):", "",
                  f"- {task}: " + ", ".join(f"{level:.0%} {fmt_ratio(*x, labels)}"
                                            for level, x in zip(LEVELS, r)), ""]
    if stats_lines:
        pairs = "; ".join("{} against {}".format(*pair_labels(a, b)) for a, b in suite.comparisons)
        lines += ["", f"## {pairs}: how sure", "",
                  "Per-seed areas under the success curve compared with an exact permutation "
                  "test and Welch's t; steps-to-level ratios with a percentile bootstrap over "
                  "seeds, computed exactly (every resample of the seeds enumerated with its "
                  "probability; cdp_tools.results), so that no figure depends on an RNG seed.",
                  "", *stats_lines]
    lines += ["", "## Each run", "",
              "Seeds differ in their environment and network seeds only; wall times depend on "
              "what else the machine was doing (see the results page's notes).", "",
              *per_run]
    if ARCHIVE is None:
        archive_runs(suite, out)
    lines += ["", f"Raw per-run files (CSV, config, final evaluation): [runs/](runs). To continue "
              f"this suite in a fresh checkout, copy them back: `mkdir -p runs/suite-{suite.name} "
              f"&& cp -r {os.path.relpath(out, ROOT)}/runs/* runs/suite-{suite.name}/`."]
    with open(os.path.join(out, "results.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print(os.path.join(out, "results.md"))
    return 0


def main(argv=None, root: str | None = None) -> int:
    global ROOT, RUNS_ROOT, ARCHIVE
    if root is not None:
        ROOT = os.path.abspath(root)
        RUNS_ROOT = os.path.join(ROOT, "runs")
    ap = argparse.ArgumentParser(description="experiment suite runner and report")
    ap.add_argument("action", choices=("all", "run", "report", "list"),
                    help="all: run what is left of the suite, then report")
    ap.add_argument("--suite", default="push", choices=sorted(SUITES))
    ap.add_argument("--only", action="append", default=[], help="a method or task to run")
    ap.add_argument("--max-runs", type=int, default=None, help="start at most N runs now")
    ap.add_argument("--out", default=None, help="report folder (default docs/results/NAME)")
    ap.add_argument("--eval-episodes", type=int, default=100,
                    help="report: evaluate each run's last checkpoint on N episodes (0: skip)")
    ap.add_argument("--no-videos", action="store_true", help="report: render no videos")
    ap.add_argument("--runs-root", default=None,
                    help="folder holding suite-NAME/ run folders (default runs/)")
    ap.add_argument("--from-archive", action="store_true",
                    help="report: read the runs archived next to the report (OUT/runs)")
    args = ap.parse_args(argv)
    RUNS_ROOT = os.path.abspath(args.runs_root or RUNS_ROOT)
    suite = SUITES[args.suite]
    out = os.path.abspath(args.out or os.path.join(ROOT, "docs", "results", suite.name))
    if args.from_archive:
        if args.action != "report":
            ap.error("--from-archive only reports")
        ARCHIVE = os.path.join(out, "runs")
    if args.action == "list":
        for task, method, seed in planned_runs(suite, args.only):
            _, epochs = run_progress(suite, task, method, seed)
            print(f"{task} {method} seed {seed}: {epochs} epochs -> "
                  f"{run_dir(suite, task, method, seed)}")
        return 0
    if args.action in ("run", "all"):
        code = run_suite(suite, args.only, args.max_runs)
        if args.action == "run" or code != 0:
            return code
    return report(suite, out, args.eval_episodes, not args.no_videos)


if __name__ == "__main__":
    sys.exit(main())
