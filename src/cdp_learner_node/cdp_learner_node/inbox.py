"""The learner's episode source: the run's episodes off the `episodes` topic, admitted by the
replay node's rules, handed to the training loop a cycle at a time (cdp_core.trainer's
EpisodeSource), and the env nodes' diagnostics that tell a lost episode from a late one."""
from __future__ import annotations

import collections
import json
import os
import threading
import time

from cdp_core.episode import EpisodeAdmission, EpisodeArrays, EpisodeRejected
from cdp_core.source_health import SourceHealth
from cdp_core.training import LostEpisodeStall
from cdp_bridge.auth import episode_refusal_kind
from cdp_bridge.convert import admit_episode_msg
from cdp_bridge.health import WAITING_FOR_POLICY_KEY, value_of

ADMISSION_FILE = "learner_admission.json"


class EpisodeInbox:
    """Episodes taken in by the executor thread (on_episode), waited for by the training
    thread (wait_for). `wiring`: the node's auth, refusals, health, logger and stop check
    (cdp_learner_node.learner_node.Wiring)."""

    def __init__(self, wiring, spec, senders, outlier_threshold: float,
                 lost_episode_wait_s: float, admission_path: str, policy_version):
        self.w = wiring
        self.lock = threading.Lock()
        self.arrived = threading.Condition(self.lock)
        self.new_episodes: collections.deque = collections.deque()
        self.received = 0
        self.ignored = 0
        self.written_off = 0  # lost in transit: the pacing no longer waits for them
        self.admission = EpisodeAdmission(
            spec, senders, SourceHealth(spec, outlier_threshold, wiring.log.warn))
        self.stall = LostEpisodeStall(lost_episode_wait_s)
        self.lost_episode_wait_s = lost_episode_wait_s
        self.policy_version = policy_version  # () -> the trainer's newest policy version
        # The episodes this learner took in, kept across its restarts: a recorded episode
        # sent again to a restarted learner is a duplicate, as it is to the replay node.
        self.admission_path = admission_path
        self.admission_fault: str | None = None  # why the file is behind (None: written)
        self.admission_unsaved: list | None = None

    def counters(self) -> dict:
        return {"episodes_received": self.received, "episodes_ignored": self.ignored,
                "episodes_written_off": self.written_off, **self.admission.health.report()}

    # ---- executor thread --------------------------------------------------------------

    def on_episode(self, msg) -> None:
        w = self.w
        if msg.run_id == w.auth.run_id:  # refused by its key alone: no tag check needed
            try:
                self.admission.precheck(msg.source, msg.incarnation, msg.sequence)
            except EpisodeRejected as err:
                w.rejections.refuse(f"episode {msg.sequence}", msg.source, f"ignored: {err}",
                                    kind=err.kind)
                self.ignored += 1
                return
        problem = w.auth.problem(msg)
        if problem:
            w.refusals.refuse(f"episode {msg.sequence}", msg.source, problem, msg.run_id)
            return
        if w.tasks.refuses_episodes_of(msg.source):  # logged once, with its TaskSpec
            self.ignored += 1
            return
        try:  # the replay node's rules: what it refuses never reaches the normalizers
            episode, _ = admit_episode_msg(self.admission, msg)
        except EpisodeRejected as err:
            w.rejections.refuse(f"episode {msg.sequence}", msg.source, f"ignored: {err}",
                                kind=episode_refusal_kind(err))
            self.ignored += 1
            if err.kind in (SourceHealth.OUTLIER, SourceHealth.HELD):
                self._count(None)  # it was sent for this cycle: the pacing counts it
            return
        self._count(episode)

    def _count(self, episode: EpisodeArrays | None) -> None:
        with self.lock:
            if episode is not None:
                self.new_episodes.append(episode)
            self.received += 1
            self.stall.arrived(time.monotonic())
            self.arrived.notify_all()

    def on_diagnostics(self, msg, namespace: str) -> None:
        now = time.monotonic()
        own = namespace.rstrip("/") + "/"
        with self.lock:
            for status in msg.status:
                if not status.name.startswith(own):
                    continue  # another run's node: /diagnostics is shared by the domain
                waiting = value_of(status, WAITING_FOR_POLICY_KEY)
                if waiting is None:
                    continue  # not an env node
                try:
                    version = int(value_of(status, "policy_version"))
                except (TypeError, ValueError):
                    continue
                self.stall.env_report(status.name, now, waiting == "true", version)

    # ---- EpisodeSource (training thread) ------------------------------------------------

    def wait_for(self, total: int) -> list[EpisodeArrays]:
        w = self.w
        waited_since = started = time.monotonic()
        with self.lock:
            while self.received + self.written_off < total:
                w.check_running()
                w.doing(f"waiting for episodes ({self.received + self.written_off}/{total} "
                        "arrived)")
                w.health.beat()
                self.arrived.wait(timeout=0.5)
                if self.stall.stalled(time.monotonic(), self.policy_version(), started):
                    missing = total - self.received - self.written_off
                    self.written_off += missing
                    w.log.warn(
                        f"{missing} episodes of this cycle have not arrived for "
                        f"{self.lost_episode_wait_s:.0f} s and every env node waits for a "
                        "newer policy: lost in transit; training on without them "
                        f"({self.written_off} written off in all)")
                    break
                if time.monotonic() - waited_since > 30:
                    w.log.info(f"waiting for episodes: {self.received}/{total} arrived "
                               "(are the env nodes running?)")
                    waited_since = time.monotonic()
            episodes = list(self.new_episodes)
            self.new_episodes.clear()
            admitted = {"seen": self.admission.state(),
                        "health": self.admission.health.state()}
        self.save_admission(admitted)
        return episodes

    # ---- across restarts ------------------------------------------------------------------

    def save_admission(self, state: dict) -> None:
        """The admitted episodes' keys (compact ranges) and the screening's reference,
        replaced atomically each cycle. A
        failed write (a full disk) leaves no partial file, is said once, and the next cycle
        writes the newer state."""
        tmp = self.admission_path + ".tmp"
        try:
            os.makedirs(os.path.dirname(self.admission_path), exist_ok=True)
            with open(tmp, "w") as f:
                json.dump(state, f)
            os.replace(tmp, self.admission_path)
        except OSError as err:  # a full disk must not stop training
            try:
                os.remove(tmp)
            except OSError:
                pass
            if self.admission_fault is None:
                self.w.log.error(f"could not save {self.admission_path}: {err}; training "
                                 "goes on, each cycle tries again")
            self.admission_fault = str(err)
            self.admission_unsaved = state
            return
        if self.admission_fault is not None:
            self.w.log.info(f"{self.admission_path} written again")
        self.admission_fault = self.admission_unsaved = None

    def retry_admission(self) -> None:
        """The last state a full disk kept from its file, written (the run's end)."""
        if self.admission_unsaved is not None:
            self.save_admission(self.admission_unsaved)

    def write_faults(self) -> list[str]:
        return ([] if self.admission_fault is None
                else [f"{ADMISSION_FILE}: not written ({self.admission_fault})"])

    def restore_admission(self) -> None:
        try:
            with open(self.admission_path) as f:
                state = json.load(f)
            if isinstance(state, list):  # written before the screening's state was kept
                state = {"seen": state}
            self.admission.restore(state["seen"])
            if "health" in state:
                self.admission.health.restore(state["health"])
        except FileNotFoundError:
            return
        except (OSError, ValueError, TypeError, KeyError) as err:
            self.w.log.error(f"resume: {self.admission_path} unreadable ({err}); recorded "
                             "episodes of earlier incarnations are not known")
            return
        n = sum(seen.prefix + len(seen.above) for seen in self.admission.seen.values())
        self.w.log.info(f"resume: {n} episodes taken in before the restart are known (a "
                        "copy of one is a duplicate)")
