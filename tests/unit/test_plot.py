import math

import pytest

from cdp_core.training import CsvLog, EpochRecord
from cdp_tools.plot import main
from cdp_tools.results import mean_curve_band
from conftest import C0, C1, pixels_of_color


def write_run(path, successes):
    log = CsvLog(str(path / "progress.csv"))
    for epoch, success in enumerate(successes):
        log.append(EpochRecord(epoch=epoch, test_success_rate=success, test_episodes=10,
                               critic_loss=0, actor_loss=0, mean_q=0, episodes=10 * (epoch + 1),
                               env_steps=500 * (epoch + 1), updates=0, epoch_time_s=1,
                               wall_time_s=epoch + 1, buffer_episodes=0, policy_version=epoch))


def test_mean_curve_over_seeds_uses_common_epochs(tmp_path):
    from cdp_tools.plot import load
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    write_run(tmp_path / "a", [0.0, 0.5, 1.0])
    write_run(tmp_path / "b", [0.2, 0.7])
    xs, mean, low, high, lowest, highest = mean_curve_band(
        [load(str(tmp_path / "a")), load(str(tmp_path / "b"))], "env_steps")
    assert list(xs) == [500, 1000]
    assert mean == pytest.approx([0.1, 0.6])
    assert list(lowest) == [0.0, 0.5] and list(highest) == [0.2, 0.7]
    # Two seeds: the mean's bootstrap resamples are a, (a+b)/2 and b; the 95% band spans them.
    assert list(low) == [0.0, 0.5] and list(high) == [0.2, 0.7]


def test_plot_command_writes_pngs(tmp_path):
    for run, successes in (("a", [0.1, math.nan, 0.9]), ("b", [0.0, 0.5, 1.0])):
        (tmp_path / run).mkdir()
        write_run(tmp_path / run, successes)
    assert main([str(tmp_path / "a"), str(tmp_path / "b"), "--label", "HER", "--label", "CDP",
                 "--out", str(tmp_path / "curves")]) == 0
    for name in ("curves_steps.png", "curves_epochs.png"):
        path = tmp_path / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        # Both runs' curves are drawn, each in its own colour.
        assert pixels_of_color(path, C0) > 50 and pixels_of_color(path, C1) > 50, name


def test_plot_of_one_run_draws_one_curve(tmp_path):
    (tmp_path / "run").mkdir()
    write_run(tmp_path / "run", [0.1, 0.4, 0.9])
    assert main([str(tmp_path / "run")]) == 0
    path = tmp_path / "run" / "curves_steps.png"
    assert pixels_of_color(path, C0) > 200 and pixels_of_color(path, C1) == 0


def test_plot_command_reports_a_missing_run(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 1
    assert "plot:" in capsys.readouterr().err
