"""A run's identity and the authentication of its messages (no ROS import).

Nothing on a DDS domain is authenticated (the Fast DDS wheels here ship no security plugins),
and rclpy's message info carries no publisher gid, so a subscriber cannot tell who sent a
message. A run therefore creates a secret key at its start (RUN_DIR/run.key, readable by its
owner only; copied to another host like a cluster token) and every message between its nodes
carries an HMAC-SHA256 tag over its content made with that key. A node refuses a message
whose tag does not verify: a forger on the domain cannot make one without the key.

The run's id is a hash of its key (it reveals nothing of the key) and names the ROS namespace
of all the run's nodes, topics and services, so a second run on the same domain never
reaches this run's subscriptions or services at all; the id in each message tells a message
of another run apart from a forged one in the log.

A tag covers every field of the message but the tag itself, encoded by the field's ROS type,
so that it is the value the receiver sees (a float32 field is hashed as float32).
"""
from __future__ import annotations

import array
import hashlib
import hmac
import os
import secrets
import stat
import struct
from typing import Iterable

import numpy as np

KEY_BYTES = 32
TAG_BYTES = 32
KEY_FILE = "run.key"


class RunKeyError(ValueError):
    """A run key file that cannot be used (missing, malformed, readable by others)."""


def new_run_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def write_run_key(path: str, key: bytes) -> None:
    """Create the key file, readable and writable by its owner only (O_EXCL: never
    overwrites a run's key)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")


def load_run_key(path: str) -> bytes:
    """The key in a run key file; RunKeyError with the reason when it cannot be used."""
    try:
        mode = os.stat(path).st_mode
        with open(path) as f:
            text = f.read().strip()
    except OSError as err:
        raise RunKeyError(f"cannot read the run key {path}: {err.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise RunKeyError(f"the run key {path} is readable by others (mode "
                        f"{stat.S_IMODE(mode):o}): chmod 600 it")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise RunKeyError(f"the run key {path} is not {KEY_BYTES} bytes in hex")
    return key


def ensure_run_key(run_dir: str) -> bytes:
    """The run's key: the one in RUN_DIR/run.key (a resumed run, or a host given the key of
    a multi-host run), else a new one written there."""
    path = os.path.join(run_dir, KEY_FILE)
    if not os.path.exists(path):
        try:
            write_run_key(path, new_run_key())
        except FileExistsError:  # another host's start wrote it first: use that one
            pass
    return load_run_key(path)


def run_id_of(key: bytes) -> str:
    return hashlib.sha256(b"cdp run id\0" + key).hexdigest()[:16]


def namespace_of(key: bytes) -> str:
    """The ROS namespace of a run's nodes, topics and services."""
    return f"/cdp_{run_id_of(key)}"


# ROS field types hashed as fixed-width numbers (the receiver sees the wire value).
_SCALAR_FORMATS = {
    "boolean": "?", "octet": "B", "uint8": "B", "int8": "b", "uint16": "H", "int16": "h",
    "uint32": "I", "int32": "i", "uint64": "Q", "int64": "q", "float": "f", "double": "d",
    "char": "B", "byte": "B",
}
_ARRAY_DTYPES = {
    "boolean": np.bool_, "octet": np.uint8, "uint8": np.uint8, "int8": np.int8,
    "uint16": np.uint16, "int16": np.int16, "uint32": np.uint32, "int32": np.int32,
    "uint64": np.uint64, "int64": np.int64, "float": np.float32, "double": np.float64,
}


def _element_type(ros_type: str) -> str:
    """'sequence<float>' -> 'float', 'float[32]' -> 'float', 'uint8' -> 'uint8'."""
    if ros_type.startswith("sequence<"):
        return ros_type[len("sequence<"):].split(",")[0].rstrip(">")
    return ros_type.split("[")[0]


def _is_array(ros_type: str) -> bool:
    return ros_type.startswith("sequence<") or ros_type.endswith("]")


def field_parts(ros_type: str, value) -> tuple[bytes, object]:
    """One field's canonical form: its length (8 bytes) and its little-endian wire-typed
    content, as a buffer: an array field already in its wire type (rclpy's array.array,
    a contiguous numpy array) is hashed in place, not copied (a policy's weights, a batch)."""
    element = _element_type(ros_type)
    if element == "string" and not _is_array(ros_type):
        data = str(value).encode("utf-8")
    elif element == "string":  # each string with its length first: no two lists alike
        data = b"".join(struct.pack("<Q", len(b)) + b
                        for b in (str(v).encode("utf-8") for v in value))
    elif _is_array(ros_type):
        dtype = _ARRAY_DTYPES.get(element)
        if dtype is None:
            raise TypeError(f"cannot authenticate a field of type {ros_type}")
        if isinstance(value, array.array):
            arr = np.frombuffer(value, dtype=value.typecode) if len(value) else np.zeros(0, dtype)
        elif isinstance(value, (bytes, bytearray, memoryview)):
            arr = np.frombuffer(value, np.uint8)
        else:
            arr = np.asarray(value)
        wire = np.dtype(dtype).newbyteorder("<")
        if arr.dtype != wire or not arr.flags.c_contiguous:
            arr = np.ascontiguousarray(arr, dtype=wire)
        data = memoryview(arr).cast("B")
    else:
        fmt = _SCALAR_FORMATS.get(element)
        if fmt is None:
            raise TypeError(f"cannot authenticate a field of type {ros_type}")
        data = struct.pack("<" + fmt, value)
    return struct.pack("<Q", len(data)), data


def encode_field(ros_type: str, value) -> bytes:
    """field_parts as one bytes object."""
    length, data = field_parts(ros_type, value)
    return length + bytes(data)


class RunAuth:
    """Tags and checks the messages of one run. `fields` is [(name, ros_type, value)] in
    the message's field order, without the run_id and auth fields; `context` binds a tag to
    something outside the message (a response to its request's tag)."""

    def __init__(self, key: bytes):
        self.key = key
        self.run_id = run_id_of(key)

    def tag(self, kind: str, fields: Iterable[tuple[str, str, object]],
            context: bytes = b"") -> bytes:
        mac = hmac.new(self.key, digestmod=hashlib.sha256)
        mac.update(kind.encode() + b"\0" + self.run_id.encode() + b"\0")
        mac.update(struct.pack("<Q", len(context)) + bytes(context))
        for name, ros_type, value in fields:
            length, data = field_parts(ros_type, value)
            mac.update(name.encode() + b"\0" + length)
            mac.update(data)
        return mac.digest()

    def problem(self, kind: str, run_id: str, tag, fields, context: bytes = b"") -> str:
        """Why a message is not this run's ('' when its tag verifies)."""
        if run_id != self.run_id:
            return (f"from another run (run id {run_id!r}, this run's is {self.run_id})"
                    if run_id else "not authenticated (no run id: a process outside the run)")
        tag = bytes(tag)
        if len(tag) != TAG_BYTES:
            return f"not authenticated (a {len(tag)}-byte tag, not {TAG_BYTES})"
        if not hmac.compare_digest(tag, self.tag(kind, fields, context)):
            return ("forged or altered (its tag does not verify with this run's key: sent by "
                    "a process without the key, or changed on the way)")
        return ""
