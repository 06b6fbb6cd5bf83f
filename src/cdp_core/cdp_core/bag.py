"""rosbag2 directories with MCAP storage, written from serialized (CDR) messages (no ROS).

A bag is a folder: `metadata.yaml` (rosbag2's layout, so that `ros2 bag info` and any rosbag2
reader open it) and one or more `<name>_<i>.mcap` files, each a new one once the last passed
`split_bytes`. Every message's schema is its .msg text (encoding ros2msg) and its data the
CDR bytes rclpy serialized, so any MCAP or rosbag2 reader decodes it without this project.

Chunks are zstd-compressed (1 MB by default) and written out at least every flush_s seconds
and at each flush(). A writer killed mid-file leaves a file without its summary (and loses
what came after its last flush) and metadata.yaml with the counts of the last flush; every
message of its complete chunks can still be read (read_messages with `damage`, or
readable_counts), and `reindex` rewrites the files and metadata from what they hold
(`ros2 bag reindex BAG`).
"""
from __future__ import annotations

import os
import struct
import time
from dataclasses import dataclass, field

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from zstandard import ZstdError

# What reading a cut or corrupted MCAP file raises (found by cutting and flipping bytes of
# a recorded file at hundreds of offsets): the reader's own errors, bad lengths, bad zstd
# frames, bad UTF-8 in names.
DAMAGED = (McapError, ValueError, EOFError, AssertionError, struct.error, ZstdError)

METADATA = "metadata.yaml"
ROSBAG2_VERSION = 8  # Jazzy's rosbag2 writes 8 and reads every earlier one


class BagError(ValueError):
    """A path that is not a readable bag of ours; the message says why."""


@dataclass
class TopicCount:
    name: str
    type: str
    count: int = 0
    qos: str = ""
    """offered_qos_profiles: the QoS its publishers offered, as rosbag2 keeps it (a YAML
    list in a string; qos_yaml), so that a player offers the same ('' when unknown)."""


_QOS_NAMES = {  # rmw's numbering, as rosbag2 writes it, and the names
    "history": {1: "keep_last", 2: "keep_all"},
    "reliability": {1: "reliable", 2: "best_effort"},
    "durability": {1: "transient_local", 2: "volatile"},
}


def qos_yaml(reliability: str, durability: str, depth: int, history: str = "keep_last") -> str:
    """One offered QoS profile in rosbag2's offered_qos_profiles form (a YAML list, as a
    string; policy values as rmw numbers)."""
    number = {kind: {name: n for n, name in names.items()} for kind, names in _QOS_NAMES.items()}
    unset = {"sec": 0, "nsec": 0}  # rmw's "not set": no deadline, lifespan or lease
    return yaml.safe_dump([{"history": number["history"][history], "depth": int(depth),
                            "reliability": number["reliability"][reliability],
                            "durability": number["durability"][durability],
                            "deadline": unset, "lifespan": unset,
                            "liveliness": 1,  # automatic
                            "liveliness_lease_duration": unset,
                            "avoid_ros_namespace_conventions": False}],
                          sort_keys=False)


def parse_qos(text: str) -> dict | None:
    """The first profile of an offered_qos_profiles string as {'history', 'depth',
    'reliability', 'durability'} with names ('keep_last', 'reliable', ...); None when there
    is none or it cannot be read. Numbers and names are both understood."""
    try:
        profiles = yaml.safe_load(text) if text else None
    except yaml.YAMLError:
        return None
    if not isinstance(profiles, list) or not profiles or not isinstance(profiles[0], dict):
        return None
    first, out = profiles[0], {}
    for kind, names in _QOS_NAMES.items():
        value = first.get(kind)
        value = names.get(value, value) if isinstance(value, int) else str(value or "").lower()
        out[kind] = value if value in names.values() else None
    try:
        out["depth"] = int(first.get("depth", 0))
    except (TypeError, ValueError):
        out["depth"] = 0
    return out


@dataclass
class FileInfo:
    path: str
    start_ns: int = 0
    end_ns: int = 0
    count: int = 0


@dataclass
class BagInfo:
    """What metadata.yaml says of a bag."""

    topics: dict[str, TopicCount] = field(default_factory=dict)
    files: list[FileInfo] = field(default_factory=list)

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    @property
    def start_ns(self) -> int:
        starts = [f.start_ns for f in self.files if f.count]
        return min(starts) if starts else 0

    @property
    def end_ns(self) -> int:
        return max((f.end_ns for f in self.files if f.count), default=0)

    def as_yaml(self) -> dict:
        start = self.start_ns
        return {"rosbag2_bagfile_information": {
            "version": ROSBAG2_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": max(0, self.end_ns - start)},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.message_count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t.name, "type": t.type,
                                    "serialization_format": "cdr",
                                    "offered_qos_profiles": t.qos, "type_description_hash": ""},
                 "message_count": t.count} for t in self.topics.values()],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [f.path for f in self.files],
            "files": [{"path": f.path,
                       "starting_time": {"nanoseconds_since_epoch": f.start_ns},
                       "duration": {"nanoseconds": max(0, f.end_ns - f.start_ns)},
                       "message_count": f.count} for f in self.files],
            "custom_data": {},
            "ros_distro": "jazzy",
        }}


def write_metadata(path: str, info: BagInfo) -> None:
    """metadata.yaml, replaced whole; a failed write (a full disk) leaves the old one and
    no temporary file."""
    tmp = os.path.join(path, METADATA + ".tmp")
    try:
        with open(tmp, "w") as f:
            yaml.safe_dump(info.as_yaml(), f, sort_keys=False)
        os.replace(tmp, os.path.join(path, METADATA))
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise


def read_metadata(path: str) -> BagInfo:
    """BagError with the reason if `path` holds no readable rosbag2 metadata."""
    meta_path = os.path.join(path, METADATA)
    try:
        with open(meta_path) as f:
            doc = yaml.safe_load(f)
        body = doc["rosbag2_bagfile_information"]
        info = BagInfo()
        for entry in body["topics_with_message_count"]:
            t = entry["topic_metadata"]
            info.topics[t["name"]] = TopicCount(t["name"], t["type"], int(entry["message_count"]),
                                                str(t.get("offered_qos_profiles") or ""))
        for f in body.get("files") or [{"path": p} for p in body["relative_file_paths"]]:
            start = int(f.get("starting_time", {}).get("nanoseconds_since_epoch", 0))
            info.files.append(FileInfo(f["path"], start,
                                       start + int(f.get("duration", {}).get("nanoseconds", 0)),
                                       int(f.get("message_count", 0))))
        return info
    except OSError as err:
        raise BagError(f"{path} is not a bag: cannot read {meta_path} ({err.strerror})") from None
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as err:
        raise BagError(f"{path} is not a bag: {meta_path} is not rosbag2 metadata ({err!r})") from None


SPLIT_BYTES = 256 << 20
"""Default size at which a bag's writer starts its next .mcap file."""


class BagWriter:
    """Appends serialized messages to a new bag folder (it must not exist, or be empty)."""

    def __init__(self, path: str, split_bytes: int = SPLIT_BYTES, chunk_bytes: int = 1 << 20,
                 flush_s: float = 10.0):
        if os.path.exists(path) and os.listdir(path):
            raise BagError(f"{path} exists and is not empty: a bag is never appended to")
        os.makedirs(path, exist_ok=True)
        self.path, self.split_bytes, self.chunk_bytes = path, split_bytes, chunk_bytes
        self.flush_s, self._flushed = flush_s, time.monotonic()
        self.name = os.path.basename(os.path.normpath(path))
        self.info = BagInfo()
        self.schemas: dict[str, tuple[str, bytes]] = {}  # topic -> (type, .msg text)
        self._file = self._writer = None
        self._channels: dict[str, int] = {}
        self._open_file()

    def add_topic(self, topic: str, type_name: str, definition: str, qos: str = "") -> None:
        """A topic and its type (e.g. cdp_msgs/msg/Episode) with its .msg text, and the QoS
        its publishers offered (qos_yaml), which a player offers again."""
        self.schemas[topic] = (type_name, definition.encode(), qos)
        self.info.topics.setdefault(topic, TopicCount(topic, type_name, qos=qos))

    def write(self, topic: str, data: bytes, time_ns: int | None = None) -> None:
        time_ns = time.time_ns() if time_ns is None else int(time_ns)
        if self._file.tell() >= self.split_bytes:
            self._close_file()
            self._open_file()
        channel = self._channels.get(topic)
        if channel is None:
            type_name, definition, qos = self.schemas[topic]
            schema = self._writer.register_schema(type_name, "ros2msg", definition)
            channel = self._channels[topic] = self._writer.register_channel(
                topic, "cdr", schema, metadata={"offered_qos_profiles": qos})  # MCAP's ros2 profile
        current = self.info.files[-1]
        self._writer.add_message(channel, log_time=time_ns, data=bytes(data),
                                 publish_time=time_ns, sequence=current.count)
        if not current.count:
            current.start_ns = time_ns
        current.end_ns = max(current.end_ns, time_ns)
        current.count += 1
        self.info.topics[topic].count += 1
        if time.monotonic() - self._flushed > self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Write out the chunk in progress and metadata.yaml: a kill after this loses only
        what comes later (flush_s at most, or one chunk)."""
        self._writer.flush()
        self._file.flush()
        self.flush_metadata()
        self._flushed = time.monotonic()

    def flush_metadata(self) -> None:
        """metadata.yaml with the counts so far (what a kill leaves, with the files)."""
        write_metadata(self.path, self.info)

    def close(self) -> None:
        if self._writer is not None:
            self._close_file()
        self.flush_metadata()

    def _open_file(self) -> None:
        name = f"{self.name}_{len(self.info.files)}.mcap"
        self._file = open(os.path.join(self.path, name), "wb")
        self._writer = Writer(self._file, chunk_size=self.chunk_bytes,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="cdp_core.bag")
        self._channels = {}
        self.info.files.append(FileInfo(name))
        self.flush_metadata()

    def _close_file(self) -> None:
        self._writer.finish()
        self._file.close()
        self._writer = self._file = None


MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class Damage:
    """Where reading a bag stopped: the file, the messages read from it before the damage,
    the messages read from the bag in all, and why."""

    file: str
    read_in_file: int = 0
    read_in_bag: int = 0
    reason: str = ""

    def describe(self, bag: str) -> str:
        return (f"{bag} is cut: {self.file} ends in the middle ({self.reason}); "
                f"{self.read_in_bag} messages before it are intact. `ros2 bag reindex {bag}` "
                "rewrites the bag with what it holds")


def is_complete(file_path: str) -> bool:
    """Whether an MCAP file ends as a finished writer leaves it (its closing magic); a
    killed writer's file does not."""
    try:
        with open(file_path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 2 * len(MCAP_MAGIC):
                return False
            f.seek(-len(MCAP_MAGIC), os.SEEK_END)
            return f.read() == MCAP_MAGIC
    except OSError:
        return False


def _stream(file_path: str, topics):
    """(topic, type name, data, log time) of a file's messages in file order, read record
    by record, so that a file cut short yields every message of its complete chunks before
    the reader meets the damage (which it raises)."""
    schemas, channels = {}, {}
    with open(file_path, "rb") as f:
        for record in StreamReader(f, skip_magic=False, validate_crcs=True).records:
            kind = type(record).__name__
            if kind == "Schema":
                schemas[record.id] = record.name
            elif kind == "Channel":
                channels[record.id] = (record.topic, record.schema_id)
            elif kind == "Message":
                topic, schema_id = channels[record.channel_id]
                if topics is None or topic in topics:
                    yield topic, schemas.get(schema_id, ""), record.data, record.log_time


def read_messages(path: str, topics=None, damage: list | None = None):
    """(topic, type name, CDR bytes, log time ns) of every message, file by file in order.

    A file that cannot be read to its end (a killed recording's last file, a damaged one):
    with `damage` (a list), every message before the damage is yielded, a Damage appended
    to the list, and reading stops there: the bag's intact prefix. Without it, BagError
    saying where the bag is cut and how to mend it."""
    info = read_metadata(path)
    wanted = set(topics) if topics else None
    read = 0
    for entry in info.files:
        file_path = os.path.join(path, entry.path)
        in_file = 0
        try:
            for message in _stream(file_path, wanted):
                in_file += 1
                read += 1
                yield message
        except OSError as err:
            problem = Damage(entry.path, in_file, read, f"cannot read it: {err.strerror}")
        except DAMAGED as err:
            problem = Damage(entry.path, in_file, read, f"{type(err).__name__}: {err}")
        else:
            continue
        if damage is None:
            raise BagError(problem.describe(path))
        damage.append(problem)
        return


def readable_counts(path: str) -> tuple[dict[str, int], Damage | None]:
    """Messages per topic that can be read from the bag, and where it is cut (None when
    whole): metadata.yaml's counts for files that end whole, a read of the others."""
    info = read_metadata(path)
    if all(is_complete(os.path.join(path, f.path)) for f in info.files):
        return {t.name: t.count for t in info.topics.values()}, None
    counts = {t: 0 for t in info.topics}
    damage: list[Damage] = []
    for topic, *_ in read_messages(path, damage=damage):
        counts[topic] = counts.get(topic, 0) + 1
    return counts, damage[0] if damage else None


def reindex(path: str) -> BagInfo:
    """Rewrite every file of a bag from what it holds (a killed writer's last file has no
    summary; its messages up to the last complete chunk are kept) and rebuild metadata.yaml."""
    try:
        names = sorted((n for n in os.listdir(path) if n.endswith(".mcap")),
                       key=lambda n: (len(n), n))
    except OSError as err:
        raise BagError(f"{path} is not a bag folder: {err.strerror}") from None
    if not names:
        raise BagError(f"{path} holds no .mcap file")
    info = BagInfo()
    for name in names:
        file_path = os.path.join(path, name)
        messages, schemas, channels = [], {}, {}
        with open(file_path, "rb") as f:
            try:
                for record in StreamReader(f, skip_magic=False, validate_crcs=True).records:
                    kind = type(record).__name__
                    if kind == "Schema":
                        schemas[record.id] = record
                    elif kind == "Channel":
                        channels[record.id] = record
                    elif kind == "Message":
                        messages.append(record)
            except DAMAGED:
                pass  # the cut end of a killed writer's file: keep what came before
        tmp = file_path + ".reindex"
        try:
            _rewrite(tmp, messages, schemas, channels, info, name)
        except BaseException:  # a full disk: the file stays as it was, no temporary left
            try:
                os.remove(tmp)
            except OSError:
                pass
            raise
        os.replace(tmp, file_path)
    write_metadata(path, info)
    return info


def _rewrite(tmp: str, messages, schemas, channels, info: BagInfo, name: str) -> None:
    """One file of reindex: its messages into a new MCAP file at tmp, counted into info."""
    with open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="cdp_core.bag")
        ids: dict[int, int] = {}
        entry = FileInfo(name)
        for message in messages:
            channel = channels[message.channel_id]
            if message.channel_id not in ids:
                schema = schemas[channel.schema_id]
                sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[message.channel_id] = writer.register_channel(
                    channel.topic, channel.message_encoding, sid, metadata=channel.metadata)
                info.topics.setdefault(channel.topic, TopicCount(
                    channel.topic, schema.name,
                    qos=(channel.metadata or {}).get("offered_qos_profiles", "")))
            writer.add_message(ids[message.channel_id], log_time=message.log_time,
                               data=message.data, publish_time=message.publish_time,
                               sequence=message.sequence)
            entry.start_ns = message.log_time if not entry.count else min(
                entry.start_ns, message.log_time)
            entry.end_ns = max(entry.end_ns, message.log_time)
            entry.count += 1
            info.topics[channel.topic].count += 1
        writer.finish()
    info.files.append(entry)
