"""The ROS side of cdp_core.auth: sign and check the stack's messages, count and log refusals.

Every Episode, PolicyParams and TestResult and every request and answer of the three services
carries run_id and auth fields (cdp_msgs); MessageAuth fills them on the way out and says why
a message is not this run's on the way in. A node without a key (run_key_file empty) signs
and checks nothing.
"""
from __future__ import annotations

import array
import collections
import secrets
import time

from cdp_core.auth import RunAuth, load_run_key, namespace_of

UNSIGNED_FIELDS = ("run_id", "auth")


def _fields(msg) -> list[tuple[str, str, object]]:
    return [(name, ros_type, getattr(msg, name))
            for name, ros_type in msg.get_fields_and_field_types().items()
            if name not in UNSIGNED_FIELDS]


def _kind(msg) -> str:
    return type(msg).__name__  # Episode, SampleBatch_Request, SampleBatch_Response, ...


class MessageAuth:
    def __init__(self, key: bytes | None):
        self.core = RunAuth(key) if key else None

    @property
    def enabled(self) -> bool:
        return self.core is not None

    @property
    def run_id(self) -> str:
        return self.core.run_id if self.core else ""

    def sign(self, msg, context: bytes = b""):
        """msg with this run's id and its tag (context: the request's tag, for an answer);
        a request gets a fresh random nonce (and the time it is made, sent_ns) first."""
        if self.core is not None:
            if hasattr(msg, "nonce"):
                msg.nonce = secrets.randbits(64)
            if hasattr(msg, "sent_ns"):
                msg.sent_ns = time.time_ns()
            msg.run_id = self.core.run_id
            msg.auth = array.array("B", self.core.tag(_kind(msg), _fields(msg), context))
        return msg

    def problem(self, msg, context: bytes = b"") -> str:
        """Why msg is not this run's ('' when it is, or when this node checks nothing)."""
        if self.core is None:
            return ""
        return self.core.problem(_kind(msg), msg.run_id, msg.auth, _fields(msg), context)


def tag_of(msg) -> bytes:
    return bytes(msg.auth)


def node_auth(node, run_key_file: str) -> MessageAuth:
    """The node's MessageAuth from its run key; ValueError with the reason when the key
    cannot be used or the node does not run in its run's namespace."""
    if not run_key_file:
        node.get_logger().warn(
            "run_key_file is empty: messages are neither signed nor checked, so any process "
            "on this ROS domain can feed this node (scripts/run.sh gives every node its run's "
            "key)")
        return MessageAuth(None)
    key = load_run_key(run_key_file)
    want = namespace_of(key)
    if node.get_namespace() != want:
        raise ValueError(f"this node runs in namespace {node.get_namespace()!r}, but its run "
                         f"key {run_key_file} is the run in {want!r}: start it with "
                         f"--ros-args -r __ns:={want}")
    return MessageAuth(key)


class Refusals:
    """Messages refused (not this run's, stale, duplicates, invalid): counted in bounded
    memory and logged in bounded volume, whatever a flood sends. The first refusal of each
    kind (the message's type and the reason up to its first ' (' or ':') is logged at once,
    in full; after that one
    summary line per `interval_s` says how many were refused in it, of which kinds and from
    which claimed senders (the 5 commonest; at most MAX_SENDERS are counted an interval, the
    rest as others). `tick()` (the node's health timer) writes a due summary when the flood
    has stopped."""

    MAX_KINDS = 32
    MAX_SENDERS = 1000

    def __init__(self, logger, interval_s: float = 10.0, clock=time.monotonic):
        self.logger = logger
        self.interval_s = interval_s
        self.clock = clock
        self.count = 0
        self.by_kind: collections.Counter = collections.Counter()
        self.last = ""
        self._since = clock()
        self._window = 0
        self._window_kinds: collections.Counter = collections.Counter()
        self._window_senders: collections.Counter = collections.Counter()
        self._window_other_senders = 0

    @staticmethod
    def subject_of(what: str) -> str:
        """'episode 12' -> 'episode', 'the TestResult of epoch 3' -> 'TestResult'."""
        words = [w for w in what.split() if w not in ("the", "a", "an")]
        return words[0] if words else "message"

    @staticmethod
    def kind_of(reason: str) -> str:
        cut = min((i for i in (reason.find(" ("), reason.find(":")) if i >= 0),
                  default=len(reason))
        return reason[:cut].strip() or "other"

    def refuse(self, what: str, sender: str, reason: str, run_id: str = "",
               kind: str = "") -> None:
        """sender: the name the message claims; run_id: the run it claims (shown with the
        sender when it is not this run's); kind: the summary's heading for it (default: from
        the reason)."""
        kind = f"{self.subject_of(what)}: {kind or self.kind_of(reason)}"
        if kind not in self.by_kind and len(self.by_kind) >= self.MAX_KINDS:
            kind = "other"
        first = kind not in self.by_kind
        self.count += 1
        self.by_kind[kind] += 1
        self.last = f"{what}: {reason}"
        self._window += 1
        self._window_kinds[kind] += 1
        who = sender if not run_id else f"{sender} of run {run_id}"
        if who in self._window_senders or len(self._window_senders) < self.MAX_SENDERS:
            self._window_senders[who] += 1
        else:
            self._window_other_senders += 1
        if first:
            self.logger.warn(f"refused {what} from {sender!r}: {reason}")
            self._window -= 1  # logged in full: the summary counts the others
            self._window_kinds[kind] -= 1
            self._window_senders[who] -= 1
        self.tick()

    def tick(self) -> None:
        now = self.clock()
        if now - self._since < self.interval_s:
            return
        if self._window:
            kinds = ", ".join(f"{k} {n}" for k, n in self._window_kinds.most_common() if n)
            top = [(s, n) for s, n in self._window_senders.most_common(5) if n]
            rest = sum(self._window_senders.values()) - sum(n for _, n in top)
            rest += self._window_other_senders
            senders = ", ".join(f"{s!r} {n}" for s, n in top) + (f", others {rest}" if rest
                                                                 else "")
            self.logger.warn(f"refused {self._window} messages in the last "
                             f"{now - self._since:.0f} s ({self.count} in all): {kinds}; "
                             f"claimed senders: {senders}; last: {self.last}")
        self._since = now
        self._window = 0
        self._window_kinds.clear()
        self._window_senders.clear()
        self._window_other_senders = 0


def episode_refusal_kind(err: Exception) -> str:
    """The summary heading of a refused episode (EpisodeRejected.kind): a duplicate (a
    recorded one sent again), out of bounds, ... whatever its values, so that a flood of
    them logs one line of each kind."""
    return getattr(err, "kind", "invalid episode")
