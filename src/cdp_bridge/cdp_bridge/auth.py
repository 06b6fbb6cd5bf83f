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
        a request gets a fresh random nonce first."""
        if self.core is not None:
            if hasattr(msg, "nonce"):
                msg.nonce = secrets.randbits(64)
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


class SeenNonces:
    """The nonces of the last `size` requests: a request seen before (a recorded one sent
    again) is refused."""

    def __init__(self, size: int = 100_000):
        self.order: collections.deque = collections.deque(maxlen=size)
        self.seen: set[int] = set()

    def first_time(self, nonce: int) -> bool:
        if nonce in self.seen:
            return False
        if len(self.order) == self.order.maxlen:
            self.seen.discard(self.order[0])
        self.order.append(nonce)
        self.seen.add(nonce)
        return True


class Refusals:
    """Messages refused as not this run's: counted, and logged the first time from each
    claimed sender (name and run) and then at each power of ten (a flood does not flood the
    log)."""

    def __init__(self, logger):
        self.logger = logger
        self.count = 0
        self.by_sender: collections.Counter = collections.Counter()
        self.last = ""

    def refuse(self, what: str, sender: str, reason: str, run_id: str = "") -> None:
        """sender: the name the message claims; run_id: the run it claims (a spoofer of
        this run's env_node_0 and another run's env_node_0 are two senders)."""
        self.count += 1
        self.by_sender[sender, run_id] += 1
        n = self.by_sender[sender, run_id]
        self.last = f"{what}: {reason}"
        if str(n).rstrip("0") == "1":  # 1, 10, 100, ...
            self.logger.warn(f"refused {what} from {sender!r}: {reason}"
                             + (f" ({n} refused from it so far)" if n > 1 else ""))
