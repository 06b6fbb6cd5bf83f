"""An append-only log of the episodes a replay memory stored since its last snapshot, so that
a replay node killed at any moment restarts with every episode it had accepted: the epoch
snapshot (replay.npz) plus the log's records after it.

The log is a series of segment files PATH.<n>. Each record is one episode, fixed-size for
the task: its store index (the memory's stored_total before it), then observations,
achieved goals, desired goals and actions as float32, then is_success as bytes. Records are
written and flushed as the episode is stored (a killed process loses nothing the OS has;
a record cut short by a crash mid-write is ignored on reading). A snapshot starts a new
segment at the moment it copies the buffer; once the snapshot file is in place, the older
segments are deleted.

Beside each segment, PATH.<n>.keys holds a JSON line per record: its store index and the
episode's identity (source, incarnation, sequence), from which a restarted replay node
rebuilds its duplicate filter. A key line is written after its record, so a crash between
the two can at worst let one resend of that episode in, never refuse an episode as seen
that was not stored.

A write that fails (a full disk) is cut back to whole records and kept in memory (`pending`):
each later append writes the kept records first, in order, so the log is complete again as
soon as there is room. A segment's files are made at its first record, and an empty one
is removed (at close and at the next start): no empty segment is left.
"""
from __future__ import annotations

import glob
import json
import os

import numpy as np

from .episode import EpisodeArrays
from .spec import EpisodeSpec


class EpisodeLog:
    def __init__(self, path: str, spec: EpisodeSpec, fresh: bool = False):
        """fresh: drop the segments an earlier run left (nothing of it is to be replayed)."""
        self.path = path
        self.spec = spec
        T = spec.horizon
        self.shapes = [((T + 1, spec.obs_dim), np.float32), ((T + 1, spec.goal_dim), np.float32),
                       ((T, spec.goal_dim), np.float32), ((T, spec.action_dim), np.float32),
                       ((T,), np.bool_)]
        self.record_size = 8 + sum(int(np.prod(s)) * np.dtype(d).itemsize for s, d in self.shapes)
        os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
        self.file = self.key_file = None
        if fresh:
            self.drop_through(float("inf"))
        self.remove_empty()
        numbers = self.segment_numbers()
        self.segment = (numbers[-1] + 1) if numbers else 0
        # (index, record bytes, key line bytes) not yet written: a full disk refused them.
        self.pending: list[tuple[int, bytes, bytes]] = []

    def _open(self) -> None:
        # Unbuffered: a write that fails (a full disk) leaves nothing queued to land later,
        # so the segment can be cut back to whole records (append).
        if self.file is None:
            self.file = open(self.segment_path(self.segment), "ab", buffering=0)
        if self.key_file is None:
            self.key_file = open(self.keys_path(self.segment), "ab", buffering=0)

    def remove_empty(self) -> None:
        """Delete the segments that hold no record (with their empty key files)."""
        for n in self.segment_numbers():
            if self.file is not None and n == self.segment:
                continue
            try:
                if os.path.getsize(self.segment_path(n)) == 0:
                    os.remove(self.segment_path(n))
                    if os.path.exists(self.keys_path(n)):
                        os.remove(self.keys_path(n))
            except OSError:
                pass

    def segment_path(self, n: int) -> str:
        return f"{self.path}.{n}"

    def keys_path(self, n: int) -> str:
        return f"{self.path}.{n}.keys"

    def segment_numbers(self) -> list[int]:
        found = []
        for name in glob.glob(glob.escape(self.path) + ".*"):
            suffix = name.rsplit(".", 1)[1]
            if suffix.isdigit():
                found.append(int(suffix))
        return sorted(found)

    def append(self, index: int, episode: EpisodeArrays,
               key: tuple[str, int, int] | None = None) -> None:
        """key: the episode's (source, incarnation, sequence), if it has one. OSError when
        the disk refuses the record (or an earlier kept one): it is kept in `pending` and
        written before the next one."""
        parts = [np.int64(index).tobytes()]
        arrays = (episode.observations, episode.achieved_goals, episode.desired_goals,
                  episode.actions, episode.is_success)
        for values, (_, dtype) in zip(arrays, self.shapes):
            parts.append(np.ascontiguousarray(values, dtype=dtype).tobytes())
        key_line = b""
        if key is not None:
            source, incarnation, sequence = key
            key_line = (json.dumps([int(index), str(source), int(incarnation), int(sequence)])
                        + "\n").encode()
        self.pending.append((int(index), b"".join(parts), key_line))
        self.write_pending()

    def write_pending(self) -> None:
        """Write the kept records, oldest first; OSError (the rest kept) when one fails."""
        while self.pending:
            index, record, key_line = self.pending[0]
            self._open()
            if record:
                write_whole(self.file, record)
                # The record is in: only its key line is left to write.
                self.pending[0] = (index, b"", key_line)
            if key_line:
                write_whole(self.key_file, key_line)
            self.pending.pop(0)

    def rotate(self) -> int:
        """Start a new segment; return the number of the last one that may now be dropped
        once a snapshot holding everything before this moment is in place."""
        self.close()
        previous = self.segment
        self.segment += 1
        return previous

    def drop_through(self, last: int) -> None:
        """Delete the segments up to `last` (their episodes are in a snapshot now)."""
        for n in self.segment_numbers():
            if n <= last:
                os.remove(self.segment_path(n))
                if os.path.exists(self.keys_path(n)):
                    os.remove(self.keys_path(n))

    def records(self, after: int = 0):
        """(index, EpisodeArrays) of every whole record with index >= `after`, oldest first,
        over all segments (a torn last record is skipped), then those still kept in memory."""
        out = []
        for n in self.segment_numbers():
            with open(self.segment_path(n), "rb") as f:
                data = f.read()
            whole = len(data) // self.record_size
            for r in range(whole):
                chunk = memoryview(data)[r * self.record_size:(r + 1) * self.record_size]
                index = int(np.frombuffer(chunk[:8], np.int64)[0])
                if index >= after:
                    out.append((index, self.decode(chunk)))
        for index, record, _ in self.pending:
            if record and index >= after:
                out.append((index, self.decode(memoryview(record))))
        # A record can be in two segments (re-logged by a recovery that crashed before the
        # next snapshot): keep one per index.
        unique = {index: episode for index, episode in out}
        return sorted(unique.items(), key=lambda item: item[0])

    def decode(self, chunk: memoryview) -> EpisodeArrays:
        pos, arrays = 8, []
        for shape, dtype in self.shapes:
            size = int(np.prod(shape)) * np.dtype(dtype).itemsize
            arrays.append(np.frombuffer(chunk[pos:pos + size], dtype).reshape(shape).copy())
            pos += size
        return EpisodeArrays(*arrays)

    def keys(self) -> list[tuple[int, str, int, int]]:
        """(index, source, incarnation, sequence) of every logged episode that has a key, over
        all segments, then those kept in memory; a torn last line is skipped."""
        lines = []
        for n in self.segment_numbers():
            try:
                with open(self.keys_path(n)) as f:
                    lines += f.read().splitlines()
            except FileNotFoundError:
                continue
        lines += [key_line.decode() for _, _, key_line in self.pending if key_line]
        out = []
        for line in lines:
            try:
                index, source, incarnation, sequence = json.loads(line)
            except (ValueError, TypeError):
                continue
            out.append((int(index), str(source), int(incarnation), int(sequence)))
        return out

    def close(self) -> None:
        """Close the segment's files (removed when they hold nothing)."""
        for f in (self.file, self.key_file):
            if f is not None:
                f.close()
        self.file = self.key_file = None
        self.remove_empty()


def write_whole(f, data: bytes) -> None:
    """All of data to the end of an unbuffered file, or nothing: a failed write is cut off
    (a torn record would shift every later one) and its OSError raised."""
    start = os.fstat(f.fileno()).st_size
    try:
        view = memoryview(data)
        while view:  # a raw write may take part of the record
            view = view[f.write(view):]
    except OSError:
        try:
            os.ftruncate(f.fileno(), start)
        except OSError:
            pass
        raise
