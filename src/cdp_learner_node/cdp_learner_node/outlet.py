"""The learner's outlet (cdp_core.trainer's Outlet): policies out on `policy` (and the signed
answer to a starting follower's CurrentPolicy challenge), test results in on `test_results`,
each epoch's figures out on `epoch_stats`."""
from __future__ import annotations

import threading
import time

from cdp_core.freshness import TestLedger, TestRequest
from cdp_core.policy import PolicySnapshot
from cdp_core.training import EpochRecord
from cdp_msgs.msg import EpochStats, PolicyParams, TestResult
from cdp_msgs.srv import CurrentPolicy
from cdp_bridge.auth import tag_of
from cdp_bridge.convert import POLICY_QOS, REPORT_QOS, REPORT_SUBSCRIPTION_QOS, fill_policy_msg
from cdp_bridge.names import (CURRENT_POLICY_SERVICE, EPOCH_STATS_TOPIC, POLICY_TOPIC,
                              TEST_RESULTS_TOPIC)


class PolicyOutlet:
    """`wiring`: the node's auth, refusals, health, logger and stop check. incarnation: this
    learner's (cdp_core.freshness.next_incarnation), above every earlier one of the run, so
    that its policies are newer than any of theirs. run_left_s(epoch): the run's ETA."""

    def __init__(self, wiring, incarnation: int, test_timeout_s: float,
                 test_ask_again_s: float, n_epochs: int, run_left_s):
        self.w = wiring
        self.incarnation = incarnation
        self.test_timeout_s = test_timeout_s
        self.test_ask_again_s = test_ask_again_s
        self.tested: PolicySnapshot | None = None  # the policy of the open test
        self.n_epochs = n_epochs
        self.run_left_s = run_left_s
        self.lock = threading.Lock()
        self.arrived = threading.Condition(self.lock)
        self.tests = TestLedger()
        self.sequence = 0  # of the next PolicyParams
        self.newest_policy = (0, -1)  # (sequence, version) of the newest published
        node = wiring.node
        self.policy_pub = node.create_publisher(PolicyParams, POLICY_TOPIC, POLICY_QOS)
        self.stats_pub = node.create_publisher(EpochStats, EPOCH_STATS_TOPIC, REPORT_QOS)
        node.create_subscription(TestResult, TEST_RESULTS_TOPIC, self.on_test_result,
                                 REPORT_SUBSCRIPTION_QOS)
        node.create_service(CurrentPolicy, CURRENT_POLICY_SERVICE, self.on_current_policy)

    # ---- executor thread ----------------------------------------------------------------

    def on_test_result(self, msg: TestResult) -> None:
        w = self.w
        what = f"the TestResult of epoch {msg.epoch}"
        problem = w.auth.problem(msg)
        if problem:
            w.refusals.refuse(what, msg.source, problem, msg.run_id)
            return
        if msg.episodes == 0 or not 0.0 <= msg.success_rate <= 1.0 or msg.epoch < 0:
            w.rejections.refuse(what, msg.source, f"invalid: epoch {msg.epoch}, "
                                f"{msg.episodes} episodes, success rate {msg.success_rate}")
            return
        with self.lock:
            why = self.tests.offer(msg.source, msg.epoch, msg.policy_version,
                                   msg.learner_incarnation, msg.policy_sequence, msg.episodes,
                                   msg.success_rate)
            if not why:
                self.arrived.notify_all()
        if why:
            w.rejections.refuse(what, msg.source, why)

    def on_current_policy(self, request, response):
        """The signed challenge of a follower that starts: which policy is current."""
        w = self.w
        problem = w.auth.problem(request)
        if problem:
            w.refusals.refuse("a CurrentPolicy request", request.run_id or "unsigned",
                              problem, request.run_id)
            response.success, response.message = False, problem
        else:
            with self.lock:
                sequence, version = self.newest_policy
            response.success = True
            response.incarnation, response.sequence, response.version = (
                self.incarnation, sequence, version)
        return w.auth.sign(response, tag_of(request))

    # ---- Outlet (training thread) -------------------------------------------------------

    def publish_policy(self, snapshot: PolicySnapshot, test_epoch: int) -> None:
        msg = fill_policy_msg(PolicyParams(), snapshot, test_epoch, self.incarnation,
                              self.sequence)
        with self.lock:
            if test_epoch >= 0:  # open before any answer can come
                self.tests.ask(TestRequest(test_epoch, msg.version, self.incarnation,
                                           self.sequence))
                self.tested = snapshot
            self.newest_policy = (self.sequence, msg.version)
            self.sequence += 1
        self.policy_pub.publish(self.w.auth.sign(msg))

    def test_success(self, epoch: int, episodes: int) -> tuple[float, int]:
        """The open test's (success rate, episodes) once `episodes` have been reported or
        test_timeout_s has passed. Every test_ask_again_s without them, the test is asked
        again (a new publication of the tested policy): a request can be lost on the way."""
        w = self.w
        start = time.monotonic()
        asked = start
        while True:
            with self.lock:
                got = self.tests.episodes()
                answered = self.tests.sources()
            now = time.monotonic()
            if got >= episodes:
                break
            if now - start > self.test_timeout_s:
                w.log.warn(f"epoch {epoch}: test results incomplete after "
                           f"{self.test_timeout_s} s ({got} of {episodes} episodes, from "
                           f"{', '.join(answered) or 'no env node'})")
                break
            if self.test_ask_again_s > 0 and now - asked > self.test_ask_again_s:
                w.log.warn(f"epoch {epoch}: {got} of {episodes} test episodes after "
                           f"{now - start:.0f} s (from {', '.join(answered) or 'no env node'}):"
                           f" asking again (publication {self.sequence})")
                self.publish_policy(self.tested, epoch)
                asked = now
            w.check_running()
            w.doing(f"waiting for epoch {epoch}'s test results")
            w.health.beat()
            with self.lock:
                if self.tests.episodes() == got:
                    self.arrived.wait(timeout=0.5)
        with self.lock:
            return self.tests.close()

    def report(self, record: EpochRecord) -> None:
        self.stats_pub.publish(EpochStats(
            **{c: getattr(record, c) for c in EpochRecord.columns()}, n_epochs=self.n_epochs,
            run_eta_s=float(self.run_left_s(record.epoch))))
