"""The training algorithm, end to end and without ROS: an actor-critic learner (DDPG, TD3 or
SAC: cdp_core.agent) + HER (+ CDP or PER) by cycles.

One cycle: wait until the cycle's new episodes have arrived (a fixed update-to-data
ratio), update the normalizers from HER-relabelled transitions of those episodes (as
baselines does), run the cycle's updates on batches from the replay (n_batches, or what
updates_per_step owes for the steps taken in; PER: send each batch's |TD| back; CDP: pair
each trajectory's complementary density with its |TD|), update the targets (after the
cycle, or every target_update_interval updates), publish the policy. One epoch: n_cycles cycles, then test the policy,
refit the replay's density model, report (CSV, TensorBoard, the outlet), checkpoint.

The Trainer talks to the outside through three small interfaces, so the same loop runs in
the learner node (ROS topics and services) and in one process (cdp_core.local, the
benches and tests):
  EpisodeSource  where new episodes come from;
  BatchSource    where training batches come from (and PER priorities and refits go);
  Outlet         where policies and epoch reports go, and where test results come from.
"""
from __future__ import annotations

import math
import os
import time
from typing import Protocol

import numpy as np
import torch

from .config import AgentConfig, SharedConfig, TrainerConfig
from .agent import Agent
from .episode import EpisodeArrays
from .her import HerSettings, LaterSteps, RewardFn, normalizer_blocks
from .policy import PolicySnapshot
from .replay import Batch
from .samplers import COMPLEMENTARY_DENSITY
from .rewards import GoalReward
from .spec import EpisodeSpec, TaskSpec
from .training import (ComputeMeter, CsvLog, CycleGate, DensityTdCorrelation, EpochRecord,
                       RunClock, checkpoint_bytes, checkpoint_epoch, duration, checkpoint_state,
                       has_room, updates_due, write_failure, write_file_atomically)

# Free space a write is retried at before its epoch's own attempt: the file's size plus this.
ROOM_MARGIN_BYTES = 1 << 20


class EpisodeSource(Protocol):
    def wait_for(self, total: int) -> list[EpisodeArrays]:
        """Block until `total` episodes have arrived since this source started; return
        every episode not returned before."""


class BatchSource(Protocol):
    episodes_stored: int
    """Episodes in the replay buffer at the newest batch."""

    def next_batch(self, batch_size: int, n_step: int = 1) -> Batch:
        """batch_size transitions, each with its next n_step - 1 steps when n_step > 1."""

    def update_priorities(self, batch: Batch, td_errors: np.ndarray) -> None: ...

    def start_refit(self, epoch: int) -> None:
        """Ask for the end-of-epoch refit; it may finish later (training goes on)."""

    def last_refit_time_s(self) -> float:
        """Seconds the newest finished refit took (0 when none)."""


class Outlet(Protocol):
    def publish_policy(self, snapshot: PolicySnapshot, test_epoch: int) -> None:
        """test_epoch >= 0: also ask for that epoch's test rollouts with this policy."""

    def test_success(self, epoch: int, episodes: int) -> tuple[float, int]:
        """Mean test success over (about) `episodes` test episodes of `epoch`, and how
        many there were (NaN, 0 when none came)."""

    def report(self, record: EpochRecord) -> None: ...


class Trainer:
    """The training loop, run by the learner node and by LocalStack alike. What it is wired
    to is named: `episodes` delivers each cycle's new episodes, `batches` serves sampled
    batches (and takes priorities and refits), `outlet` publishes policies, gathers test
    results and reports epochs; `log` is a logging.Logger-like object."""

    def __init__(self, config: TrainerConfig, agent: AgentConfig, spec: EpisodeSpec,
                 reward_fn: RewardFn, *, episodes: EpisodeSource, batches: BatchSource,
                 outlet: Outlet, log, shared: SharedConfig):
        her = HerSettings.of(shared)
        self.future_p = her.relabel_probability
        self.relabelling = her.relabelling
        torch.set_num_threads(config.torch_threads)
        self.config = config
        self.shared = shared
        self.spec = spec
        self.reward_fn = reward_fn
        self.episodes, self.batches, self.outlet, self.log = episodes, batches, outlet, log
        self.rng = np.random.default_rng(shared.seed)
        self.agent = Agent(spec, agent, log=log.info, seed=shared.seed)
        self.compute = ComputeMeter(self.agent.device)
        log.info(f"learner: {agent.algorithm}, {agent.hidden_layers}x{agent.hidden_size}"
                 f"{' LayerNorm' if agent.layer_norm else ''} {agent.activation}, on "
                 f"{self.agent.device}")
        self.gate = CycleGate(config.episodes_per_cycle)
        self.version = 0
        self.start_epoch = 0
        self.epoch = 0  # the epoch in progress
        self.totals = {"episodes": 0, "env_steps": 0, "updates": 0, "wall_time_s": 0.0}
        self.best_success = -1.0
        self.last_success = math.nan  # the newest epoch's test success, for progress lines
        self.clock = RunClock(config.n_epochs, config.n_cycles)
        self.run_dir = os.path.abspath(config.run_dir)
        self.checkpoint_dir = os.path.join(self.run_dir, "checkpoints")
        # The epoch latest.pt holds (None: none written), and why it is behind the training
        # (None while it is current): checkpoint_report(), the learner's /diagnostics.
        self.checkpoint_epoch: int | None = None
        self.checkpoint_behind: str | None = None
        self.failed_checkpoints = 0  # failed writes of latest.pt since the last one written
        # path -> (epoch, bytes) of a checkpoint not written yet (a full disk): written once
        # there is room, after any cycle, so latest.pt is current within a cycle of it.
        self.pending_checkpoints: dict[str, tuple[int, bytes]] = {}
        if config.resume:
            self.load_checkpoint(os.path.join(self.checkpoint_dir, "latest.pt"))
        self.csv_rows_held = 0  # the most rows a full disk held back since the last write
        self.csv = CsvLog(os.path.join(self.run_dir, "progress.csv"),
                          self.start_epoch if config.resume else None)
        self.tensorboard = None
        # Why TensorBoard events are not written (None while they are), and the records
        # they lack: a fresh writer takes them up once there is room.
        self.tensorboard_down: str | None = None
        self.tensorboard_pending: list[EpochRecord] = []
        if config.tensorboard:
            self.open_tensorboard()

    def describe(self) -> str:
        c = self.config
        updates = (f"{c.updates_per_step:g} updates per env step" if c.updates_per_step > 0
                   else f"{c.n_batches} batches")
        return (f"{self.shared.env_id}: {c.n_epochs} epochs x {c.n_cycles} cycles x {updates} "
                f"of {c.batch_size}, {c.episodes_per_cycle} episodes per cycle, "
                f"gamma {self.agent.gamma:.4f}; results in {self.run_dir}")

    def publish_policy(self, test_epoch: int = -1) -> None:
        self.outlet.publish_policy(self.agent.snapshot(self.version), test_epoch)

    # ---- one cycle ---------------------------------------------------------------------

    def take_episodes(self, cycles_done: int, times: dict) -> None:
        start = time.monotonic()
        episodes = self.episodes.wait_for(self.gate.episodes_due(cycles_done))
        times["wait_episodes_s"] += time.monotonic() - start
        if episodes:
            self.update_normalizers(episodes, self.totals["env_steps"]
                                    + len(episodes) * self.spec.horizon)
            self.totals["episodes"] += len(episodes)
            self.totals["env_steps"] += len(episodes) * self.spec.horizon

    def update_normalizers(self, episodes: list[EpisodeArrays], env_steps: int = 0) -> None:
        """Normalizer statistics from HER-relabelled transitions of new episodes
        (her.normalizer_blocks), relabelled as the replay node's batches are once env_steps
        (these episodes' included) are stored: the warm-up of a mix counts them."""
        o = np.stack([e.observations for e in episodes])
        ag = np.stack([e.achieved_goals for e in episodes])
        g = np.stack([e.desired_goals for e in episodes])
        u = np.stack([e.actions for e in episodes])
        relabel = (self.future_p if self.relabelling.is_default_path
                   else self.relabelling.at(env_steps))
        self.agent.update_normalizers(*normalizer_blocks(o, ag, g, u, relabel,
                                                         self.reward_fn, self.rng))

    def updates_this_cycle(self) -> int:
        """n_batches, or with updates_per_step what the ratio owes for the env steps taken in
        so far (totals survive resumes, so the ratio holds over a whole resumed run)."""
        c = self.config
        if c.updates_per_step <= 0:
            return c.n_batches
        return max(0, updates_due(self.totals["env_steps"], c.updates_per_step)
                   - self.totals["updates"])

    def target_step_due(self, info, updates: int) -> bool:
        """Whether the targets move after this update (target_update_interval > 0): every
        interval-th update; td3 counts only the updates that moved its actor, so its targets
        move with its delayed actor steps, as TD3 does."""
        interval = self.config.target_update_interval
        if self.agent.algorithm == "td3":
            return info.actor_updated and self.agent.actor_updates % interval == 0
        return updates % interval == 0

    def train_cycle(self, sums: dict, times: dict, correlation: DensityTdCorrelation) -> None:
        interval = self.config.target_update_interval
        n_step = self.agent.config.n_step
        n_updates = self.updates_this_cycle()
        for i in range(n_updates):
            start = time.monotonic()
            batch = self.batches.next_batch(self.config.batch_size, n_step)
            times["wait_batches_s"] += time.monotonic() - start
            start = time.monotonic()
            later = (None if n_step == 1 else
                     LaterSteps.of(batch.later_o, batch.later_r, batch.t, self.spec.horizon))
            with self.compute.measure():
                info = self.agent.update(batch.o, batch.g, batch.u, batch.o2, batch.r,
                                         batch.weights, later)
                if interval and self.target_step_due(info, self.totals["updates"] + i + 1):
                    self.agent.update_target()
            sums["critic"] += info.critic_loss
            if info.actor_updated:  # td3's critic-only updates have no actor loss
                sums["actor"] += info.actor_loss
                sums["actor_n"] += 1
            sums["q"] += info.mean_q
            sums["weight"] += info.mean_weight
            sums["n"] += 1
            times["train_s"] += time.monotonic() - start
            if batch.weights is not None:  # PER: new priorities from this update's TD errors
                self.batches.update_priorities(batch, info.td_errors)
            if COMPLEMENTARY_DENSITY in batch.extras:
                correlation.add(batch.slots, info.td_errors,
                                batch.extras[COMPLEMENTARY_DENSITY])
        if not interval:
            self.agent.update_target()
        self.totals["updates"] += n_updates
        sums["samples"] += n_updates * self.config.batch_size

    # ---- the run -------------------------------------------------------------------------

    def run(self) -> None:
        c = self.config
        self.publish_policy()
        cycles_done = 0
        run_start = time.monotonic() - self.totals["wall_time_s"]
        for epoch in range(self.start_epoch, c.n_epochs):
            self.epoch = epoch
            epoch_start = time.monotonic()
            sums = {"critic": 0.0, "actor": 0.0, "actor_n": 0, "q": 0.0, "weight": 0.0, "n": 0,
                    "samples": 0}
            steps_before = self.totals["env_steps"]
            self.compute.reset()
            times = {"wait_episodes_s": 0.0, "wait_batches_s": 0.0, "train_s": 0.0}
            correlation = DensityTdCorrelation()
            for cycle in range(c.n_cycles):
                cycle_start = time.monotonic()
                self.take_episodes(cycles_done, times)
                self.train_cycle(sums, times, correlation)
                cycles_done += 1
                self.version += 1
                self.publish_policy()
                self.retry_writes()
                self.clock.cycle_done(time.monotonic() - cycle_start)
                if (cycle + 1) % max(1, c.n_cycles // 5) == 0 and cycle + 1 < c.n_cycles:
                    self.log.info(self.cycle_line(epoch, cycle + 1, epoch_start, times))
            test_start = time.monotonic()
            self.publish_policy(test_epoch=epoch)
            self.batches.start_refit(epoch)
            success, test_episodes = self.outlet.test_success(epoch, c.test_episodes)
            times["test_s"] = time.monotonic() - test_start
            self.clock.test_done(times["test_s"])
            self.last_success = success
            n = max(sums["n"], 1)
            self.totals["wall_time_s"] = time.monotonic() - run_start
            epoch_steps = max(self.totals["env_steps"] - steps_before, 1)
            cpu_s, gpu_s = self.compute.seconds()
            record = EpochRecord(
                epoch=epoch, test_success_rate=success, test_episodes=test_episodes,
                critic_loss=sums["critic"] / n,
                actor_loss=sums["actor"] / max(sums["actor_n"], 1),
                mean_q=sums["q"] / n, episodes=self.totals["episodes"],
                env_steps=self.totals["env_steps"], updates=self.totals["updates"],
                epoch_time_s=time.monotonic() - epoch_start,
                wall_time_s=self.totals["wall_time_s"],
                buffer_episodes=self.batches.episodes_stored, policy_version=self.version,
                **times, density_td_correlation=correlation.pearson(),
                refit_time_s=self.batches.last_refit_time_s(),
                mean_importance_weight=sums["weight"] / n if sums["n"] else 1.0,
                sample_gradients_per_step=sums["samples"] / epoch_steps,
                learner_cpu_s_per_step=cpu_s / epoch_steps,
                learner_gpu_s_per_step=gpu_s / epoch_steps)
            self.report(record)
            self.save_checkpoint(epoch, success)
            if c.stop_success >= 0 and not math.isnan(success) and success >= c.stop_success:
                self.log.info(f"test success {success:.3f} >= stop_success; stopping")
                break
        self.log.info(f"training finished; results in {self.run_dir}")

    def cycle_line(self, epoch: int, cycles: int, epoch_start: float, times: dict) -> str:
        """Where the run is and how long is left, for a person planning around it."""
        c = self.config
        epoch_left, run_left = self.clock.left(epoch, cycles)
        last = self.last_success
        return (f"epoch {epoch} cycle {cycles}/{c.n_cycles} of epochs 0-{c.n_epochs - 1} "
                f"| env steps {self.totals['env_steps']} | last test success "
                f"{'n/a' if math.isnan(last) else f'{last:.3f}'} | left: epoch "
                f"{duration(epoch_left)}, run {duration(run_left)} | "
                f"{time.monotonic() - epoch_start:.0f} s, train {times['train_s']:.0f} s, "
                f"waiting for episodes {times['wait_episodes_s']:.0f} s")

    def run_left_s(self, epoch: int) -> float:
        """Seconds left to the run's end once `epoch` has ended (NaN before any timing)."""
        if epoch + 1 >= self.config.n_epochs:
            return 0.0
        return self.clock.left(epoch + 1, 0)[1]

    def report(self, record: EpochRecord) -> None:
        """The epoch's figures to the log, the CSV, TensorBoard and the outlet. A write that
        fails (a full disk) is logged and training goes on; the CSV keeps the row and writes
        it with the next one that succeeds."""
        self.log.info(f"{record.progress_line()} | of epochs 0-{self.config.n_epochs - 1}, "
                      f"run left {duration(self.run_left_s(record.epoch))}")
        try:
            self.csv.append(record)
        except OSError as err:
            if len(self.csv.pending) == 1:  # said once; the later rows wait with it
                self.log.error(f"epoch {record.epoch}: could not write {self.csv.path}: "
                               f"{err}; its rows are kept and written once there is room")
        self.csv_written_again()
        if self.config.tensorboard:
            self.tensorboard_pending.append(record)
            self.write_tensorboard()
        self.outlet.report(record)

    # ---- TensorBoard: optional, given up on a write error and taken up again -------------

    def open_tensorboard(self) -> bool:
        from torch.utils.tensorboard import SummaryWriter

        try:  # its constructor writes (and flushes) the event file's first record
            self.tensorboard = SummaryWriter(os.path.join(self.run_dir, "tensorboard"))
        except Exception as err:  # noqa: BLE001 - an optional output never ends training
            self.give_up_tensorboard(err)
            return False
        return True

    def write_tensorboard(self) -> None:
        """The records not yet in TensorBoard, oldest first. A writer that failed (torch's
        fails for good once its thread met an error) is dropped; a fresh one, a new event
        file, is tried once its folder has room again."""
        if self.tensorboard is None:
            if not has_room(os.path.join(self.run_dir, "tensorboard"), ROOM_MARGIN_BYTES):
                return
            if not self.open_tensorboard():
                return
        try:
            for record in self.tensorboard_pending:
                # Indexed by environment steps: curves of runs with other worker counts align.
                for column in EpochRecord.columns():
                    if column not in ("epoch", "env_steps"):
                        self.tensorboard.add_scalar(f"cdp/{column}",
                                                    float(getattr(record, column)),
                                                    record.env_steps)
            self.tensorboard.flush()
        except Exception as err:  # noqa: BLE001 - torch reports a full disk its own way
            self.give_up_tensorboard(err)
            return
        if self.tensorboard_down is not None:
            self.log.info(f"TensorBoard events written again ({len(self.tensorboard_pending)} "
                          f"epochs, a new event file in {self.run_dir}/tensorboard)")
        self.tensorboard_down = None
        self.tensorboard_pending.clear()

    def give_up_tensorboard(self, err: BaseException) -> None:
        writer, self.tensorboard = self.tensorboard, None
        if writer is not None:
            path = getattr(getattr(getattr(writer, "file_writer", None), "event_writer", None),
                           "_file_name", None)
            try:
                writer.close()
            except Exception:  # noqa: BLE001 - it failed already; its error is said below
                pass
            try:  # an event file the failed writer left empty is no result
                if path and os.path.getsize(path) == 0:
                    os.remove(path)
            except OSError:
                pass
        if self.tensorboard_down is None:
            self.log.error(f"TensorBoard events not written ({err!r}); given up until "
                           f"{self.run_dir}/tensorboard has room, then written with the "
                           "epochs missed; training goes on")
        self.tensorboard_down = repr(err)

    def close(self) -> None:
        """Close the TensorBoard writer; its failure is said, never raised (training is
        over, and its results are on disk or said missing)."""
        writer, self.tensorboard = self.tensorboard, None
        if writer is not None:
            try:
                writer.close()
            except Exception as err:  # noqa: BLE001
                self.log.error(f"TensorBoard: the last events may be lost ({err!r})")

    # ---- what is not written yet ---------------------------------------------------------

    def write_faults(self) -> list[str]:
        """Each output whose writes fail now, as "what: why" (empty when all are written)."""
        faults = []
        if self.checkpoint_behind is not None:
            faults.append(f"checkpoint {self.checkpoint_behind}")
        if self.csv.pending:
            faults.append(f"progress.csv: {len(self.csv.pending)} rows not written")
        if self.tensorboard_down is not None:
            faults.append(f"tensorboard: {len(self.tensorboard_pending)} epochs not written "
                          f"({self.tensorboard_down})")
        return faults

    def finish_writes(self, wait_s: float, tick=None, poll_s: float = 1.0) -> bool:
        """At the run's end: write what is still pending (checkpoints, CSV rows, TensorBoard
        events), trying again every poll_s for up to wait_s while the disk is full; tick()
        is called meanwhile (a health beat). True when everything is written."""
        deadline = time.monotonic() + wait_s
        said = False
        while True:
            if self.pending_checkpoints:
                self.write_checkpoints(self.epoch, retry=True)
            if self.csv.pending:
                try:
                    self.csv.flush_pending()
                except OSError:
                    pass
                self.csv_written_again()
            if self.config.tensorboard and self.tensorboard_pending:
                self.write_tensorboard()
            if not self.pending_checkpoints and not self.csv.pending:
                if said:
                    self.log.info("the run's results are written")
                return True
            if time.monotonic() >= deadline:
                return False
            if not said:
                self.log.error(f"training finished, but not written yet: "
                               f"{'; '.join(self.write_faults())}; trying again for "
                               f"{wait_s:.0f} s")
                said = True
            if tick is not None:
                tick()
            time.sleep(poll_s)

    # ---- checkpoints -----------------------------------------------------------------

    def save_checkpoint(self, epoch: int, success: float) -> None:
        """latest.pt every epoch, best.pt when test success improved. A failed write (full
        disk, unwritable folder) is logged at error with its cause and the epoch a resume
        would start from, and training goes on: the checkpoint's bytes are kept and written
        after the first cycle that finds room for them (retry_writes), at the latest
        by the next epoch's save, and the previous file, written atomically, stays intact.
        Until a write succeeds the checkpoint is behind (checkpoint_report)."""
        improved = not math.isnan(success) and success > self.best_success
        if improved:
            self.best_success = success
        state = checkpoint_state(self.agent.state_dict(), env_id=self.shared.env_id,
                                 epoch=epoch, version=self.version,
                                 best_success=self.best_success, totals=self.totals,
                                 task=self.task_dict())
        data = checkpoint_bytes(state)
        self.pending_checkpoints[os.path.join(self.checkpoint_dir, "latest.pt")] = (epoch, data)
        if improved:
            self.pending_checkpoints[os.path.join(self.checkpoint_dir, "best.pt")] = (epoch,
                                                                                      data)
        self.write_checkpoints(epoch)

    def retry_writes(self) -> None:
        """After a cycle: write what a full disk held back (checkpoints, CSV rows) as soon
        as there is room for it, without waiting for the epoch's end."""
        if self.pending_checkpoints:
            need = max(len(data) for _, data in self.pending_checkpoints.values())
            if has_room(self.checkpoint_dir, need + ROOM_MARGIN_BYTES):
                self.write_checkpoints(self.epoch, retry=True)
        if self.csv.pending and has_room(self.run_dir, ROOM_MARGIN_BYTES):
            try:
                self.csv.flush_pending()
            except OSError:
                pass  # the epoch's own write says it
            self.csv_written_again()

    def csv_written_again(self) -> None:
        """Say once that the CSV's held rows are written, after a failure was said."""
        if self.csv.pending:
            self.csv_rows_held = max(self.csv_rows_held, len(self.csv.pending))
        elif self.csv_rows_held:
            self.log.info(f"{self.csv.path} written again ({self.csv_rows_held} rows held "
                          "back)")
            self.csv_rows_held = 0

    def write_checkpoints(self, training_epoch: int, retry: bool = False) -> None:
        """The pending checkpoints, latest.pt first. retry: a write between epoch ends,
        whose failure changes nothing the epoch's own failure did not say."""
        latest = os.path.join(self.checkpoint_dir, "latest.pt")
        if latest in self.pending_checkpoints:
            epoch, data = self.pending_checkpoints[latest]
            try:
                write_file_atomically(data, latest)
            except OSError as err:
                if retry:
                    return
                self.failed_checkpoints += 1
                cause = write_failure(err)
                held = self.checkpoint_on_disk(latest)
                self.checkpoint_behind = (f"behind: {held}, training is at epoch "
                                          f"{training_epoch} ({cause})")
                if self.checkpoint_epoch is not None:
                    resume = (f"a resume would start from epoch {self.checkpoint_epoch + 1} "
                              f"({held})")
                elif held == "no checkpoint":
                    resume = "no checkpoint: a resume would start from scratch"
                else:
                    resume = f"{held}: a resume would fail"
                self.log.error(f"epoch {epoch}: could not write the checkpoint to {latest}: "
                               f"{cause}; {resume}; {self.failed_checkpoints} failed write"
                               f"{'s' if self.failed_checkpoints > 1 else ''} in a row; "
                               "training goes on, next epoch tries again (sooner once there "
                               "is room)")
                return
            del self.pending_checkpoints[latest]
            if self.failed_checkpoints:
                self.log.info(f"epoch {epoch}: checkpoint written to {latest} after "
                              f"{self.failed_checkpoints} failed write"
                              f"{'s' if self.failed_checkpoints > 1 else ''}; it is current "
                              "again")
            self.checkpoint_epoch, self.checkpoint_behind, self.failed_checkpoints = epoch, None, 0
        best = os.path.join(self.checkpoint_dir, "best.pt")
        if best in self.pending_checkpoints:
            epoch, data = self.pending_checkpoints[best]
            try:
                write_file_atomically(data, best)
            except OSError as err:  # latest.pt is current: a resume loses nothing
                if not retry:
                    self.log.error(f"epoch {epoch}: could not write the checkpoint to {best} "
                                   f"(test success {self.best_success:.3f}): "
                                   f"{write_failure(err)}; it holds an earlier best (latest.pt "
                                   "is current); training goes on, tried again once there is "
                                   "room")
                return
            del self.pending_checkpoints[best]

    def task_dict(self) -> dict | None:
        """The task as a checkpoint keeps it (None where the reward is no GoalReward rule)."""
        if not isinstance(self.reward_fn, GoalReward):
            return None
        return TaskSpec(self.spec, self.reward_fn).as_dict()

    def checkpoint_on_disk(self, path: str) -> str:
        """What latest.pt holds, read from disk (after a failed write: the rename never
        happened, so it is the last one written whole); sets checkpoint_epoch."""
        try:
            self.checkpoint_epoch = checkpoint_epoch(path)
        except Exception as err:  # noqa: BLE001 - reported, never raised from a report
            self.checkpoint_epoch = None
            return f"latest.pt unreadable ({err!r})"
        if self.checkpoint_epoch is None:
            return "no checkpoint"
        return f"latest.pt holds epoch {self.checkpoint_epoch}"

    def checkpoint_report(self) -> str:
        """The checkpoint's state in a line: "current: latest.pt holds epoch 9", "behind:
        latest.pt holds epoch 0, training is at epoch 9 (disk full: ...)", or "none yet"."""
        if self.checkpoint_behind is not None:
            return self.checkpoint_behind
        if self.checkpoint_epoch is None:
            return "none yet"
        return f"current: latest.pt holds epoch {self.checkpoint_epoch}"

    def load_checkpoint(self, path: str) -> None:
        if not os.path.exists(path):
            self.log.info(f"resume: no checkpoint at {path}; starting fresh")
            return
        state = torch.load(path, weights_only=True)
        if state["env_id"] != self.shared.env_id:
            raise ValueError(f"checkpoint {path} is for {state['env_id']}, "
                             f"not {self.shared.env_id}")
        try:
            self.agent.load_state_dict(state["agent"])
        except ValueError as err:
            raise ValueError(f"checkpoint {path} does not fit this learner: {err}") from None
        self.start_epoch = int(state["epoch"]) + 1
        self.checkpoint_epoch = int(state["epoch"])
        self.epoch = self.start_epoch
        self.version = int(state["version"])
        self.best_success = float(state["best_success"])
        for key in self.totals:
            self.totals[key] = type(self.totals[key])(state[key])
        self.log.info(f"resumed from {path}: epoch {self.start_epoch}, "
                      f"policy version {self.version}")
