"""Experiment suite: method x task x seed through the real stack, and the paper's tables/plots.

    scripts/bench.sh suite all    [--suite NAME]   # run what is left, then report
    scripts/bench.sh suite run    [--suite NAME] [--only METHOD|TASK ...] [--max-runs N]
    scripts/bench.sh suite report [--suite NAME] [--out docs/results]

`run` goes through the runs of a suite in order, each with scripts/run.sh in its own folder
runs/suite-NAME/<task>/<method>/seed<k>/ (config, per-epoch CSV, checkpoints, logs).
Resumable: a finished run is skipped, a run stopped mid-way continues from its last
checkpoint (--resume), so a long suite can be run in parts (--max-runs, --only) or stopped
with Ctrl-C at any time. Each run is capped at the suite's environment steps.

`report` aggregates whatever has finished into PNG learning curves (test success against
environment steps and against epochs, mean and min-max over seeds), the paper's Table 1
layout (best and final test success, training wall time), the sample-efficiency table
(environment steps to first reach 50/90/99% mean test success, and HER's steps over CDP's),
and the density/TD-error correlation over training, plus a results page (results.md).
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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from cdp_core.training import read_csv  # noqa: E402
from cdp_tools.run_params import load_config  # noqa: E402  (the run script's config reader)

METHOD_LABELS = {"her": "DDPG+HER", "cdp": "DDPG+HER+CDP", "per": "DDPG+HER+PER",
                 "ddpg": "DDPG"}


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

    def config(self, task: str, method: str) -> tuple[str, ...]:
        """The run's layered config files: the task's base (DDPG+HER) and the method's."""
        base = (os.path.join(ROOT, self.config_dir, f"{task}.yaml"),)
        return base if method == "her" else base + (
            os.path.join(ROOT, "config", "methods", f"{method}.yaml"),)


SUITES = {
    # Sized for this 2-core machine: about 40 minutes a run, 9 runs.
    "push": Suite("push", ("FetchPush-v4",), ("her", "cdp", "per"), (0, 1, 2), 600_000),
    # The results issue's comparison on this machine: HER against CDP over 5 seeds, with 100
    # test episodes an epoch (about 70 minutes a run), and PickAndPlace at its own budget.
    "push-5seeds": Suite("push-5seeds", ("FetchPush-v4",), ("her", "cdp"), (0, 1, 2, 3, 4),
                         600_000),
    # The budget: twice the steps HER's seed 0 took to first reach 50% test success (0.6M at
    # epoch 14, 2026-12-14), so that HER reaches it with margin and CDP has room to be ahead.
    "pickandplace": Suite("pickandplace", ("FetchPickAndPlace-v4",), ("her", "cdp"), (0, 1, 2),
                          1_200_000),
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
}


RUNS_ROOT = os.path.join(ROOT, "runs")


def run_dir(suite: Suite, task: str, method: str, seed: int) -> str:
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
    cfg = load_config(list(config_paths))
    return cfg.env_steps_per_epoch(), int(cfg.learner("n_epochs"))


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
    cmd = [os.path.join(ROOT, "scripts", "run.sh"), *suite.config(task, method),
           "--run-dir", run_dir(suite, task, method, seed), *suite.run_args,
           "--set", f"all.seed={seed}", "--set", f"learner_node.n_epochs={epochs}"]
    return cmd + (["--resume"] if resume else [])


def run_suite(suite: Suite, only: list[str], max_runs: int | None) -> int:
    done_now = 0
    for task, method, seed in planned_runs(suite, only):
        rows, epochs = run_progress(suite, task, method, seed)
        folder = run_dir(suite, task, method, seed)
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
        name = f"{task} {METHOD_LABELS[method]} seed {seed}"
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


def first_reach(runs: list[list[dict]], level: float) -> float:
    """Environment steps at which the mean test success over seeds first reaches level."""
    n = min(len(r) for r in runs)
    success = np.nanmean([[row["test_success_rate"] for row in r[:n]] for r in runs], axis=0)
    steps = np.mean([[row["env_steps"] for row in r[:n]] for r in runs], axis=0)
    hit = np.flatnonzero(success >= level)
    return float(steps[hit[0]]) if hit.size else math.nan


def fmt_pm(values) -> str:
    values = np.asarray(values, float)
    if values.size == 1:
        return f"{values[0]:.3f}"
    return f"{np.nanmean(values):.3f} ± {np.nanstd(values):.3f}" if values.size else "n/a"


def fmt_steps(x: float) -> str:
    return "not reached" if math.isnan(x) else f"{x / 1e6:.2f}M"


def fmt_seed_steps(steps: list[float]) -> str:
    """Per-seed steps to a level: "0.42M ± 0.05M (4 of 5)"; seeds that never reached it are
    counted, not averaged in."""
    reached = [x for x in steps if math.isfinite(x)]
    if not reached:
        return f"not reached (0 of {len(steps)})"
    spread = f" ± {np.std(reached) / 1e6:.2f}M" if len(reached) > 1 else ""
    return f"{np.mean(reached) / 1e6:.2f}M{spread} ({len(reached)} of {len(steps)})"


def fmt_ratio(pair: tuple[float, float]) -> str:
    her, cdp = pair
    if math.isnan(cdp):
        return "CDP did not reach it" + (" (nor HER)" if math.isnan(her) else "")
    if math.isnan(her):
        return "HER did not reach it"
    return f"{her / cdp:.2f}"


def success_auc(run: list[dict], epochs: int) -> float:
    """Normalised area under test success against environment steps over the first `epochs`
    epochs (steps are even per epoch, so this is the mean success of those epochs)."""
    return float(np.nanmean([r["test_success_rate"] for r in run[:epochs]]))


def permutation_p(a, b, rng: np.random.Generator | None = None, draws: int = 20000) -> float:
    """Two-sided p-value of the difference in means under random relabelling of the pooled
    values: exact (every split) up to 20000 splits, else `draws` random ones."""
    import itertools

    pooled = np.asarray(list(a) + list(b), float)
    n, observed = len(a), abs(np.mean(a) - np.mean(b))
    total = math.comb(len(pooled), n)
    if total <= draws:
        splits = (list(c) for c in itertools.combinations(range(len(pooled)), n))
    else:
        rng = rng or np.random.default_rng(0)
        splits = (rng.choice(len(pooled), n, replace=False) for _ in range(draws))
        total = draws
    hits = 0
    for idx in splits:
        mask = np.zeros(len(pooled), bool)
        mask[idx] = True
        hits += abs(pooled[mask].mean() - pooled[~mask].mean()) >= observed - 1e-12
    return hits / total


def welch_p(a, b) -> float:
    """Two-sided p-value of Welch's t-test (nan with fewer than 2 values a side)."""
    from scipy import stats

    if len(a) < 2 or len(b) < 2:
        return math.nan
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def bootstrap_ratio(her: list[list[dict]], cdp: list[list[dict]], level: float,
                    n: int = 2000, seed: int = 0) -> tuple[float, float, float, float]:
    """HER's steps over CDP's to first reach `level` on the mean curve, with a 95% percentile
    bootstrap interval over seeds (seeds resampled within each method): (ratio, low, high,
    share of resamples in which a mean curve never reached the level, left out)."""
    rng = np.random.default_rng(seed)
    point = first_reach(her, level) / first_reach(cdp, level)
    ratios, missed = [], 0
    for _ in range(n):
        h = [her[i] for i in rng.integers(0, len(her), len(her))]
        c = [cdp[i] for i in rng.integers(0, len(cdp), len(cdp))]
        r = first_reach(h, level) / first_reach(c, level)
        if math.isfinite(r):
            ratios.append(r)
        else:
            missed += 1
    if not ratios:
        return point, math.nan, math.nan, 1.0
    low, high = np.percentile(ratios, [2.5, 97.5])
    return point, float(low), float(high), missed / n


def comparison_lines(task: str, her: list[list[dict]], cdp: list[list[dict]]) -> list[str]:
    """The HER/CDP statistics of one task, in words and figures."""
    epochs = min(len(r) for r in her + cdp)
    auc_h = [success_auc(r, epochs) for r in her]
    auc_c = [success_auc(r, epochs) for r in cdp]
    p_perm, p_welch = permutation_p(auc_c, auc_h), welch_p(auc_c, auc_h)
    lines = [f"**{task}** ({len(her)} HER and {len(cdp)} CDP seeds, first {epochs} epochs):",
             "",
             f"- Area under test success vs steps (normalised, mean ± sd): HER {fmt_pm(auc_h)}, "
             f"CDP {fmt_pm(auc_c)}; difference CDP - HER {np.mean(auc_c) - np.mean(auc_h):+.3f}, "
             f"permutation p = {p_perm:.3f}, Welch p = "
             + (f"{p_welch:.3f}" if math.isfinite(p_welch) else "n/a") + "."]
    established = []
    for level in (0.5, 0.9, 0.99):
        point, low, high, missed = bootstrap_ratio(her, cdp, level)
        if not math.isfinite(point):
            lines.append(f"- Steps to {level:.0%}: {fmt_ratio((first_reach(her, level), first_reach(cdp, level)))}.")
            continue
        if min(len(her), len(cdp)) < 2:  # resampling one seed gives no interval at all
            lines.append(f"- HER's steps over CDP's to {level:.0%}: {point:.2f} (one seed a "
                         "side: no interval).")
            continue
        lines.append(f"- HER's steps over CDP's to {level:.0%}: {point:.2f}, 95% bootstrap "
                     f"interval over seeds {low:.2f}-{high:.2f}"
                     + (f" ({missed:.0%} of resamples never reached {level:.0%}, left out)"
                        if missed else "") + ".")
        established.append(math.isfinite(low) and low > 1.0)
    ahead = np.mean(auc_c) > np.mean(auc_h)
    significant = p_perm < 0.05
    if significant and ahead and any(established):
        verdict = ("CDP's advantage is established at this scale: the area under its curve is "
                   "larger with p < 0.05 and a steps-ratio interval lies wholly above 1.")
    elif significant and not ahead:
        verdict = ("CDP's advantage is not established at this scale: HER's area under the "
                   f"curve is the larger (permutation p = {p_perm:.3f}).")
    elif significant:
        verdict = ("CDP's advantage is not established at this scale: the area difference is "
                   "significant but no steps-ratio interval lies wholly above 1.")
    else:
        verdict = ("CDP's advantage is not established at this scale: the area difference has "
                   f"permutation p = {p_perm:.3f}"
                   + (" and no steps-ratio interval lies wholly above 1." if not any(established)
                      else ", though a steps-ratio interval lies wholly above 1."))
    return lines + ["", verdict, ""]


def evaluate_final(folder: str, episodes: int, video: str | None = None) -> float:
    """Success rate of a run's last checkpoint over `episodes` test episodes (the learner's
    per-epoch test uses 10, too few to rank methods), through the evaluate executable. Cached
    in the run folder until the checkpoint changes; nan when there is no checkpoint."""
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
    lines = [f"# Suite `{suite.name}`: results on this machine", "",
             f"Produced by `scripts/bench.sh suite all --suite {suite.name}` (`suite run`, "
             "then `suite report`).", "",
             *run_status(suite), "", *code_lines(suite), ""]
    table1 = ["| task | method | seeds | epochs | best test success | final test success "
              f"| final policy, {eval_episodes} episodes | training wall time (h) |",
              "|---|---|---|---|---|---|---|---|"]
    clips = []
    eff = ["| task | method | seeds | steps to 50% | steps to 90% | steps to 99% |",
           "|---|---|---|---|---|---|"]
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
        # A mean curve is cut to its shortest run, so a run stopped after a few epochs would
        # cut a method's curve and summary down to those: summarise finished runs once a
        # method has any.
        summarised = {m: finished[m] or list(runs[(task, m)]) for m in methods}
        groups = OrderedDict((METHOD_LABELS[m], [runs[(task, m)][k] for k in summarised[m]])
                             for m in methods)
        for path in plot_groups(groups, os.path.join(out, f"{task}_curves"), title=task):
            lines.append(f"![{task}]({os.path.basename(path)})")
        # Sample efficiency compares mean curves, so every method gets the same seeds: those
        # finished by all of the task's methods (all seeds so far if none is common yet).
        common = sorted(set.intersection(*(set(finished[m]) for m in methods)))
        reach = {}
        for method in methods:
            seeds, rs = list(runs[(task, method)]), list(runs[(task, method)].values())
            best = [np.nanmax([r["test_success_rate"] for r in run]) for run in rs]
            final = [run[-1]["test_success_rate"] for run in rs]
            hours = [run[-1]["wall_time_s"] / 3600 for run in rs]
            folders = [run_dir(suite, task, method, seed) for seed in seeds]
            video_seed, video, render = ((videos and clip_for(out, task, method, seeds, folders))
                                         or (None, None, False))
            evaluated = [evaluate_final(f, eval_episodes,
                                        video if render and seed == video_seed else None)
                         for seed, f in zip(seeds, folders)]
            for seed, run, score, folder in zip(seeds, rs, evaluated, folders):
                per_run.append(
                    f"| {task} | {METHOD_LABELS[method]} | {seed} | {len(run)} | "
                    f"{fmt_steps(first_reach([run], 0.5))} | {fmt_steps(first_reach([run], 0.9))}"
                    f" | {fmt_steps(first_reach([run], 0.99))} | {np.nanmax([r['test_success_rate'] for r in run]):.2f} | "
                    f"{run[-1]['test_success_rate']:.2f} | "
                    + (f"{score:.2f}" if math.isfinite(score) else "n/a")
                    + f" | {np.mean([r['epoch_time_s'] for r in run]):.1f} | "
                    + test_share(run) + " | "
                    f"{run[-1]['wall_time_s'] / 3600:.2f} | "
                    + ", ".join(code_versions(folder)) + " |")
            if video and os.path.exists(video):
                clips.append(f"[{task} {METHOD_LABELS[method]}, seed {video_seed}]"
                             f"({os.path.basename(video)})")
            kept = [i for i, seed in enumerate(seeds) if seed in summarised[method]]
            table1.append(f"| {task} | {METHOD_LABELS[method]} | {len(kept)} | "
                          f"{min(len(rs[i]) for i in kept)} | {fmt_pm([best[i] for i in kept])} | "
                          f"{fmt_pm([final[i] for i in kept])} | "
                          f"{fmt_pm([evaluated[i] for i in kept if math.isfinite(evaluated[i])])} | "
                          f"{fmt_pm([hours[i] for i in kept])} |")
            compared = [runs[(task, method)][k] for k in common] or rs
            reach[method] = [first_reach(compared, level) for level in (0.5, 0.9, 0.99)]
            row_start = (f"| {task} | {METHOD_LABELS[method]} | "
                         + (", ".join(map(str, common)) if common else "all so far") + " | ")
            eff.append(row_start + " | ".join(fmt_steps(x) for x in reach[method]) + " |")
            eff_seeds.append(row_start + " | ".join(fmt_seed_steps([first_reach([r], level) for r in compared])
                                          for level in (0.5, 0.9, 0.99)) + " |")
        if "her" in reach and "cdp" in reach:
            ratios.append((task, list(zip(reach["her"], reach["cdp"]))))
            her_runs = [runs[(task, "her")][k] for k in common] or list(runs[(task, "her")].values())
            cdp_runs = [runs[(task, "cdp")][k] for k in common] or list(runs[(task, "cdp")].values())
            stats_lines += comparison_lines(task, her_runs, cdp_runs)
        if (task, "cdp") in runs:
            fig, ax = plt.subplots(figsize=(6.4, 3.6))
            for k, run in runs[(task, "cdp")].items():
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
                    for run in runs[(task, "cdp")].values() for r in run]
            lines.append(f"![{task} correlation]({os.path.basename(path)})")
            finite = [c for c in corr if math.isfinite(c)]
            mean = f"{np.mean(finite):.3f}" if finite else "n/a (no finite values)"
            lines.append(f"\nMean correlation over all CDP epochs: {mean} "
                         "(the paper's Figure 4 reports about 0.7).\n")
    lines += ["", "## Table 1 layout", "",
              "Best and final test success are the learner's per-epoch tests (the config's "
              "test_episodes, e.g. 100 for FetchPush); the "
              f"final policy column evaluates each run's last checkpoint on {eval_episodes} "
              "episodes (`ros2 run cdp_learner_node evaluate`). Mean ± standard deviation over "
              "seeds.", "", *table1, ""]
    if clips:
        lines += ["Videos of final policies (2 test episodes each): " + ", ".join(clips) + ".", ""]
    lines += ["## Sample efficiency", "",
              "Environment steps at which the mean test success over seeds first reaches a "
              "level; each method over the same seeds, those every method of the task has "
              "finished.",
              "", *eff, "",
              "Each seed's own steps to the level: mean ± standard deviation over the seeds that "
              "reached it within the budget, and how many did.", "", *eff_seeds, ""]
    if ratios:
        lines += ["HER's environment steps over CDP's (above 1: CDP is more sample-efficient):", ""]
        for task, r in ratios:
            lines.append(f"- {task}: " + ", ".join(
                f"{level} {fmt_ratio(x)}" for level, x in zip(("50%", "90%", "99%"), r)))
    if stats_lines:
        lines += ["", "## HER against CDP: how sure", "",
                  "Per-seed areas under the success curve compared with an exact permutation "
                  "test and Welch's t; steps-to-level ratios with a percentile bootstrap over "
                  "seeds (2000 resamples).", "", *stats_lines]
    lines += ["", "## Each run", "",
              "Seeds differ in their environment and network seeds only; wall times depend on "
              "what else the machine was doing (see the results page's notes).", "",
              *per_run]
    archive_runs(suite, out)
    lines += ["", f"Raw per-run files (CSV, config, final evaluation): [runs/](runs). To continue "
              f"this suite in a fresh checkout, copy them back: `mkdir -p runs/suite-{suite.name} "
              f"&& cp -r {os.path.relpath(out, ROOT)}/runs/* runs/suite-{suite.name}/`."]
    with open(os.path.join(out, "results.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print(os.path.join(out, "results.md"))
    return 0


def main(argv=None) -> int:
    global RUNS_ROOT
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
    ap.add_argument("--runs-root", default=RUNS_ROOT,
                    help="folder holding suite-NAME/ run folders (default runs/)")
    args = ap.parse_args(argv)
    RUNS_ROOT = os.path.abspath(args.runs_root)
    suite = SUITES[args.suite]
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
    return report(suite, args.out or os.path.join(ROOT, "docs", "results", suite.name),
                  args.eval_episodes, not args.no_videos)


if __name__ == "__main__":
    sys.exit(main())
