"""Following a live run's policy: PolicyParams taken only when they are the run's (their tag
verifies), newer than every one taken before and not older than what the learner confirms
current over a signed challenge (cdp_core.freshness.PolicyFollower), so that a recorded policy
sent again is never acted on. The env nodes and the policy node follow a run this way."""
from __future__ import annotations

import threading
import time
from typing import Callable

from cdp_bridge.auth import tag_of
from cdp_bridge.convert import POLICY_QOS
from cdp_bridge.names import CURRENT_POLICY_SERVICE, POLICY_TOPIC
from cdp_core.freshness import PolicyFollower, describe
from cdp_msgs.msg import PolicyParams
from cdp_msgs.srv import CurrentPolicy


class NoCurrentPolicy(RuntimeError):
    """The learner's CurrentPolicy service is there but has not answered for give_up_s."""


class LivePolicy:
    """Subscribes to the run's `policy` topic and calls take(msg) for each policy to act with, with
    `lock` held. refusals: for messages that are not the run's; rejections: for the run's own
    that are stale. Call ask_current() regularly (a health beat) until it is confirmed."""

    ASK_EVERY_S = 2.0
    ANSWER_WITHIN_S = 30.0
    """An answer to any of this process's challenges of the last ANSWER_WITHIN_S counts, each
    verified against its own request's tag: on a loaded machine a round trip can take longer
    than ASK_EVERY_S, and taking only the newest would then never confirm."""

    def __init__(self, node, auth, lock, take: Callable[[PolicyParams], None], refusals,
                 rejections, callback_group=None, give_up_s: float = 0.0) -> None:
        """give_up_s > 0: ask_current raises NoCurrentPolicy once the learner's service has
        been there this long without answering (a supervised node is then restarted, with a
        fresh DDS participant); 0: ask for ever."""
        self.node, self.auth, self.lock, self.take = node, auth, lock, take
        self.refusals, self.rejections = refusals, rejections
        self.follower = PolicyFollower()
        if not auth.enabled:  # nothing can be confirmed without a key: order alone
            self.follower.confirm((0, 0))
        self.asked: dict = {}  # future -> (request tag, when) of the challenges in flight
        # Asked from the caller's thread, answered in the executor's.
        self.asked_lock = threading.Lock()
        self.last_ask = None
        self.give_up_s = give_up_s
        self.unanswered_s = 0.0  # while the service was there
        self.stale = 0
        node.create_subscription(PolicyParams, POLICY_TOPIC, self.on_policy, POLICY_QOS,
                                 callback_group=callback_group)
        self.client = node.create_client(CurrentPolicy, CURRENT_POLICY_SERVICE,
                                         callback_group=callback_group)

    def on_policy(self, msg: PolicyParams) -> None:
        order = (msg.incarnation, msg.sequence)
        if msg.run_id == self.auth.run_id:  # stale by its order alone: no tag check needed
            with self.lock:
                verdict = self.follower.judge(order)
            if verdict not in (PolicyFollower.HOLD, PolicyFollower.TAKE):
                self.stale += 1
                self.rejections.refuse(f"PolicyParams version {msg.version}", "the learner",
                                       verdict)
                return
        problem = self.auth.problem(msg)
        if problem:  # a forged policy would steer what is done with it
            self.refusals.refuse(f"PolicyParams version {msg.version}", msg.run_id or "unsigned",
                                 problem)
            return
        with self.lock:
            verdict = self.follower.judge(order)
            if verdict == PolicyFollower.HOLD:  # until the learner confirms what is current
                self.follower.hold(order, msg)
            elif verdict == PolicyFollower.TAKE:
                self.take(msg)
            else:
                self.stale += 1
        if verdict not in (PolicyFollower.HOLD, PolicyFollower.TAKE):
            self.rejections.refuse(f"PolicyParams version {msg.version}", "the learner", verdict)

    def taken(self, msg: PolicyParams) -> None:
        """take() calls this once it acts with msg (the lock held)."""
        self.follower.take((msg.incarnation, msg.sequence))

    def ask_current(self) -> None:
        """Until the learner has confirmed its current policy: ask it (a signed challenge
        with a fresh nonce), again every ASK_EVERY_S while unanswered."""
        if self.follower.confirmed:
            return
        now = time.monotonic()
        if self.last_ask is not None and now - self.last_ask < self.ASK_EVERY_S:
            return
        if self.last_ask is not None and self.client.service_is_ready():
            self.unanswered_s += now - self.last_ask
            if self.give_up_s and self.unanswered_s > self.give_up_s:
                message = (f"the learner's {CURRENT_POLICY_SERVICE} service has been there "
                           f"for {self.unanswered_s:.0f} s without answering this node's "
                           "challenge: stopping, for a restart to try again")
                self.node.get_logger().error(message)
                raise NoCurrentPolicy(message)
        with self.asked_lock:
            for future, (_, when) in list(self.asked.items()):
                if now - when > self.ANSWER_WITHIN_S:
                    self.client.remove_pending_request(future)
                    del self.asked[future]
        request = self.auth.sign(CurrentPolicy.Request())
        future = self.client.call_async(request)
        with self.asked_lock:
            self.asked[future] = (tag_of(request), now)
        self.last_ask = now
        future.add_done_callback(self.on_current)

    def on_current(self, future) -> None:
        with self.asked_lock:
            asked = self.asked.pop(future, None)
        response = future.result()
        if asked is None or response is None:
            return
        problem = self.auth.problem(response, asked[0])
        if problem or not response.success:
            self.refusals.refuse("a CurrentPolicy answer", response.run_id or "unsigned",
                                 problem or response.message, response.run_id)
            return
        floor = (response.incarnation, response.sequence)
        with self.lock:
            if self.follower.confirmed:
                return
            held = self.follower.confirm(floor)
            if held is not None:
                self.take(held)
        self.node.get_logger().info(f"the learner's current policy: {describe(floor)} "
                                    f"(version {response.version}); no older policy is taken")
