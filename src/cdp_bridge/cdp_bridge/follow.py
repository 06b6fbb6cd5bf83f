"""Following a live run's policy: PolicyParams taken only when they are the run's (their tag
verifies), newer than every one taken before and not older than what the learner confirms
current over a signed challenge (cdp_core.freshness.PolicyFollower), so that a recorded policy
sent again is never acted on. The env nodes and the policy node follow a run this way."""
from __future__ import annotations

import time
from typing import Callable

from cdp_bridge.auth import tag_of
from cdp_bridge.convert import POLICY_QOS
from cdp_bridge.names import CURRENT_POLICY_SERVICE, POLICY_TOPIC
from cdp_core.freshness import PolicyFollower, describe
from cdp_msgs.msg import PolicyParams
from cdp_msgs.srv import CurrentPolicy


class LivePolicy:
    """Subscribes to the run's `policy` topic and calls take(msg) for each policy to act with, with
    `lock` held. refusals: for messages that are not the run's; rejections: for the run's own
    that are stale. Call ask_current() regularly (a health beat) until it is confirmed."""

    ASK_EVERY_S = 2.0

    def __init__(self, node, auth, lock, take: Callable[[PolicyParams], None], refusals,
                 rejections, callback_group=None) -> None:
        self.node, self.auth, self.lock, self.take = node, auth, lock, take
        self.refusals, self.rejections = refusals, rejections
        self.follower = PolicyFollower()
        if not auth.enabled:  # nothing can be confirmed without a key: order alone
            self.follower.confirm((0, 0))
        self.asked = None  # (future, request tag, when) of the challenge in flight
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
        if self.asked is not None and now - self.asked[2] < self.ASK_EVERY_S:
            return
        if self.asked is not None:
            self.client.remove_pending_request(self.asked[0])
        request = self.auth.sign(CurrentPolicy.Request())
        future = self.client.call_async(request)
        self.asked = (future, tag_of(request), now)
        future.add_done_callback(self.on_current)

    def on_current(self, future) -> None:
        asked = self.asked
        response = future.result()
        if asked is None or future is not asked[0] or response is None:
            return
        problem = self.auth.problem(response, asked[1])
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
