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
        if fresh:
            self.drop_through(float("inf"))
        numbers = self.segment_numbers()
        self.segment = (numbers[-1] + 1) if numbers else 0
        self._open()

    def _open(self) -> None:
        # Unbuffered: a write that fails (a full disk) leaves nothing queued to land later,
        # so the segment can be cut back to whole records (append).
        self.file = open(self.segment_path(self.segment), "ab", buffering=0)
        self.key_file = open(self.keys_path(self.segment), "a")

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
        """key: the episode's (source, incarnation, sequence), if it has one."""
        parts = [np.int64(index).tobytes()]
        arrays = (episode.observations, episode.achieved_goals, episode.desired_goals,
                  episode.actions, episode.is_success)
        for values, (_, dtype) in zip(arrays, self.shapes):
            parts.append(np.ascontiguousarray(values, dtype=dtype).tobytes())
        record = b"".join(parts)
        start = os.fstat(self.file.fileno()).st_size
        try:
            view = memoryview(record)
            while view:  # a raw write may take part of the record
                view = view[self.file.write(view):]
        except OSError:
            try:  # a torn record would shift every later one: cut it off
                os.ftruncate(self.file.fileno(), start)
            except OSError:
                pass
            raise
        if key is not None:
            source, incarnation, sequence = key
            self.key_file.write(json.dumps([int(index), str(source), int(incarnation),
                                            int(sequence)]) + "\n")
            self.key_file.flush()

    def rotate(self) -> int:
        """Start a new segment; return the number of the last one that may now be dropped
        once a snapshot holding everything before this moment is in place."""
        self.close()
        previous = self.segment
        self.segment += 1
        self._open()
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
        over all segments (a torn last record is skipped)."""
        self.file.flush()
        out = []
        for n in self.segment_numbers():
            with open(self.segment_path(n), "rb") as f:
                data = f.read()
            whole = len(data) // self.record_size
            for r in range(whole):
                chunk = memoryview(data)[r * self.record_size:(r + 1) * self.record_size]
                index = int(np.frombuffer(chunk[:8], np.int64)[0])
                if index < after:
                    continue
                pos, arrays = 8, []
                for shape, dtype in self.shapes:
                    size = int(np.prod(shape)) * np.dtype(dtype).itemsize
                    arrays.append(np.frombuffer(chunk[pos:pos + size], dtype).reshape(shape).copy())
                    pos += size
                out.append((index, EpisodeArrays(*arrays)))
        # A record can be in two segments (re-logged by a recovery that crashed before the
        # next snapshot): keep one per index.
        unique = {index: episode for index, episode in out}
        return sorted(unique.items(), key=lambda item: item[0])

    def keys(self) -> list[tuple[int, str, int, int]]:
        """(index, source, incarnation, sequence) of every logged episode that has a key, over
        all segments; a torn last line is skipped."""
        self.key_file.flush()
        out = []
        for n in self.segment_numbers():
            try:
                with open(self.keys_path(n)) as f:
                    lines = f.read().splitlines()
            except FileNotFoundError:
                continue
            for line in lines:
                try:
                    index, source, incarnation, sequence = json.loads(line)
                except (ValueError, TypeError):
                    continue
                out.append((int(index), str(source), int(incarnation), int(sequence)))
        return out

    def close(self) -> None:
        self.file.close()
        self.key_file.close()
