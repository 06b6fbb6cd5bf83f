"""The supervisor's hang rule (cdp_tools.supervise.HangDetector), without processes."""
from __future__ import annotations

from cdp_tools.supervise import HangDetector


def test_a_node_is_hung_only_after_the_timeout_without_progress():
    d = HangDetector(timeout_s=10, startup_s=30)
    d.started("env_node_0", now=0.0)
    assert d.hung(25.0) == {}  # still within the start-up allowance
    assert "30 s after its start" in d.hung(31.0)["env_node_0"]
    d.report("env_node_0", now=31.5, loop_age_s=0.2)  # a late first report counts
    assert d.hung(40.0) == {}
    # Reports keep coming but the main loop no longer steps: hung once its age passes 10 s.
    for t in range(41, 52):
        d.report("env_node_0", now=float(t), loop_age_s=t - 40.0)
    assert d.hung(50.0) == {}
    assert "no progress" in d.hung(51.5)["env_node_0"]


def test_silence_counts_from_the_last_report():
    d = HangDetector(timeout_s=5, startup_s=60)
    d.started("replay_node", now=0.0)
    d.report("replay_node", now=2.0, loop_age_s=0.0)
    assert d.hung(6.9) == {}
    assert list(d.hung(7.1)) == ["replay_node"]


def test_a_restart_gets_the_start_up_allowance_again():
    d = HangDetector(timeout_s=5, startup_s=20)
    d.started("learner_node", now=0.0)
    d.report("learner_node", now=1.0, loop_age_s=0.0)
    d.started("learner_node", now=100.0)
    assert d.hung(115.0) == {}
    assert list(d.hung(121.0)) == ["learner_node"]


def test_reports_of_other_nodes_and_bad_ages_are_ignored():
    d = HangDetector(timeout_s=5, startup_s=5)
    d.report("env_node_9", now=1.0, loop_age_s=0.0)  # another host's node
    assert d.hung(100.0) == {}
    d.started("env_node_0", now=0.0)
    d.report("env_node_0", now=4.0, loop_age_s=float("nan"))
    d.report("env_node_0", now=4.0, loop_age_s=-3.0)
    assert d.hung(8.9) == {} and list(d.hung(9.1)) == ["env_node_0"]
