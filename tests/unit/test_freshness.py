"""Freshness rules (cdp_core.freshness) and bounded refusal logging (cdp_bridge.auth.Refusals)."""
import math

import pytest

from cdp_core.freshness import PolicyFollower, TestLedger, TestRequest, next_incarnation


# ---- incarnations ---------------------------------------------------------------------------

def test_incarnations_rise_across_restarts_whatever_the_clock_says(tmp_path):
    path = str(tmp_path / "learner.incarnation")
    first = next_incarnation(path, now_ns=1_000)
    assert first == 1_000
    assert next_incarnation(path, now_ns=5_000) == 5_000  # the clock moved on
    assert next_incarnation(path, now_ns=2_000) == 5_001  # set back: still above
    assert next_incarnation(path, now_ns=5_001) == 5_002  # the same ns: still above
    assert open(path).read().strip() == "5002"


def test_an_unreadable_incarnation_file_is_refused_with_the_reason(tmp_path):
    path = tmp_path / "learner.incarnation"
    path.write_text("not a number\n")
    with pytest.raises(ValueError, match="cannot read the incarnation file"):
        next_incarnation(str(path))


# ---- following the policy ---------------------------------------------------------------------

def test_a_follower_takes_each_policy_once_and_never_goes_back():
    f = PolicyFollower()
    f.confirm((10, 0))
    for order in [(10, 0), (10, 1), (10, 5)]:
        assert f.judge(order) == PolicyFollower.TAKE
        f.take(order)
    for order in [(10, 5), (10, 4), (10, 0), (9, 99)]:  # repeats and older ones
        assert f.judge(order).startswith("stale:"), order
    assert "a repeat of the newest" in f.judge((10, 5))
    assert "older than the newest" in f.judge((10, 2))
    assert f.judge((11, 0)) == PolicyFollower.TAKE  # a restarted learner's first policy


def test_a_follower_that_just_started_holds_policies_until_the_learner_confirms():
    f = PolicyFollower()
    assert not f.confirmed
    # A recorded old policy and the current (latched) one arrive before the answer.
    assert f.judge((10, 3)) == PolicyFollower.HOLD
    f.hold((10, 3), "old")
    f.hold((10, 40), "current")
    f.hold((10, 7), "older")  # the newest seen is kept
    assert f.confirm((10, 40)) == "current"
    assert f.newest == (10, 40)
    assert f.judge((10, 3)).startswith("stale:")
    assert f.judge((10, 41)) == PolicyFollower.TAKE


def test_a_held_policy_below_the_floor_is_dropped_and_older_ones_refused_after():
    f = PolicyFollower()
    f.hold((10, 3), "recorded")
    assert f.confirm((12, 0)) is None  # a newer learner: the recording is of its predecessor
    assert f.newest is None
    assert "older than the learner's current policy" in f.judge((10, 50))
    assert f.judge((12, 0)) == PolicyFollower.TAKE


def test_a_later_confirmation_never_lowers_the_floor():
    f = PolicyFollower()
    f.confirm((12, 5))
    f.confirm((12, 1))
    assert f.judge((12, 3)).startswith("stale:")


# ---- test results -----------------------------------------------------------------------------

def test_a_test_result_counts_once_for_the_request_it_answers():
    ledger = TestLedger()
    ledger.ask(TestRequest(epoch=3, version=40, incarnation=7, sequence=44))
    assert ledger.offer("env_node_0", 3, 40, 7, 44, 5, 0.8) == ""
    assert ledger.offer("env_node_0", 3, 40, 7, 44, 5, 0.8).startswith("duplicate:")
    assert ledger.offer("env_node_1", 3, 40, 6, 44, 5, 1.0).startswith("stale:")  # old learner
    assert ledger.offer("env_node_1", 2, 32, 7, 35, 5, 1.0).startswith("stale:")  # last epoch
    assert ledger.offer("env_node_1", 3, 40, 7, 43, 5, 1.0).startswith("stale:")  # other request
    assert ledger.episodes() == 5
    assert ledger.offer("env_node_1", 3, 40, 7, 44, 5, 0.4) == ""
    assert ledger.close() == (pytest.approx(0.6), 10)
    assert "no test is open" in ledger.offer("env_node_1", 3, 40, 7, 44, 5, 0.4)


def test_a_test_asked_again_keeps_its_results_and_counts_each_source_once():
    ledger = TestLedger()
    ledger.ask(TestRequest(epoch=3, version=40, incarnation=7, sequence=44))
    assert ledger.offer("env_node_0", 3, 40, 7, 44, 5, 0.8) == ""
    ledger.ask(TestRequest(epoch=3, version=40, incarnation=7, sequence=45))  # asked again
    assert ledger.sources() == ["env_node_0"] and ledger.episodes() == 5
    assert ledger.offer("env_node_0", 3, 40, 7, 45, 5, 0.8).startswith("duplicate:")
    assert ledger.offer("env_node_1", 3, 40, 7, 46, 5, 1.0).startswith("stale:")  # not asked
    assert ledger.offer("env_node_1", 3, 41, 7, 45, 5, 1.0).startswith("stale:")  # other policy
    assert ledger.offer("env_node_1", 3, 40, 7, 45, 5, 0.4) == ""
    assert ledger.close() == (pytest.approx(0.6), 10)
    # The next epoch's test is a new test: nothing of the last one is kept or accepted.
    ledger.ask(TestRequest(epoch=4, version=50, incarnation=7, sequence=56))
    assert ledger.episodes() == 0
    assert ledger.offer("env_node_1", 3, 40, 7, 45, 5, 0.4).startswith("stale:")
    assert ledger.offer("env_node_1", 4, 50, 7, 45, 5, 0.4).startswith("stale:")


def test_a_ledger_with_no_result_closes_as_nan():
    ledger = TestLedger()
    ledger.ask(TestRequest(0, 10, 1, 11))
    rate, n = ledger.close()
    assert math.isnan(rate) and n == 0


# ---- refusals in bounded memory and volume -----------------------------------------------------

class Lines:
    def __init__(self):
        self.lines = []

    def warn(self, text):
        self.lines.append(text)


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def refusals():
    from cdp_bridge.auth import Refusals

    log, clock = Lines(), Clock()
    return Refusals(log, interval_s=10.0, clock=clock), log, clock


def test_a_flood_of_refusals_logs_the_first_of_each_kind_then_one_summary_an_interval():
    r, log, clock = refusals()
    for k in range(50_000):  # varied sender names, two kinds
        clock.t = k * 1e-3  # 50 s of flood
        reason = ("forged or altered (its tag does not verify)" if k % 2 else
                  "not authenticated (no run id: a process outside the run)")
        r.refuse(f"episode {k}", f"intruder_{k}", reason)
    r.tick()
    assert r.count == 50_000
    assert len(log.lines) <= 2 + 6, log.lines  # 2 first ones, a summary every 10 s
    assert log.lines[0].startswith("refused episode 0 from 'intruder_0': not authenticated")
    assert "forged or altered (its tag" in log.lines[1]
    summary = log.lines[2]
    assert "messages in the last 10 s" in summary and "others" in summary, summary
    assert dict(r.by_kind) == {"episode: not authenticated": 25_000,
                               "episode: forged or altered": 25_000}
    # Bounded memory: an interval counts at most MAX_SENDERS names.
    assert len(r._window_senders) <= r.MAX_SENDERS


def test_the_refusal_summary_counts_every_message_it_does_not_show():
    r, log, clock = refusals()
    for k in range(25):
        r.refuse(f"episode {k}", "env_node_0", f"duplicate: episode {k} of 'env_node_0'")
    clock.t = 11.0
    r.tick()
    assert log.lines[0] == "refused episode 0 from 'env_node_0': duplicate: episode 0 of 'env_node_0'"
    assert log.lines[1].startswith("refused 24 messages in the last 11 s (25 in all): "
                                   "episode: duplicate 24; claimed senders: 'env_node_0' 24"), \
        log.lines
    clock.t = 30.0
    r.tick()  # nothing new: no line
    assert len(log.lines) == 2


def test_kinds_are_bounded_too():
    r, log, clock = refusals()
    for k in range(500):
        r.refuse("m", "s", f"kind{k}: x")
    assert len(r.by_kind) <= r.MAX_KINDS + 1
    assert len(log.lines) <= r.MAX_KINDS + 1


# ---- service requests ---------------------------------------------------------------------------

def test_a_request_is_taken_once_and_only_while_fresh():
    from cdp_core.freshness import RequestWindow

    s = 1_000_000_000
    now = [100 * s]
    window = RequestWindow(started_ns=90 * s, window_s=60, skew_s=1, clock=lambda: now[0])
    assert window.problem(nonce=1, sent_ns=99 * s) == ""
    assert "a repeat of an earlier request (nonce 1)" in window.problem(1, 99 * s)
    assert window.problem(2, int(89.5 * s)) == ""  # within the clocks' skew of the start
    assert "before this node started" in window.problem(3, 80 * s)  # its predecessor's
    assert "in this host's future" in window.problem(4, 102 * s)
    now[0] = 200 * s
    assert "more than the 60 s a request is good for" in window.problem(5, 130 * s)
    assert window.problem(6, 199 * s) == ""
    assert list(window.seen) == [6]  # the nonces older than the window are forgotten


def test_a_restarted_server_refuses_every_request_its_predecessor_took():
    from cdp_core.freshness import RequestWindow

    s = 1_000_000_000
    first = RequestWindow(started_ns=10 * s, clock=lambda: 20 * s)
    recorded = [(k, (11 + k) * s) for k in range(5)]
    assert all(first.problem(n, t) == "" for n, t in recorded)
    restarted = RequestWindow(started_ns=20 * s, clock=lambda: 21 * s)  # remembers nothing
    assert all("before this node started" in restarted.problem(n, t) for n, t in recorded)


def test_the_incarnation_file_may_live_in_a_folder_not_made_yet(tmp_path):
    path = tmp_path / "runs" / "latest" / "learner.incarnation"
    assert next_incarnation(str(path), now_ns=7) == 7 and path.read_text() == "7\n"
