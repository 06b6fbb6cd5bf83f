"""cdp_tools.suite: run order, resumability decisions and the report, on synthetic run folders."""
import math
import os
import subprocess
import sys

import pytest

from cdp_core.training import CsvLog, EpochRecord
from conftest import C0, C1, pixels_of_color

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture()
def suite_module():
    import cdp_tools.suite as module

    return module


@pytest.fixture()
def places(tmp_path):
    from cdp_tools.suite import Places

    return Places(ROOT, str(tmp_path / "runs"))


@pytest.fixture()
def report_module():
    import cdp_tools.suite_report as module

    return module


def write_run(folder, success, steps_per_epoch=40_000, correlation=math.nan, epoch_s=100.0,
              test_s=2.0, commit="0123456789ab"):
    log = CsvLog(os.path.join(folder, "progress.csv"))
    with open(os.path.join(folder, "code_version"), "w") as f:  # as scripts/run.sh writes it
        f.write(f"2026-12-13T10:00:00Z start {commit}\n2026-12-13T11:00:00Z resume {commit}\n")
    for epoch, rate in enumerate(success):
        log.append(EpochRecord(epoch=epoch, test_success_rate=rate, test_episodes=10,
                               critic_loss=0.1, actor_loss=-1.0, mean_q=-2.0,
                               episodes=800 * (epoch + 1), env_steps=steps_per_epoch * (epoch + 1),
                               updates=2000 * (epoch + 1), epoch_time_s=epoch_s,
                               wall_time_s=epoch_s * (epoch + 1), buffer_episodes=800 * (epoch + 1),
                               policy_version=50 * (epoch + 1), density_td_correlation=correlation,
                               test_s=test_s))


def test_push_suite_is_capped_at_0_6m_steps_and_runs_seed_major(suite_module):
    suite = suite_module.SUITES["push"]
    config = suite.config("FetchPush-v4", "cdp")
    assert [os.path.relpath(c, ROOT) for c in config] == ["config/FetchPush-v4.yaml",
                                                         "config/methods/cdp.yaml"]
    assert all(os.path.exists(c) for c in config)
    assert suite_module.StackConfig.load(list(config)).replay.replay_method == "cdp"
    # 2 workers x 8 envs x 50 cycles x 50 steps = 40k steps an epoch: 15 epochs in 0.6M
    assert suite_module.steps_per_epoch(config) == (40_000, 15)
    assert suite_module.planned_epochs(suite, config) == 15
    order = list(suite_module.planned_runs(suite))
    assert len(order) == 9 and len(suite.seeds) >= 3
    assert order[:3] == [("FetchPush-v4", m, 0) for m in ("her", "cdp", "per")]
    assert list(suite_module.planned_runs(suite, ["per"])) == [
        ("FetchPush-v4", "per", s) for s in suite.seeds]


def test_paper_suite_has_a_config_for_every_task_and_method(suite_module):
    suite = suite_module.SUITES["paper"]
    assert len(suite.tasks) == 6
    for task, method, _ in suite_module.planned_runs(suite):
        config = suite.config(task, method)
        assert all(os.path.exists(c) for c in config), config
        assert suite_module.planned_epochs(suite, config) == 200
        merged = suite_module.StackConfig.load(list(config))
        assert merged.shared.env_id == task
        assert merged.replay.replay_method == {"her": "uniform"}.get(method, method)


def test_paper_smoke_suite_runs_every_task_and_method_small(places, suite_module):
    suite = suite_module.SUITES["paper-smoke"]
    runs = list(suite_module.planned_runs(suite))
    assert {(t, m) for t, m, _ in runs} == {(t, m) for t in suite_module.SUITES["paper"].tasks
                                            for m in ("her", "cdp", "per")}
    task, method, seed = "HandManipulateEgg-v1", "cdp", 0
    epochs = suite_module.planned_epochs(suite, suite.config(task, method))
    assert epochs == 2
    cmd = suite_module.run_command(places, suite, task, method, seed, epochs, resume=False)
    assert cmd[1].endswith("config/paper/HandManipulateEgg-v1.yaml")
    assert cmd[2].endswith("config/methods/cdp.yaml")
    assert cmd[cmd.index("--workers") + 1] == "1"
    assert "learner_node.test_episodes=4" in cmd and "learner_node.n_epochs=2" in cmd
    # The overrides are ones the run script accepts for this config.
    sets = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]
    merged = suite_module.StackConfig.load(list(suite.config(task, method)), sets)
    assert merged.trainer.batch_size == 256 and merged.env.n_envs == 4


def test_run_skips_finished_runs_and_resumes_stopped_ones(places, suite_module, monkeypatch):
    suite = suite_module.Suite("t", ("FetchPush-v4",), ("her", "cdp"), (0,), 80_000)
    finished = places.run_dir(suite, "FetchPush-v4", "her", 0)
    write_run(finished, [0.1, 0.2])
    stopped = places.run_dir(suite, "FetchPush-v4", "cdp", 0)
    write_run(stopped, [0.1])
    os.makedirs(os.path.join(stopped, "checkpoints"))
    open(os.path.join(stopped, "checkpoints", "latest.pt"), "w").close()
    calls = []
    monkeypatch.setattr(suite_module.subprocess, "call", lambda cmd: calls.append(cmd) or 0)
    assert suite_module.run_suite(places, suite, [], None) == 0
    assert len(calls) == 1  # the finished run is not started again
    cmd = calls[0]
    assert cmd[1].endswith("config/FetchPush-v4.yaml") and cmd[2].endswith("methods/cdp.yaml")
    assert "--resume" in cmd
    assert cmd[cmd.index("--run-dir") + 1] == stopped
    assert "learner_node.n_epochs=2" in cmd and "all.seed=0" in cmd


def test_run_stops_at_the_first_failure(places, suite_module, monkeypatch):
    suite = suite_module.Suite("t", ("FetchPush-v4",), ("her", "cdp"), (0,), 80_000)
    calls = []
    monkeypatch.setattr(suite_module.subprocess, "call", lambda cmd: calls.append(cmd) or 3)
    assert suite_module.run_suite(places, suite, [], None) == 3
    assert len(calls) == 1 and "--resume" not in calls[0]


def test_all_runs_what_is_left_then_reports_unless_a_run_fails(places, suite_module, tmp_path,
                                                                monkeypatch):
    suite = suite_module.Suite("t", ("FetchPush-v4",), ("her",), (0, 1), 80_000)
    monkeypatch.setitem(suite_module.SUITES, "t", suite)
    write_run(places.run_dir(suite, "FetchPush-v4", "her", 0), [0.1, 0.2])

    def train(cmd):  # what scripts/run.sh leaves behind: the run's CSV
        write_run(cmd[cmd.index("--run-dir") + 1], [0.3, 0.6])
        return 0

    monkeypatch.setattr(suite_module.subprocess, "call", train)
    args = ["all", "--suite", "t", "--runs-root", places.runs_root, "--no-videos",
            "--eval-episodes", "0", "--out", str(tmp_path / "out")]
    assert suite_module.main(args) == 0
    assert "Runs finished: 2 of 2 planned." in (tmp_path / "out" / "results.md").read_text()
    monkeypatch.setattr(suite_module.subprocess, "call", lambda cmd: 5)
    args[args.index("--out") + 1] = str(tmp_path / "failed")
    three_seeds = suite_module.Suite("t", ("FetchPush-v4",), ("her",), (0, 1, 2), 80_000)
    monkeypatch.setitem(suite_module.SUITES, "t", three_seeds)
    assert suite_module.main(args) == 5
    assert not (tmp_path / "failed").exists()


def test_report_tables_and_plots(places, report_module, suite_module, tmp_path):
    suite = suite_module.Suite("t", ("FetchPush-v4",), ("her", "cdp"), (0, 1), 160_000)
    task = "FetchPush-v4"
    write_run(places.run_dir(suite, task, "her", 0), [0.0, 0.4, 0.6, 0.9], epoch_s=100)
    write_run(places.run_dir(suite, task, "her", 1), [0.2, 0.4, 0.8, 0.7], epoch_s=110)
    write_run(places.run_dir(suite, task, "cdp", 0), [0.3, 0.9, 1.0, 1.0],
              correlation=0.5, epoch_s=105)
    write_run(places.run_dir(suite, task, "cdp", 1), [0.5, 0.9, 0.9, 1.0],
              correlation=0.7, epoch_s=105)
    out = tmp_path / "results"
    assert report_module.report(places, suite, str(out)) == 0
    # Each plot draws both methods' curves (matplotlib's first two line colours); the
    # correlation plot has a line per CDP seed.
    for name in ("FetchPush-v4_curves_steps.png", "FetchPush-v4_curves_epochs.png",
                 "FetchPush-v4_correlation.png"):
        assert pixels_of_color(out / name, C0) > 50 and pixels_of_color(out / name, C1) > 50, name
    page = (out / "results.md").read_text()
    # HER: best per seed 0.9, 0.8 -> 0.85, sample SD 0.071; final 0.9, 0.7 -> 0.8 +- 0.141;
    # 400 s and 440 s of wall time; no checkpoints in these synthetic runs: the final-policy
    # column has nothing to evaluate
    assert ("| FetchPush-v4 | DDPG+HER | 0, 1 | 4 | 0.850 ± 0.071 (sample SD, n = 2) | "
            "0.800 ± 0.141 (sample SD, n = 2) | n/a | 0.12 ± 0.01 (sample SD, n = 2) |") in page
    # mean success HER: 0.1, 0.4, 0.7, 0.8 -> 50% at 120k, 90% and 99% never
    assert "| FetchPush-v4 | DDPG+HER | 0, 1 | 0.12M | not reached | not reached |" in page
    # mean success CDP: 0.4, 0.9, 0.95, 1.0 -> 50% and 90% at 80k, 99% at 160k
    assert "| FetchPush-v4 | DDPG+HER+CDP | 0, 1 | 0.08M | 0.08M | 0.16M |" in page
    # per seed: HER 50% at 120k (seed 0: 0.6 at epoch 2) and 120k (seed 1), 90% by seed 0 only
    assert ("| FetchPush-v4 | DDPG+HER | 0, 1 | 0.12M ± 0.00M (sample SD), 2 of 2 reached it | "
            "0.16M, 1 of 2 reached it | not reached (0 of 2) |") in page
    # CDP 50%: seed 0 at 80k (0.9), seed 1 at 40k (0.5); 99%: seed 0 at 120k, seed 1 at 160k
    assert ("| FetchPush-v4 | DDPG+HER+CDP | 0, 1 | 0.06M ± 0.03M (sample SD), 2 of 2 reached it "
            "| 0.08M ± 0.00M (sample SD), 2 of 2 reached it "
            "| 0.14M ± 0.03M (sample SD), 2 of 2 reached it |") in page
    assert ("- FetchPush-v4: 50% 1.50, 90% HER did not reach it, 99% HER did not reach it"
            in page)
    assert "Mean correlation over the compared CDP seeds' epochs: 0.600" in page
    assert "Seeds compared: 0, 1 (finished by every method)." in page
    assert "scripts/bench.sh suite report --suite t --from-archive --out " in page
    assert "Runs finished: 4 of 4 planned." in page
    # Each run on its own row: HER seed 1 reaches 50% at epoch 2 (120k), best 0.8, 110 s/epoch
    assert ("| FetchPush-v4 | DDPG+HER | 1 | 4 | 0.12M | not reached | not reached | 0.80 | 0.70 "
            "| n/a | 110.0 | 2.0 s (1.8%) | 0.12 | 0123456789ab |") in page
    assert "Code: every run, from its start to its last resume, at commit `0123456789ab`." in page
    # The statistics section: 2 seeds a side cannot establish anything.
    assert "## HER against CDP: how sure" in page and "permutation p = " in page
    assert "CDP's advantage is not established at this scale" in page
    archived = out / "runs" / task / "cdp" / "seed1" / "progress.csv"
    assert archived.read_text() == open(os.path.join(
        places.run_dir(suite, task, "cdp", 1), "progress.csv")).read()


def test_report_says_what_has_not_run(places, report_module, suite_module, tmp_path):
    suite = suite_module.Suite("t", ("FetchPush-v4",), ("her", "cdp"), (0, 1), 160_000)
    write_run(places.run_dir(suite, "FetchPush-v4", "her", 0), [0.1, 0.2, 0.3, 0.4])
    write_run(places.run_dir(suite, "FetchPush-v4", "cdp", 0), [0.1, 0.2],
              commit="ba9876543210+uncommitted-changes", test_s=math.nan)
    assert report_module.report(places, suite, str(tmp_path / "out")) == 0
    page = (tmp_path / "out" / "results.md").read_text()
    assert ("more than one code version" in page and "`0123456789ab` (FetchPush-v4 her seed 0)"
            in page and "`ba9876543210+uncommitted-changes` (FetchPush-v4 cdp seed 0)" in page)
    assert "| 100.0 | n/a | " in page  # a run from before test_s: no testing share
    assert "Runs finished: 1 of 4 planned." in page
    assert "DDPG+HER+CDP seed 0 (2 of 4 epochs)" in page
    assert "Not run yet: FetchPush-v4 DDPG+HER seed 1; FetchPush-v4 DDPG+HER+CDP seed 1." in page
    # CDP has no finished seed yet: no common seeds, each method over what it has
    assert "| FetchPush-v4 | DDPG+HER | 0 | not reached |" in page
    assert "no seed is finished by every method yet" in page
    archive = tmp_path / "out" / "runs" / "FetchPush-v4"
    assert (archive / "her" / "seed0" / "progress.csv").exists()
    assert not (archive / "cdp").exists()  # unfinished: not continuable from an archive


def test_one_comparison_uses_the_seeds_every_method_finished(places, report_module,
                                                             suite_module, tmp_path, monkeypatch):
    import cdp_tools.plot

    suite = suite_module.Suite("t", ("FetchPush-v4",), ("her", "cdp"), (0, 1), 160_000)
    task = "FetchPush-v4"
    write_run(places.run_dir(suite, task, "her", 0), [0.0, 0.4, 0.6, 0.9])
    write_run(places.run_dir(suite, task, "her", 1), [0.2, 0.4, 0.8, 0.7])
    write_run(places.run_dir(suite, task, "cdp", 0), [0.3, 0.9, 1.0, 1.0])
    write_run(places.run_dir(suite, task, "cdp", 1), [0.1])  # stopped after one epoch
    plotted = {}
    monkeypatch.setattr(cdp_tools.plot, "plot_groups",
                        lambda groups, prefix, title="": plotted.update(groups) or [])
    assert report_module.report(places, suite, str(tmp_path / "out")) == 0
    # Averaged with it, CDP's curve would be cut to one epoch; HER's seed 1 waits until CDP
    # has finished seed 1 too, so that curves, tables and statistics compare the same seeds.
    assert [len(run) for run in plotted["DDPG+HER+CDP"]] == [4]
    assert [len(run) for run in plotted["DDPG+HER"]] == [4]
    page = (tmp_path / "out" / "results.md").read_text()
    assert "| FetchPush-v4 | DDPG+HER+CDP | 0 | 4 | 1.000 (n = 1) | 1.000 (n = 1) | n/a |" in page
    assert "| FetchPush-v4 | DDPG+HER | 0 | 4 | 0.900 (n = 1) |" in page
    assert "outside the comparison until every method has that seed" in page
    assert "DDPG+HER seed 1." in page
    assert "HER's steps over CDP's to 50%: 1.50 (one seed a side: no interval)." in page
    assert "| FetchPush-v4 | DDPG+HER+CDP | 1 | 1 | not reached |" in page  # still in its own row
    assert "DDPG+HER+CDP seed 1 (1 of 4 epochs)" in page


def test_report_without_results_says_so(places, report_module, suite_module, tmp_path,
                                       capsys):
    suite = suite_module.Suite("t", ("FetchPush-v4",), ("her",), (0,), 1)
    assert report_module.report(places, suite, str(tmp_path / "out")) == 1
    assert "no results" in capsys.readouterr().err


def test_final_evaluation_is_parsed_and_cached(report_module, tmp_path, monkeypatch):
    folder = tmp_path / "run"
    (folder / "checkpoints").mkdir(parents=True)
    (folder / "checkpoints" / "latest.pt").write_bytes(b"x")
    calls = []

    class Done:
        returncode = 0
        stdout = "FetchPush-v4: checkpoint epoch 14: success rate 0.930 over 100 episodes\n"
        stderr = ""

    monkeypatch.setattr(report_module.subprocess, "run",
                        lambda cmd, **kw: calls.append(cmd) or Done())
    assert report_module.evaluate_final(str(folder), 100) == pytest.approx(0.93)
    assert report_module.evaluate_final(str(folder), 100) == pytest.approx(0.93)
    assert len(calls) == 1 and calls[0][-2:] == ["--episodes", "100"]
    assert math.isnan(report_module.evaluate_final(str(tmp_path / "none"), 100))
    # restored from an archive (no checkpoint): the cached figure stands, nothing is run
    (folder / "checkpoints" / "latest.pt").unlink()
    assert report_module.evaluate_final(str(folder), 100) == pytest.approx(0.93)
    assert report_module.evaluate_final(str(folder), 100, video=str(tmp_path / "v.mp4")) \
        == pytest.approx(0.93)
    assert len(calls) == 1


def test_video_comes_from_the_first_seed_that_has_one_or_a_checkpoint(report_module, tmp_path):
    out, runs = tmp_path / "out", [tmp_path / f"seed{k}" for k in range(3)]
    out.mkdir()
    for run in runs:
        (run / "checkpoints").mkdir(parents=True)
    pick = lambda: report_module.clip_for(str(out), "T", "cdp", [0, 1, 2], [str(r) for r in runs])
    assert pick() is None  # no checkpoint and no video: nothing to show
    (runs[2] / "checkpoints" / "latest.pt").write_bytes(b"x")
    assert pick() == (2, str(out / "T_cdp_seed2.mp4"), True)  # archived seeds 0, 1 skipped
    (out / "T_cdp_seed1.mp4").write_bytes(b"v")  # an archived run's video is kept
    assert pick() == (1, str(out / "T_cdp_seed1.mp4"), False)
    (runs[1] / "checkpoints" / "latest.pt").write_bytes(b"x")
    os.utime(out / "T_cdp_seed1.mp4", (0, 0))  # older than the run's new checkpoint: redo it
    assert pick() == (1, str(out / "T_cdp_seed1.mp4"), True)


def test_a_report_regenerates_from_its_archive(places, report_module, suite_module, tmp_path,
                                              monkeypatch):
    """The command at the top of a results page rebuilds it from the archived runs alone."""
    suite = suite_module.Suite("t", ("FetchPush-v4",), ("her", "cdp"), (0, 1), 160_000)
    task = "FetchPush-v4"
    for method, curves in (("her", ([0.0, 0.4, 0.6, 0.9], [0.2, 0.4, 0.8, 0.7])),
                           ("cdp", ([0.3, 0.9, 1.0, 1.0], [0.5, 0.9, 0.9, 1.0]))):
        for seed, curve in enumerate(curves):
            write_run(places.run_dir(suite, task, method, seed), curve)
    out = tmp_path / "page"
    assert report_module.report(places, suite, str(out), videos=False) == 0
    first = (out / "results.md").read_text()
    (out / "results.md").unlink()
    monkeypatch.setitem(suite_module.SUITES, "t", suite)
    assert suite_module.main(["report", "--suite", "t", "--from-archive", "--out", str(out),
                              "--no-videos", "--runs-root", str(tmp_path / "gone")]) == 0
    assert (out / "results.md").read_text() == first


def test_bench_suite_command_line_starts_from_anywhere(tmp_path):
    result = subprocess.run([sys.executable, os.path.join(ROOT, "bench", "suite.py"), "list",
                             "--suite", "smoke"], capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "FetchReach-v4 her seed 0: " in result.stdout
    assert os.path.join(ROOT, "runs", "suite-smoke") in result.stdout


def test_learner_suite_layers_learner_and_method_and_borrows_archived_runs(places, suite_module,
                                                                           monkeypatch, capsys):
    suite = suite_module.SUITES["push-learners"]
    config = suite.config("FetchPush-v4", "td3-cdp")
    assert [os.path.relpath(p, ROOT) for p in config] == [
        "config/FetchPush-v4.yaml", "config/learners/td3.yaml", "config/methods/cdp.yaml"]
    merged = suite_module.StackConfig.load(list(config))
    assert (merged.agent.algorithm, merged.agent.layer_norm, merged.replay.replay_method,
            merged.trainer.updates_per_step) == ("td3", True, "cdp", 0.25)
    assert suite_module.StackConfig.load(list(suite.config("FetchPush-v4", "her"))
                                         ).agent.algorithm == "ddpg"
    assert suite_module.planned_epochs(suite, config) == 10  # 0.4M steps of 40k
    assert [suite_module.method_label(m) for m in suite.methods] == [
        "DDPG+HER", "TD3+HER", "TD3+HER+CDP"]
    assert suite_module.pair_labels("her", "cdp") == ("HER", "CDP")
    assert suite_module.pair_labels("her", "td3-her") == ("DDPG+HER", "TD3+HER")
    # DDPG+HER is push-5seeds' archive, at the same seeds; it is never run again.
    borrowed = places.run_dir(suite, "FetchPush-v4", "her", 1)
    assert borrowed == os.path.join(ROOT, "docs/results/push-5seeds/runs/FetchPush-v4/her/seed1")
    assert os.path.exists(os.path.join(borrowed, "progress.csv"))
    started = []
    monkeypatch.setattr(suite_module.subprocess, "call", lambda cmd: started.append(cmd) or 0)
    assert suite_module.run_suite(places, suite, ["her"], None) == 0
    assert started == [] and "archived in suite push-5seeds" in capsys.readouterr().out
    assert suite_module.run_suite(places, suite, ["td3-her"], 1) == 0
    assert len(started) == 1 and os.path.join(ROOT, "config/learners/td3.yaml") in started[0]


def test_one_builder_makes_every_run_command_line():
    from cdp_tools.runcmd import run_command

    cmd = run_command("/repo", ["config/FetchPush-v4.yaml", "/abs/cdp.yaml"], "/runs/x",
                      {"all.seed": 2, "learner_node.n_epochs": 3}, ["--workers", "1"])
    assert cmd == ["/repo/scripts/run.sh", "/repo/config/FetchPush-v4.yaml", "/abs/cdp.yaml",
                   "--run-dir", "/runs/x", "--workers", "1", "--set", "all.seed=2",
                   "--set", "learner_node.n_epochs=3"]
    assert run_command("/repo", [], "d", ["a.b=1"])[-2:] == ["--set", "a.b=1"]
