"""A follower's challenge for the current policy (cdp_bridge.follow.LivePolicy), against a
stand-in learner in its own rclpy context: an answer slower than the re-ask interval still
confirms (each answer verifies against its own request), a service that is there and never
answers this node's challenge ends the wait with NoCurrentPolicy, and no service at all is waited for."""
import threading
import time

import pytest

from conftest import RosClient, wait_until

pytestmark = pytest.mark.integration


class Refusals:
    def __init__(self):
        self.lines = []

    def refuse(self, *args, **kwargs):
        self.lines.append(args)


def follower(ros_client, auth, give_up_s=0.0):
    from cdp_bridge.follow import LivePolicy

    taken = []
    live = LivePolicy(ros_client.node, auth, threading.Lock(), taken.append, Refusals(),
                      Refusals(), give_up_s=give_up_s)
    return live


def stand_in_learner(domain, auth, first_after_s):
    """A CurrentPolicy server that answers the first request truly after first_after_s (None:
    never) and every other one at once with a tag made for no request, which the follower
    refuses: only an answer to its first challenge can confirm."""
    from cdp_bridge.auth import tag_of
    from cdp_bridge.names import CURRENT_POLICY_SERVICE
    from cdp_msgs.srv import CurrentPolicy

    learner = RosClient("stand_in_learner", domain)
    asked = []

    def answer(request, response):
        asked.append(request)
        response.success = True
        response.incarnation, response.sequence, response.version = 7, 3, 30
        if len(asked) == 1 and first_after_s is not None:
            time.sleep(first_after_s)  # holds up the stand-in's own executor only
            return auth.sign(response, tag_of(request))
        return auth.sign(response, b"a tag of no request")

    learner.node.create_service(CurrentPolicy, CURRENT_POLICY_SERVICE, answer)
    return learner, asked


def ask_until(live, done, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not done():
        live.ask_current()
        time.sleep(0.05)


@pytest.fixture()
def auth():
    from cdp_bridge.auth import MessageAuth
    from cdp_core.auth import new_run_key

    return MessageAuth(new_run_key())


def test_an_answer_slower_than_the_re_ask_interval_confirms(ros_client, ros_domain, auth):
    learner, asked = stand_in_learner(ros_domain, auth, 3.0)  # > ASK_EVERY_S
    try:
        live = follower(ros_client, auth, give_up_s=60.0)
        assert live.client.wait_for_service(timeout_sec=30)
        ask_until(live, lambda: live.follower.confirmed, 30)
        assert live.follower.confirmed and live.follower.floor == (7, 3)
        assert len(asked) >= 2  # asked again meanwhile: the first, slow answer confirmed
        # The later answers, made for no request, are refused when they come.
        wait_until(lambda: live.refusals.lines, 30, what="the refused later answers")
    finally:
        learner.close()


def test_a_service_that_never_answers_ends_the_wait_and_no_service_is_waited_for(
        ros_client, ros_domain, auth):
    from cdp_bridge.follow import NoCurrentPolicy

    live = follower(ros_client, auth, give_up_s=3.0)
    ask_until(live, lambda: False, 5.0)  # no learner at all: waited for, not given up
    assert not live.follower.confirmed and live.unanswered_s == 0.0
    learner, asked = stand_in_learner(ros_domain, auth, None)
    try:
        assert live.client.wait_for_service(timeout_sec=30)
        with pytest.raises(NoCurrentPolicy, match="without answering"):
            ask_until(live, lambda: False, 30)
        assert 3.0 < live.unanswered_s < 30.0 and asked and not live.follower.confirmed
    finally:
        learner.close()
