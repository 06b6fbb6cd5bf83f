"""The ROS side of cdp_core.bag: record the replay node's accepted episodes as CDR, and
preload a run from bags."""
from __future__ import annotations

import collections
import os
import re
import threading
from dataclasses import dataclass, field

from ament_index_python.packages import get_package_share_directory
from rclpy.serialization import deserialize_message, serialize_message

from cdp_core.bag import BagError, BagWriter, qos_yaml, read_messages
from cdp_core.episode import EpisodeAdmission, EpisodeRejected
from cdp_core.spec import TaskSpec
from cdp_msgs.msg import Episode
from cdp_msgs.msg import TaskSpec as TaskSpecMsg

from .convert import EPISODE_QOS, episode_fields
from .names import EPISODES_TOPIC, TASK_TOPIC
from .task import TASK_QOS, fill_task_msg

EPISODE_TYPE = "cdp_msgs/msg/Episode"
TASK_TYPE = "cdp_msgs/msg/TaskSpec"
# Where a bag made outside a run (evaluate --bag, cdp_tools.bag import) keeps its episodes
# and task: a run's recording's topics without the run's namespace.
STANDALONE_EPISODE_TOPIC = "/" + EPISODES_TOPIC
STANDALONE_TASK_TOPIC = "/" + TASK_TOPIC
CHUNK_BYTES = 128 << 10


_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
               "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"}
_SEPARATOR = "=" * 80


def _msg_text(package: str, name: str) -> str:
    path = os.path.join(get_package_share_directory(package), "msg", name + ".msg")
    with open(path) as f:
        return f.read()


def _nested_types(package: str, text: str) -> list[str]:
    """pkg/Name of every message type the fields of a .msg text use."""
    out = []
    for line in text.splitlines():
        tokens = line.split("#", 1)[0].split()
        if len(tokens) < 2 or "=" in tokens[1] or "=" in tokens[0]:
            continue  # a comment, blank, or a constant
        base = re.split(r"[\[<]", tokens[0], maxsplit=1)[0]
        if base in _PRIMITIVES:
            continue
        if base == "Header":
            base = "std_msgs/Header"
        nested_package, _, nested_name = base.rpartition("/")
        out.append(f"{nested_package or package}/{nested_name.split('/')[-1]}")
    return out


def message_definition(type_name: str) -> str:
    """The type's .msg text followed by that of every message type it uses (each once,
    under a `MSG: pkg/Name` line): the ros2msg schema of MCAP, what lets any reader
    decode a bag's messages without the package installed."""
    package, _, name = type_name.split("/")
    parts, seen = [_msg_text(package, name)], {f"{package}/{name}"}
    queue = _nested_types(package, parts[0])
    while queue:
        dependency = queue.pop(0)
        if dependency in seen:
            continue
        seen.add(dependency)
        dep_package, dep_name = dependency.split("/")
        text = _msg_text(dep_package, dep_name)
        parts.append(f"{_SEPARATOR}\nMSG: {dependency}\n{text}")
        queue += _nested_types(dep_package, text)
    return "\n".join(p.rstrip("\n") for p in parts) + "\n"


def qos_of(profile) -> str:
    """An rclpy QoSProfile in rosbag2's offered_qos_profiles form."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    return qos_yaml(
        "reliable" if profile.reliability == ReliabilityPolicy.RELIABLE else "best_effort",
        "transient_local" if profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
        else "volatile", profile.depth,
        "keep_all" if profile.history == HistoryPolicy.KEEP_ALL else "keep_last")


def free_bag_path(path: str) -> str:
    """path if it is new (or empty), else the first `<path>_<k>` that is."""
    candidate, k = path, 1
    while os.path.exists(candidate) and os.listdir(candidate):
        candidate, k = f"{path}_{k}", k + 1
    return candidate


def run_bags(path: str) -> list[str]:
    """The bags a recording to `path` has made, in order: path, then each `<path>_<k>` a
    restarted replay node recorded on into (free_bag_path's sequence)."""
    out, k = [], 1
    candidate = path
    while os.path.isdir(candidate):
        out.append(candidate)
        candidate, k = f"{path}_{k}", k + 1
    return out


def recorded_keys(paths: list[str]) -> tuple[set[tuple[str, int, int]], list[str]]:
    """The (source, incarnation, sequence) of every Episode the bags hold that can be read
    (a killed recording's intact prefix), and a note for each bag that is cut."""
    keys: set[tuple[str, int, int]] = set()
    notes = []
    for path in paths:
        damage: list = []
        try:
            for _topic, type_name, data, _time in read_messages(path, damage=damage):
                if type_name == EPISODE_TYPE:
                    msg = deserialize_message(data, Episode)
                    keys.add((msg.source, int(msg.incarnation), int(msg.sequence)))
        except BagError as err:  # no metadata yet: a recording killed as it started
            notes.append(str(err))
        notes += [d.describe(path) for d in damage]
    return keys, notes


class EpisodeRecorder:
    """A bag of one task's episodes, the TaskSpec first (so that a bag describes its own
    task: `python -m cdp_tools.bag export` keeps it): the replay node's recording, an
    import, evaluate's episodes. new_only: refuse a used path (BagError) rather than take
    the next free `<path>_<k>` (a restarted replay node's)."""

    def __init__(self, path: str, split_bytes: int, topic: str, task: TaskSpec | None = None,
                 task_topic: str = "", new_only: bool = False):
        self.path = path if new_only else free_bag_path(path)
        self.topic = topic
        # A kill -9 loses at most what came after the last flush (10 s, one chunk, an epoch).
        self.bag = BagWriter(self.path, split_bytes=split_bytes, chunk_bytes=CHUNK_BYTES)
        if task is not None:  # latched, as env nodes announce it: a player latches it too
            self.bag.add_topic(task_topic, TASK_TYPE, message_definition(TASK_TYPE),
                               qos_of(TASK_QOS))
            self.bag.write(task_topic, serialize_message(
                fill_task_msg(TaskSpecMsg(), task, "replay_node")))
        self.bag.add_topic(topic, EPISODE_TYPE, message_definition(EPISODE_TYPE),
                           qos_of(EPISODE_QOS))

        # A node's stop closes the bag while an executor thread may still be storing an
        # episode: writes, flushes and the close take turns, and nothing is written after
        # the end (a file with data after its end magic does not open).
        self.lock = threading.Lock()
        self.closed = False

    def write(self, msg) -> bool:
        """False once closed: the episode (a callback still running at the node's stop) is
        then in the replay node's episode log only, which its next start records from."""
        data = serialize_message(msg)
        with self.lock:
            if self.closed:
                return False
            self.bag.write(self.topic, data)
            return True

    def flush(self) -> None:
        with self.lock:
            if not self.closed:
                self.bag.flush()

    def close(self) -> None:
        with self.lock:
            if not self.closed:
                self.closed = True
                self.bag.close()

    def abandon(self) -> None:
        """Stop writing after a failed write (a full disk), without the close's writes: the
        file is left as its last complete write made it (cdp_core.bag.reindex mends it)."""
        with self.lock:
            self.closed = True
            for f in (self.bag._file,):
                if f is None:
                    continue
                try:
                    f.close()
                except OSError:  # its buffer could not be written either
                    pass


#: Source prefix of preloaded episodes' keys: never one of a run's env nodes, so a bag's
#: episodes and live ones cannot shadow each other, while a bag's own repeats are refused.
PRELOAD_SOURCE_PREFIX = "bag:"


@dataclass
class PreloadReport:
    """What a preload took from its bags."""

    taken: int = 0
    already_held: int = 0  # a restarted node that recovered them
    refused: collections.Counter = field(default_factory=collections.Counter)  # kind: n
    first_refusal: dict = field(default_factory=dict)  # kind: the first one's full reason
    cut: list[str] = field(default_factory=list)  # where a bag stopped, what was kept
    unreadable: list[str] = field(default_factory=list)

    def refuse(self, kind: str, reason: str) -> None:
        self.refused[kind] += 1
        self.first_refusal.setdefault(kind, reason)

    def summary(self, paths: list[str]) -> str:
        """One line: what was taken, and every kind of refusal with its count and the
        first of its kind in full (its numbers included)."""
        text = (f"preload: took {self.taken} episodes from {', '.join(paths)}, refused "
                f"{sum(self.refused.values())}")
        if self.refused:
            text += " (" + "; ".join(f"{n} x {kind}, first: {self.first_refusal[kind]}"
                                     for kind, n in self.refused.most_common()) + ")"
        if self.already_held:
            text += f", {self.already_held} already held (recovered after a restart)"
        return text


def preload_episodes(paths: list[str], admission: EpisodeAdmission, take,
                     tick=None) -> PreloadReport:
    """Every Episode of the bags, in recorded order, through `admission` (the rules of live
    episodes, any source allowed) and to take(episode, key); a repeat of an episode already
    held is skipped. A bag cut short (a killed recording) gives its intact prefix, every
    episode before the damage, and the report says where it stopped (`cut`). tick():
    called every 100 messages (a health beat: a long preload is not a hang)."""
    report = PreloadReport()
    seen = 0
    taken: set[tuple[str, int, int]] = set()  # a repeat within the bags is refused
    for path in paths:
        damage: list = []
        try:
            for _topic, type_name, data, _time in read_messages(path, damage=damage):
                seen += 1
                if tick is not None and seen % 100 == 0:
                    tick()
                if type_name != EPISODE_TYPE:
                    continue
                try:
                    msg = deserialize_message(data, Episode)
                except Exception as err:  # rclpy raises a bare error type for bad CDR
                    report.refuse("not a decodable Episode", f"{type(err).__name__}: {err}")
                    continue
                key = (PRELOAD_SOURCE_PREFIX + msg.source, int(msg.incarnation),
                       int(msg.sequence))
                if key not in taken and admission.holds(*key):
                    report.already_held += 1
                    continue
                try:
                    episode, _ = admission.admit(*key, any_source=True, **episode_fields(msg))
                except EpisodeRejected as err:
                    report.refuse(err.kind, str(err))
                    continue
                take(episode, key)
                taken.add(key)
                report.taken += 1
        except BagError as err:
            report.unreadable.append(str(err))
        if damage:
            report.cut.append(damage[0].describe(path) + "; the episodes before it are taken")
    return report
