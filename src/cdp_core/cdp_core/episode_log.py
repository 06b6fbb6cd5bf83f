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
"""
from __future__ import annotations

import glob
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
            for n in self.segment_numbers():
                os.remove(self.segment_path(n))
        numbers = self.segment_numbers()
        self.segment = (numbers[-1] + 1) if numbers else 0
        self.file = open(self.segment_path(self.segment), "ab")

    def segment_path(self, n: int) -> str:
        return f"{self.path}.{n}"

    def segment_numbers(self) -> list[int]:
        found = []
        for name in glob.glob(glob.escape(self.path) + ".*"):
            suffix = name.rsplit(".", 1)[1]
            if suffix.isdigit():
                found.append(int(suffix))
        return sorted(found)

    def append(self, index: int, episode: EpisodeArrays) -> None:
        parts = [np.int64(index).tobytes()]
        arrays = (episode.observations, episode.achieved_goals, episode.desired_goals,
                  episode.actions, episode.is_success)
        for values, (_, dtype) in zip(arrays, self.shapes):
            parts.append(np.ascontiguousarray(values, dtype=dtype).tobytes())
        self.file.write(b"".join(parts))
        self.file.flush()

    def rotate(self) -> int:
        """Start a new segment; return the number of the last one that may now be dropped
        once a snapshot holding everything before this moment is in place."""
        self.file.close()
        previous = self.segment
        self.segment += 1
        self.file = open(self.segment_path(self.segment), "ab")
        return previous

    def drop_through(self, last: int) -> None:
        """Delete the segments up to `last` (their episodes are in a snapshot now)."""
        for n in self.segment_numbers():
            if n <= last:
                os.remove(self.segment_path(n))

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

    def close(self) -> None:
        self.file.close()
