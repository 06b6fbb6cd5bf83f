"""Experiment suite: method x task x seed through the real stack, and the paper's tables/plots.

    scripts/bench.sh suite all    [--suite NAME]   # run what is left, then report
    scripts/bench.sh suite run    [--suite NAME] [--only METHOD|TASK ...] [--max-runs N]
    scripts/bench.sh suite report [--suite NAME] [--out docs/results/NAME] [--from-archive]

`run` goes through the runs of a suite in order, each with scripts/run.sh in its own folder
runs/suite-NAME/<task>/<method>/seed<k>/ (config, per-epoch CSV, checkpoints, logs).
Resumable: a finished run is skipped, a run stopped mid-way continues from its last
checkpoint (--resume), so a long suite can be run in parts (--max-runs, --only) or stopped
with Ctrl-C at any time. Each run is capped at the suite's environment steps.

`report` (cdp_tools.suite_report) aggregates whatever has finished into PNG learning curves
(test success against environment steps and against epochs: the mean over seeds with its 95%
bootstrap band and the min-max range), the paper's Table 1 layout (best and final test
success, training wall time), the sample-efficiency tables (environment steps to first reach
50/90/99% mean test success, and one method's steps over another's), and the density/TD-error
correlation over training, on a results page (results.md). The statistics are
cdp_tools.results'. Where the runs are (the checkout, the runs' root, an archive) is a Places
value passed down, never module state.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import subprocess
import sys
from dataclasses import dataclass

from cdp_core.training import read_csv
from cdp_core.stack import StackConfig
from cdp_tools import runcmd

# The repository a suite runs in when none is given: scripts/env.sh exports CDP_ROOT.
DEFAULT_ROOT = os.environ.get("CDP_ROOT") or os.getcwd()

REPLAY_LABELS = {"her": "+HER", "cdp": "+HER+CDP", "per": "+HER+PER", "ddpg": ""}
LEARNER_LABELS = {"": "DDPG", "td3": "TD3", "sac": "SAC", "mher": "DDPG-MHER(λ)",
                  "relabel": "DDPG-future+actual", "explore": "DDPG-explore",
                  "targets": "DDPG-targets", "recipe": "DDPG-recipe"}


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

    def config(self, task: str, method: str, root: str = DEFAULT_ROOT) -> tuple[str, ...]:
        """The run's layered config files in the checkout `root`: the task's base
        (DDPG+HER), the learner's (config/learners) and the replay method's (config/methods)."""
        learner, replay = split_method(method)
        files = [os.path.join(root, self.config_dir, f"{task}.yaml")]
        if learner:
            files.append(os.path.join(root, "config", "learners", f"{learner}.yaml"))
        if replay != "her":
            files.append(os.path.join(root, "config", "methods", f"{replay}.yaml"))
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
    # MHER(lambda) over 2 steps (config/learners/mher.yaml) on today's DDPG+HER, at its
    # updates: whether multi-step relabelled returns buy env steps for little compute, beside
    # push-5seeds' DDPG+HER (0.44M steps to 50%, 0.52M to 90% on seed 0), and whether CDP
    # still helps on top of it. Seed 0 of mher-her first (2026-12-22), then the rest.
    "push-mher": Suite("push-mher", ("FetchPush-v4",), ("her", "mher-her", "mher-cdp"), (0, 1, 2),
                       600_000, borrowed=(("her", "push-5seeds"),),
                       comparisons=(("her", "mher-her"), ("mher-her", "mher-cdp"))),
    # The recipe search of issue 47: the cheap levers of mrl's FetchPush recipe, one at a
    # time (config/learners/relabel, explore, targets) and together (recipe), one seed to
    # 0.32M env steps (8 epochs) at today's compute (102 sample-gradients per env step), beside
    # push-5seeds' DDPG+HER seed 0; the first figure is where each leaves the 0.05-0.15
    # plateau. About 30 minutes a run here; push-recipe-2x runs the recipe at 199.7.
    "push-recipe": Suite("push-recipe", ("FetchPush-v4",),
                         ("her", "relabel-her", "explore-her", "targets-her", "recipe-her"),
                         (0,), 320_000, borrowed=(("her", "push-5seeds"),),
                         comparisons=(("her", "recipe-her"),)),
    "push-recipe-2x": Suite("push-recipe-2x", ("FetchPush-v4",), ("recipe-her",), (0,), 320_000,
                            run_args=("--set", "learner_node.n_batches=78"),
                            comparisons=()),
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


@dataclass(frozen=True)
class Places:
    """Where a suite reads and writes: the checkout `root` (its configs, docs/results), the
    folder `runs_root` holding suite-NAME/ run folders, and, for a report regenerated from
    its archive, that archive (docs/results/NAME/runs) to read the runs from instead."""

    root: str = DEFAULT_ROOT
    runs_root: str = ""
    archive: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", os.path.abspath(self.root))
        object.__setattr__(self, "runs_root",
                           os.path.abspath(self.runs_root or os.path.join(self.root, "runs")))

    def run_dir(self, suite: Suite, task: str, method: str, seed: int) -> str:
        lender = suite.lender(method)
        if lender is not None:
            return os.path.join(self.root, "docs", "results", lender, "runs", task,
                                split_method(method)[1], f"seed{seed}")
        if self.archive is not None:
            return os.path.join(self.archive, task, method, f"seed{seed}")
        return os.path.join(self.runs_root, f"suite-{suite.name}", task, method, f"seed{seed}")

    def config(self, suite: Suite, task: str, method: str) -> tuple[str, ...]:
        return suite.config(task, method, self.root)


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


def run_progress(places: Places, suite: Suite, task: str, method: str,
                 seed: int) -> tuple[list[dict], int]:
    """(the run's CSV rows so far, the epochs it is planned to have); finished when equal."""
    path = os.path.join(places.run_dir(suite, task, method, seed), "progress.csv")
    rows = read_csv(path) if os.path.exists(path) else []
    return rows, planned_epochs(suite, places.config(suite, task, method))


def run_command(places: Places, suite: Suite, task: str, method: str, seed: int, epochs: int,
                resume: bool) -> list[str]:
    return runcmd.run_command(places.root, places.config(suite, task, method),
                              places.run_dir(suite, task, method, seed),
                              {"all.seed": seed, "learner_node.n_epochs": epochs},
                              [*suite.run_args, *(["--resume"] if resume else [])])


def run_suite(places: Places, suite: Suite, only: list[str], max_runs: int | None) -> int:
    done_now = 0
    for task, method, seed in planned_runs(suite, only):
        rows, epochs = run_progress(places, suite, task, method, seed)
        folder = places.run_dir(suite, task, method, seed)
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
        code = subprocess.call(run_command(places, suite, task, method, seed, epochs, resume))
        if code != 0:
            print(f"[suite] run failed (exit {code}); rerun the suite to retry it",
                  file=sys.stderr)
            return code
        done_now += 1
    print("[suite] all runs done")
    return 0


def main(argv=None, root: str | None = None) -> int:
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
    suite = SUITES[args.suite]
    places = Places(root or DEFAULT_ROOT, args.runs_root or "")
    out = os.path.abspath(args.out or os.path.join(places.root, "docs", "results", suite.name))
    if args.from_archive:
        if args.action != "report":
            ap.error("--from-archive only reports")
        places = dataclasses.replace(places, archive=os.path.join(out, "runs"))
    if args.action == "list":
        for task, method, seed in planned_runs(suite, args.only):
            _, epochs = run_progress(places, suite, task, method, seed)
            print(f"{task} {method} seed {seed}: {epochs} epochs -> "
                  f"{places.run_dir(suite, task, method, seed)}")
        return 0
    if args.action in ("run", "all"):
        code = run_suite(places, suite, args.only, args.max_runs)
        if args.action == "run" or code != 0:
            return code
    from cdp_tools.suite_report import report

    return report(places, suite, out, args.eval_episodes, not args.no_videos)


if __name__ == "__main__":
    sys.exit(main())
