"""The replay node's episodes: admitted by the run's rules, stored in the replay memory with
its episode log and epoch snapshots, recorded to a bag when asked, and counted across the
node's restarts (the snapshot keeps the counts, the episode log what came after it)."""
from __future__ import annotations

import os
import shutil
import threading
import time

from cdp_core.config import ReplayConfig, ReplayNodeConfig, SharedConfig
from cdp_core.episode import EpisodeAdmission
from cdp_core.episode_log import EpisodeLog
from cdp_core.replay import ReplayMemory, RequestRefused, recover_with_filter
from cdp_core.source_health import SourceHealth
from cdp_core.bag import BagError, reindex
from cdp_core.training import has_room, is_disk_full
from cdp_msgs.msg import Episode
from cdp_bridge.bag import (PRELOAD_SOURCE_PREFIX, EpisodeRecorder, free_bag_path,
                            preload_episodes, recorded_keys, run_bags)
from cdp_bridge.convert import fill_episode_msg


class RecordingBehind(Exception):
    """The recording is stopped (a full disk): the episode log must keep its segments."""


class EpisodeStore:
    """log: the node's logger; beat(): its health beat (long loads are not hangs);
    topics: the resolved (episodes, task_spec) topic names a recording files them under."""

    def __init__(self, node_config: ReplayNodeConfig, config: ReplayConfig,
                 shared: SharedConfig, method_settings, task, senders, auth, log, beat,
                 topics: tuple[str, str]):
        self.spec = task.episode
        self.auth, self.log, self.beat = auth, log, beat
        self.checkpoint_path = node_config.checkpoint_path
        self.max_epoch = node_config.max_epoch
        self.refitting_since: float | None = None  # monotonic time of the refit in progress
        self.memory = ReplayMemory(self.spec, task.success, config, method_settings, shared)
        if self.checkpoint_path:
            # A fresh run replays nothing of an earlier one.
            self.memory.attach_log(EpisodeLog(self.checkpoint_path + ".episodes", self.spec,
                                              fresh=not node_config.resume))
        self.admission = EpisodeAdmission(
            self.spec, senders, SourceHealth(self.spec, shared.outlier_threshold, log.warn))
        self.recorder = None
        self.record_path = node_config.record_path
        self.record_args = (node_config.record_split_mb << 20, topics[0], task, topics[1])
        # Why the recording is stopped (None while it records), the bag it was cut in, and
        # when to look for room again: it resumes into a new bag (RECORD_RETRY_S).
        self.recording_fault: str | None = None
        self.cut_bag: str | None = None
        self.next_record_try = 0.0
        # Why the episode log or the snapshot is behind (None while written).
        self.log_fault: str | None = None
        self.snapshot_fault: str | None = None
        if node_config.record_path:
            self.recorder = EpisodeRecorder(node_config.record_path, *self.record_args)
            log.info(f"recording accepted episodes to {self.recorder.path}")
        # Counted over the whole run, across restarts: accepted + preloaded = every episode
        # ever stored.
        self.accepted = 0
        self.preloaded = 0
        self.rejected = 0
        self.rejected_requests = 0
        if node_config.resume:
            self.restore()
            if self.recorder is not None and self.memory.log is not None:
                self.record_restored(node_config.record_path)

    def store(self, msg: Episode, episode) -> None:
        """An admitted episode into the memory (and its log and the recording)."""
        try:
            self.memory.add_episode(episode, (msg.source, msg.incarnation, msg.sequence),
                                    on_stored=lambda: self.record(msg))
        except OSError as err:  # stored and served; its log record is kept in memory
            if self.log_fault is None:
                self.log.error(f"episode {msg.sequence} from {msg.source!r} stored, but the "
                               f"episode log could not be written: {err}; its records are "
                               "kept and written, in order, once there is room")
            self.log_fault = str(err)
        else:
            if self.log_fault is not None:
                self.log.info("the episode log is written again: every record it held back "
                              "is on disk")
            self.log_fault = None
        self.accepted += 1

    def write_faults(self) -> list[str]:
        """Each write that fails now, as "what: why" (the health report's write_fault)."""
        faults = []
        log = self.memory.log
        if self.log_fault is not None and log is not None and log.pending:
            faults.append(f"episode log: {len(log.pending)} records held in memory "
                          f"({self.log_fault})")
        if self.recording_fault is not None:
            faults.append(f"recording: stopped ({self.recording_fault})")
        if self.snapshot_fault is not None:
            faults.append(f"replay snapshot: not written ({self.snapshot_fault})")
        return faults

    def counts(self) -> dict:
        """The store's figures, named as ReplayStats' fields (and the health report's)."""
        held = self.memory.occupancy()
        return {"stored_episodes": held.episodes, "stored_transitions": held.transitions,
                "capacity_transitions": held.capacity_episodes * self.spec.horizon,
                "accepted_episodes": self.accepted, "preloaded_episodes": self.preloaded,
                "rejected_episodes": self.rejected, "rejected_requests": self.rejected_requests,
                "batches_served": held.batches_served}

    def doing(self) -> str:
        """What the store is doing, for the health report."""
        since = self.refitting_since
        if since is not None:
            return f"refitting the density model ({time.monotonic() - since:.0f} s)"
        stored = self.memory.occupancy().episodes
        return f"serving {stored} episodes" if stored else "waiting for episodes"

    def refit(self, epoch: int):
        """The learner's epoch end: the snapshot (or the recording written out), then the
        density refit (its RefitReport). RequestRefused (or ValueError) with the reason for an
        epoch that cannot be the learner's: they run from 0 to max_epoch, the run's last."""
        if epoch < 0:
            raise RequestRefused(f"epoch {epoch} is negative")
        if self.max_epoch >= 0 and epoch > self.max_epoch:
            raise RequestRefused(f"epoch {epoch} is past the run's last epoch {self.max_epoch}")
        self.save_checkpoint(epoch)
        self.refitting_since = time.monotonic()
        try:
            return self.memory.refit(epoch)
        finally:
            self.refitting_since = None

    def close(self) -> bool:
        """The node's stop: what the episode log holds back written, a stopped recording
        resumed (its last chance to record what it missed), the bag closed. False when a
        full disk kept some of it from being written (said in the log)."""
        log = self.memory.log
        with self.memory.lock:
            if log is not None and log.pending:
                try:
                    log.write_pending()
                except OSError as err:
                    self.log.error(f"stopping with {len(log.pending)} episodes the episode log "
                                   f"could not write ({err}): a restart will not hold them")
            if self.recorder is None and self.recording_fault is not None:
                self.next_record_try = 0.0
                self.resume_recording()
            if log is not None:
                log.close()
        written = self.recording_fault is None and not (log is not None and log.pending)
        if self.recorder is not None:
            try:
                self.recorder.close()
            except OSError as err:
                self.log.error(f"the recording {self.recorder.path} could not be closed: "
                               f"{err}; `ros2 bag reindex` mends it")
                written = False
        return written

    def restore(self) -> None:
        """Resume (a resumed run, or a restart after a crash): the last epoch snapshot and
        the episode log's episodes stored after it, i.e. every episode accepted before.
        CDP refits on the restored buffer in the background (sampling is uniform for those
        seconds) since the fitted model is not saved."""
        path = self.checkpoint_path
        if not path:
            self.log.warn("resume: no checkpoint_path; starting with an empty buffer")
            return
        # A mismatch (CheckpointMismatch) stops the node.
        meta, logged = recover_with_filter(self.memory, self.admission, path)
        health = (meta or {}).get("extra", {}).get("health")
        if health:  # the screening as it was: the learner's restores the same way
            self.admission.health.restore(health)
        counters = (meta or {}).get("extra", {}).get("counters", {})
        self.accepted = int(counters.get("accepted", 0))
        self.preloaded = int(counters.get("preloaded", 0))
        self.rejected = int(counters.get("rejected", 0))
        self.rejected_requests = int(counters.get("rejected_requests", 0))
        after = int(meta["stored_total"]) if meta is not None else 0
        # Stored by the node before this one, after its snapshot; each once (a recovery
        # logs again what it replays, and the older segment stays until the next snapshot).
        since_snapshot = {index: source for index, source, _, _ in self.memory.log.keys()
                          if index >= after}
        for source in since_snapshot.values():
            if source.startswith(PRELOAD_SOURCE_PREFIX):
                self.preloaded += 1
            else:
                self.accepted += 1
        if meta is not None:
            self.log.info(f"resume: {meta['size']} episodes from {path} "
                                   f"(saved at epoch {meta['epoch']})")
        self.log.info(f"resume: {logged} episodes from the episode log stored after "
                               f"{'it' if meta is not None else 'the start'}; "
                               f"{self.memory.occupancy().episodes} in the buffer")
        if self.memory.fits_model and self.memory.occupancy().episodes:
            epoch = int(meta["epoch"]) if meta is not None else 0
            threading.Thread(target=self.refit_restored, args=(epoch,), daemon=True).start()

    def record_restored(self, record_path: str) -> set:
        """Record what this node holds and its earlier recordings lack: the episodes it
        accepted in the seconds before a crash, in its episode log but after the killed
        bag's last write. An episode leaves the log only once a bag holding it is written
        out (save_checkpoint), so the log covers every held episode no bag has; each is
        recorded once, keyed as it arrived (its policy_version, which the log does not keep,
        is -1)."""
        earlier = [p for p in run_bags(record_path) if p != self.recorder.path]
        in_bags, notes = recorded_keys(earlier)
        for note in notes:
            self.log.warn(f"recording: {note}")
        keys = {index: (source, incarnation, sequence)
                for index, source, incarnation, sequence in self.memory.log.keys()}
        missing = 0
        for index, episode in self.memory.log.records():
            key = keys.get(index)
            if key is None or key[0].startswith(PRELOAD_SOURCE_PREFIX) or key in in_bags:
                continue
            msg = fill_episode_msg(Episode(), self.spec, episode, key[0], key[2], -1, key[1])
            self.recorder.write(self.auth.sign(msg))
            in_bags.add(key)
            missing += 1
        self.recorder.flush()
        self.log.info(
            f"recording: {len(in_bags) - missing} episodes in the earlier bags "
            f"({', '.join(earlier) or 'none'}); {missing} held episodes they lacked recorded "
            f"into {self.recorder.path}")
        return in_bags

    def preload(self, paths: list[str]) -> None:
        """The bags' episodes into the buffer (and its episode log, so a restart recovers
        them and does not take them twice)."""
        started = time.monotonic()
        report = preload_episodes(paths, self.admission,
                                  lambda episode, key: self.memory.add_episode(episode, key),
                                  self.beat)
        self.preloaded += report.taken
        for problem in report.unreadable:
            self.log.error(f"preload: {problem}")
        for problem in report.cut:
            self.log.warn(f"preload: {problem}")
        self.log.info(f"{report.summary(paths)}; {self.memory.occupancy().episodes} in the "
                               f"buffer ({time.monotonic() - started:.1f} s)")
        if report.taken and self.memory.fits_model:  # CDP from the first batch on
            threading.Thread(target=self.refit_restored, args=(0, "preload"),
                             daemon=True).start()

    def refit_restored(self, epoch: int, why: str = "resume") -> None:
        """A refit in the background of a buffer that starts full (resumed or preloaded)."""
        try:
            self.log.info(f"{why}: {self.memory.refit(epoch).message}")
        except (RequestRefused, ValueError) as err:
            self.log.warn(f"{why}: refit of the buffer failed: {err}")

    def counters(self) -> dict:
        """The run's counts so far, kept in each snapshot."""
        return {"accepted": self.accepted, "preloaded": self.preloaded,
                "rejected": self.rejected, "rejected_requests": self.rejected_requests}

    def flush_recording(self) -> None:
        """Write the recording's chunk in progress and its metadata out; OSError when the
        disk refuses or the recording is stopped (the episode log then keeps what the bags
        lack: its segments are dropped only once a bag holds their episodes)."""
        if self.recording_fault is not None:
            raise RecordingBehind(self.recording_fault)
        if self.recorder is not None:
            try:
                self.recorder.flush()
            except OSError as err:
                with self.memory.lock:
                    self.stop_recording(err)
                raise

    def save_checkpoint(self, epoch: int) -> None:
        if not self.checkpoint_path:
            try:
                self.flush_recording()  # a kill loses none of this epoch's episodes
            except OSError as err:
                self.log.error(f"could not write the recording out: {err}")
            return
        try:
            # The recording is written out after the snapshot and before the episode-log
            # segments the snapshot covers are deleted: every held episode is in a bag on
            # disk or in the log (record_restored after a crash).
            n = self.memory.save(self.checkpoint_path, epoch,
                                 lambda: {"admission": self.admission.state(),
                                          "health": self.admission.health.state(),
                                          "counters": self.counters()},
                                 before_drop=self.flush_recording)
            self.log.info(f"epoch {epoch}: saved {n} episodes to {self.checkpoint_path}")
            self.snapshot_fault = None
        except RecordingBehind:  # the snapshot is in place; the log keeps what bags lack
            self.log.info(f"epoch {epoch}: saved the replay snapshot; the episode log keeps "
                          "its segments while the recording is stopped")
            self.snapshot_fault = None
        except OSError as err:  # a full disk must not stop training
            if self.snapshot_fault is None:
                self.log.error(f"could not save the replay checkpoint or write the "
                               f"recording out: {err}; each epoch tries again")
            self.snapshot_fault = str(err)
            try:  # the recording is written out all the same (or stops, and says so)
                self.flush_recording()
            except (OSError, RecordingBehind):
                pass

    def record(self, msg: Episode) -> None:
        """Into the recording, under the memory's lock (ReplayMemory.add_episode): no
        snapshot holds an episode the recording has not been given. A stopped recording
        (a full disk) is resumed here once there is room."""
        if self.recorder is None:
            if self.recording_fault is None:
                return
            recorded = self.resume_recording()
            if self.recorder is None or (msg.source, int(msg.incarnation),
                                         int(msg.sequence)) in recorded:
                return
        try:
            self.recorder.write(msg)
        except OSError as err:  # a full disk stops the recording, not the training
            self.stop_recording(err)

    def stop_recording(self, err: OSError) -> None:
        """Under the memory's lock: the bag in progress is left (mended when there is room),
        the recording resumes into a new one once the disk has room."""
        recorder, self.recorder = self.recorder, None
        if recorder is None:
            return
        recorder.abandon()
        self.cut_bag = recorder.path
        self.recording_fault = str(err)
        self.next_record_try = time.monotonic() + RECORD_RETRY_S
        self.log.error(f"recording stopped: {err}; it resumes into a new bag once there is "
                       f"room, the episodes {recorder.path} missed first")

    def resume_recording(self) -> set:
        """Under the memory's lock, once the episode log is whole again and the bags'
        folder has room: the cut bag mended (reindex: its intact messages, with its index),
        then a new bag that records first every held episode the earlier bags lack (from
        the episode log, as after a kill). Returns the keys the bags now hold (empty when
        it did not resume)."""
        now = time.monotonic()
        log = self.memory.log
        if now < self.next_record_try or (log is not None and log.pending):
            return set()
        self.next_record_try = now + RECORD_RETRY_S
        folder = os.path.dirname(os.path.abspath(self.record_path))
        if not has_room(folder, ROOM_TO_RECORD_BYTES):
            return set()
        if self.cut_bag is not None:
            try:
                reindex(self.cut_bag)
                self.log.info(f"recording: {self.cut_bag}, cut by the full disk, closed with "
                              "its index")
            except (OSError, BagError) as err:
                if is_disk_full(err):
                    return set()  # no room for its copy yet: the next look tries again
                self.log.warn(f"recording: {self.cut_bag} left cut ({err}); its intact "
                              "messages are read all the same")
            self.cut_bag = None
        target = free_bag_path(self.record_path)
        try:
            self.recorder = EpisodeRecorder(target, *self.record_args, new_only=True)
        except OSError as err:  # nothing of it is kept: a bag without its start is no bag
            shutil.rmtree(target, ignore_errors=True)
            self.recording_fault = str(err)
            return set()
        try:
            recorded = self.record_restored(self.record_path) if log is not None else set()
        except OSError as err:  # cut again: mended and taken up at the next look
            self.stop_recording(err)
            return set()
        self.log.info(f"recording resumed into {self.recorder.path}")
        self.recording_fault = None
        return recorded


# How often a stopped recording looks for room, and how much it wants.
RECORD_RETRY_S = 5.0
ROOM_TO_RECORD_BYTES = 4 << 20

