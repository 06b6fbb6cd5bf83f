"""A suite's results page (`scripts/bench.sh suite report`, cdp_tools.suite): what has run,
the learning curves, the paper's Table 1 layout, the sample-efficiency tables, the
comparisons' statistics and every run's row, in docs/results/NAME/results.md beside its
figures and the archived runs. The statistics are cdp_tools.results', the figures
cdp_tools.plot's; this module gathers the runs, evaluates final policies and writes the page."""
from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from cdp_core.training import read_csv
from cdp_tools import plot
from cdp_tools.results import (LEVELS, comparison_lines, first_reach, fmt_mean_sd,
                               fmt_ratio, fmt_seed_steps, fmt_steps)
from cdp_tools.suite import (Places, Suite, method_label, pair_labels, planned_epochs,
                             planned_runs, run_progress, split_method)


def collect(places: Places,
            suite: Suite) -> "OrderedDict[tuple[str, str], OrderedDict[int, list[dict]]]":
    """{(task, method): {seed: CSV rows}} for every run with at least one epoch."""
    runs: OrderedDict = OrderedDict()
    for task in suite.tasks:
        for method in suite.methods:
            for seed in suite.seeds:
                path = os.path.join(places.run_dir(suite, task, method, seed), "progress.csv")
                rows = read_csv(path) if os.path.exists(path) else []
                if rows:
                    runs.setdefault((task, method), OrderedDict())[seed] = rows
    return runs


def run_status(places: Places, suite: Suite) -> list[str]:
    """What of the suite has run: finished, stopped part-way (epochs so far) or not started."""
    finished, partial, missing = [], [], []
    for task, method, seed in planned_runs(suite):
        name = f"{task} {method_label(method)} seed {seed}"
        rows, epochs = run_progress(places, suite, task, method, seed)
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


def code_lines(places: Places, suite: Suite) -> list[str]:
    """Which code the suite's runs used; more than one version is called out."""
    used = OrderedDict()
    for task, method, seed in planned_runs(suite):
        folder = places.run_dir(suite, task, method, seed)
        if os.path.exists(os.path.join(folder, "progress.csv")):
            for commit in code_versions(folder):
                used.setdefault(commit, []).append(f"{task} {method} seed {seed}")
    if list(used) == ["not recorded"]:
        return ["Code: not recorded (these runs predate scripts/run.sh's code_version file)."]
    if len(used) == 1:
        return ["Code: every run, from its start to its last resume, at commit "
                f"`{next(iter(used))}`."]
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


def archive_runs(places: Places, suite: Suite, out: str) -> None:
    """Copy each finished run's small raw files (CSV, config, final evaluation) next to the
    report, so the figures can be re-plotted and a fresh checkout can continue the suite:
    copying out/runs/* back into runs/suite-NAME/ makes `run` skip the archived runs. Runs
    still going are left out: without their checkpoints they could not be continued."""
    for task, method, seed in planned_runs(suite):
        rows, epochs = run_progress(places, suite, task, method, seed)
        if len(rows) < epochs:
            continue
        folder = places.run_dir(suite, task, method, seed)
        names = [n for n in os.listdir(folder) if n in ARCHIVED or n.startswith("final_eval_")]
        target = os.path.join(out, "runs", task, method, f"seed{seed}")
        os.makedirs(target, exist_ok=True)
        for name in names:
            shutil.copy2(os.path.join(folder, name), os.path.join(target, name))


@dataclass
class Tables:
    """The page's tables, headed for `eval_episodes` final evaluation episodes and filled
    row by row, task by task."""

    eval_episodes: int
    table1: list[str] = field(default_factory=list)
    efficiency: list[str] = field(default_factory=list)
    efficiency_seeds: list[str] = field(default_factory=list)
    per_run: list[str] = field(default_factory=list)
    clips: list[str] = field(default_factory=list)
    ratios: list[tuple] = field(default_factory=list)  # (task, labels, [(a, b) per level])
    statistics: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = self.eval_episodes
        self.table1 += ["| task | method | seeds | epochs | best test success | final test "
                        f"success | final policy, {n} episodes | training wall time (h) |",
                        "|---|---|---|---|---|---|---|---|"]
        self.efficiency += ["| task | method | seeds | steps to 50% | steps to 90% | steps to "
                            "99% | updates per env step | sample-gradients per env step | "
                            "learner CPU-ms per env step | training wall-ms per env step |",
                            "|---|---|---|---|---|---|---|---|---|---|"]
        self.efficiency_seeds += ["| task | method | seeds | steps to 50% | steps to 90% | "
                                  "steps to 99% |", "|---|---|---|---|---|---|"]
        self.per_run += ["| task | method | seed | epochs | steps to 50% | steps to 90% | steps "
                         f"to 99% | best | final | final policy, {n} episodes | s/epoch (mean) "
                         "| of it testing | wall time (h) | commit |",
                         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]


def compared_seeds(places: Places, suite: Suite, task: str, methods: list[str],
                   runs) -> tuple[dict[str, list[int]], list[int], list[str]]:
    """One comparison, one set of seeds: the curves, Table 1, the sample-efficiency tables
    and the statistics all use the seeds every method of the task has finished. Before any
    is common, each method shows its finished runs (or, before any finished, all so far: a
    mean curve is cut to its shortest run, so a stopped run would cut it). Returns
    ({method: seeds compared}, the common seeds, finished runs left out)."""
    finished = {m: [seed for seed, rows in runs[(task, m)].items()
                    if len(rows) >= planned_epochs(suite, places.config(suite, task, m))]
                for m in methods}
    common = sorted(set.intersection(*(set(finished[m]) for m in methods)))
    compared = {m: common or finished[m] or list(runs[(task, m)]) for m in methods}
    outside = [f"{method_label(m)} seed {k}" for m in methods for k in finished[m]
               if k not in compared[m]]
    return compared, common, outside


def method_rows(places: Places, suite: Suite, task: str, method: str, seeds_compared,
                by_seed, out: str, videos: bool, tables: Tables) -> list[float | None]:
    """A method's rows in every table (its final policies evaluated, a video rendered when
    asked); returns its steps to each of LEVELS over the compared seeds."""
    seeds, rs = list(by_seed), list(by_seed.values())
    folders = [places.run_dir(suite, task, method, seed) for seed in seeds]
    video_seed, video, render = ((videos and clip_for(out, task, method, seeds, folders))
                                 or (None, None, False))
    evaluated = {seed: evaluate_final(f, tables.eval_episodes,
                                      video if render and seed == video_seed else None)
                 for seed, f in zip(seeds, folders)}
    label = method_label(method)
    for seed, run, folder in zip(seeds, rs, folders):
        score = evaluated[seed]
        tables.per_run.append(
            f"| {task} | {label} | {seed} | {len(run)} | "
            + " | ".join(fmt_steps(first_reach([run], level)) for level in LEVELS)
            + f" | {np.nanmax([r['test_success_rate'] for r in run]):.2f} | "
            f"{run[-1]['test_success_rate']:.2f} | "
            + (f"{score:.2f}" if math.isfinite(score) else "n/a")
            + f" | {np.mean([r['epoch_time_s'] for r in run]):.1f} | "
            + test_share(run) + " | "
            f"{run[-1]['wall_time_s'] / 3600:.2f} | "
            + ", ".join(code_versions(folder)) + " |")
    if video and os.path.exists(video):
        tables.clips.append(f"[{task} {label}, seed {video_seed}]({os.path.basename(video)})")
    kept = [by_seed[k] for k in seeds_compared]
    seed_list = ", ".join(map(str, seeds_compared))
    tables.table1.append(
        f"| {task} | {label} | {seed_list} | {min(len(r) for r in kept)} | "
        f"{fmt_mean_sd([np.nanmax([r['test_success_rate'] for r in run]) for run in kept])} | "
        f"{fmt_mean_sd([run[-1]['test_success_rate'] for run in kept])} | "
        f"{fmt_mean_sd([evaluated[k] for k in seeds_compared])} | "
        f"{fmt_mean_sd([run[-1]['wall_time_s'] for run in kept], 2, 3600)} |")
    reach = [first_reach(kept, level) for level in LEVELS]
    row_start = f"| {task} | {label} | {seed_list} | "
    tables.efficiency.append(row_start + " | ".join(fmt_steps(x) for x in reach) + " | "
                             + compute_cells(kept) + " |")
    tables.efficiency_seeds.append(row_start + " | ".join(
        fmt_seed_steps([first_reach([r], level) for r in kept]) for level in LEVELS) + " |")
    return reach


def task_section(places: Places, suite: Suite, task: str, runs, out: str, videos: bool,
                 tables: Tables) -> list[str]:
    """A task's figures and notes for the page; its rows go into `tables`."""
    methods = [m for m in suite.methods if (task, m) in runs]
    if not methods:
        return []
    compared, common, outside = compared_seeds(places, suite, task, methods, runs)
    groups = OrderedDict((method_label(m), [runs[(task, m)][k] for k in compared[m]])
                         for m in methods)
    lines = [f"![{task}]({os.path.basename(path)})"
             for path in plot.plot_groups(groups, os.path.join(out, f"{task}_curves"),
                                          title=task)]
    lines.append("")
    lines.append(f"Seeds compared: {', '.join(map(str, common))} (finished by every method)."
                 if common else "Seeds compared: no seed is finished by every method yet; "
                 "each method shows its own runs.")
    if outside:
        lines.append("Finished, but outside the comparison until every method has that "
                     "seed (in the per-run table only): " + ", ".join(outside) + ".")
    lines.append("")
    reach = {m: method_rows(places, suite, task, m, compared[m], runs[(task, m)], out, videos,
                            tables) for m in methods}
    for a, b in suite.comparisons:
        if a in reach and b in reach:
            labels = pair_labels(a, b)
            tables.ratios.append((task, labels, list(zip(reach[a], reach[b]))))
            tables.statistics += comparison_lines(
                task, [runs[(task, a)][k] for k in compared[a]],
                [runs[(task, b)][k] for k in compared[b]], labels)
    cdp = next((m for m in methods if split_method(m)[1] == "cdp"), None)
    if cdp is not None:
        seeds = OrderedDict((k, runs[(task, cdp)][k]) for k in compared[cdp])
        path = plot.plot_correlation(seeds, os.path.join(out, f"{task}_correlation.png"),
                                     f"{task}: density vs TD error of trained trajectories")
        corr = [r.get("density_td_correlation", math.nan)
                for run in seeds.values() for r in run]
        lines.append(f"![{task} correlation]({os.path.basename(path)})")
        finite = [c for c in corr if math.isfinite(c)]
        mean = f"{np.mean(finite):.3f}" if finite else "n/a (no finite values)"
        lines.append(f"\nMean correlation over the compared CDP seeds' epochs: {mean} "
                     "(the paper's Figure 4 reports about 0.7).\n")
    return lines


def report(places: Places, suite: Suite, out: str, eval_episodes: int = 100,
           videos: bool = True) -> int:
    runs = collect(places, suite)
    if not runs:
        print(f"[suite] no results under {places.runs_root}/suite-{suite.name} yet",
              file=sys.stderr)
        return 1
    os.makedirs(out, exist_ok=True)
    page = os.path.relpath(out, places.root)
    lines = [f"# Suite `{suite.name}`: results on this machine", "",
             *([f"> {suite.note}", ""] if suite.note else []),
             "Regenerate this page from its archived runs (a fresh clone is enough; videos and "
             "final evaluations are kept from the archive):", "",
             f"    scripts/bench.sh suite report --suite {suite.name} --from-archive"
             + ("" if page == os.path.join("docs", "results", suite.name) else f" --out {page}"),
             "",
             f"The runs came from `scripts/bench.sh suite run --suite {suite.name}`.", "",
             *run_status(places, suite), "", *code_lines(places, suite), ""]
    tables = Tables(eval_episodes)
    for task in suite.tasks:
        lines += task_section(places, suite, task, runs, out, videos, tables)
    lines += ["", "## Table 1 layout", "",
              "Best and final test success are the learner's per-epoch tests (the config's "
              "test_episodes, e.g. 100 for FetchPush); the "
              f"final policy column evaluates each run's last checkpoint on {eval_episodes} "
              "episodes (`ros2 run cdp_learner_node evaluate`). Mean ± sample standard deviation "
              "(n - 1 in the denominator) over the seeds listed.", "", *tables.table1, ""]
    if tables.clips:
        lines += ["Videos of final policies (2 test episodes each): "
                  + ", ".join(tables.clips) + ".", ""]
    lines += ["## Sample efficiency", "",
              "Environment steps at which the mean test success over seeds first reaches a "
              "level; each method over the same seeds, those every method of the task has "
              "finished.",
              "", *tables.efficiency, "",
              "Each seed's own steps to the level: mean ± sample standard deviation over the "
              "seeds that reached it within the budget, and how many did.", "",
              *tables.efficiency_seeds, ""]
    for task, labels, r in tables.ratios:
        lines += [f"{labels[0]}'s environment steps over {labels[1]}'s (above 1: "
                  f"{labels[1]} is more sample-efficient):", "",
                  f"- {task}: " + ", ".join(f"{level:.0%} {fmt_ratio(*x, labels)}"
                                            for level, x in zip(LEVELS, r)), ""]
    if tables.statistics:
        pairs = "; ".join("{} against {}".format(*pair_labels(a, b)) for a, b in suite.comparisons)
        lines += ["", f"## {pairs}: how sure", "",
                  "Per-seed areas under the success curve compared with an exact permutation "
                  "test and Welch's t; steps-to-level ratios with a percentile bootstrap over "
                  "seeds, computed exactly (every resample of the seeds enumerated with its "
                  "probability; cdp_tools.results), so that no figure depends on an RNG seed.",
                  "", *tables.statistics]
    lines += ["", "## Each run", "",
              "Seeds differ in their environment and network seeds only; wall times depend on "
              "what else the machine was doing (see the results page's notes).", "",
              *tables.per_run]
    if places.archive is None:
        archive_runs(places, suite, out)
    lines += ["", f"Raw per-run files (CSV, config, final evaluation): [runs/](runs). To continue "
              f"this suite in a fresh checkout, copy them back: `mkdir -p runs/suite-{suite.name} "
              f"&& cp -r {os.path.relpath(out, places.root)}/runs/* runs/suite-{suite.name}/`."]
    with open(os.path.join(out, "results.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print(os.path.join(out, "results.md"))
    return 0
