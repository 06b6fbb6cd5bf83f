"""The learner's batch source: the replay node's services (cdp_core.trainer's BatchSource).
The next SampleBatch request is in flight while the current batch trains; PER priorities go
out without waiting; the epoch refit runs on the replay node beside sampling."""
from __future__ import annotations

import time

import numpy as np

from cdp_core.her import HerSettings
from cdp_core.replay import Batch
from cdp_msgs.srv import RefitDensity, SampleBatch, UpdatePriorities
from cdp_bridge.auth import tag_of
from cdp_bridge.convert import batch_from_response, f32, sample_request, u32
from cdp_bridge.names import REFIT_DENSITY_SERVICE, SAMPLE_BATCH_SERVICE, UPDATE_PRIORITIES_SERVICE
from cdp_bridge.nodeutil import discovery_hint, wait_future


class ReplayClient:
    """`wiring`: the node's auth, refusals, health, logger and stop check."""

    def __init__(self, wiring, spec, her: HerSettings, service_timeout_s: float):
        self.w = wiring
        self.spec = spec
        self.her = her
        self.timeout_s = service_timeout_s
        node = wiring.node
        self.sample_client = node.create_client(SampleBatch, SAMPLE_BATCH_SERVICE)
        self.refit_client = node.create_client(RefitDensity, REFIT_DENSITY_SERVICE)
        self.priority_client = node.create_client(UpdatePriorities, UPDATE_PRIORITIES_SERVICE)
        self.pending_batch = None
        self.pending_refit = None
        self.refit_time_s = 0.0
        self.episodes_stored = 0  # as the replay node's last answer said

    def wait_for_service(self) -> None:
        self.w.log.info("waiting for the replay node's sample_batch service")
        self.service_ready(self.sample_client, None, hint_after_s=15.0)

    # ---- BatchSource ------------------------------------------------------------------------

    def next_batch(self, batch_size: int, n_step: int = 1) -> Batch:
        """The prefetched batch; the request for the following one goes out first."""
        w = self.w
        w.doing("training")
        w.health.beat()
        while True:
            future = self.pending_batch or self.request_batch(batch_size, n_step)
            self.pending_batch = self.request_batch(batch_size, n_step)
            if not wait_future(future, self.timeout_s, tick=w.health.beat):
                # A replay node that died takes its pending answers along; its restart
                # answers new requests. The refit asked of the dead one will never come.
                w.check_running()
                w.log.warn(f"no SampleBatch answer within {self.timeout_s} s; asking again "
                           "once the replay node serves (restarting?)")
                self.pending_batch = self.pending_refit = None
                self.service_ready(self.sample_client, None)
                continue
            response = self.answer(future, "SampleBatch")
            if response is None:
                continue  # the next request is in flight
            try:
                if not response.success:
                    raise ValueError(response.message)
                batch = batch_from_response(response, self.spec, n_step)
                self.episodes_stored = int(response.episodes_stored)
                return batch
            except ValueError as err:
                # The replay node may not have stored the episodes this learner has seen yet.
                w.log.warn(f"SampleBatch unusable: {err}; retrying", throttle_duration_sec=5.0)
                w.doing(f"waiting for a usable batch: {err}")
            w.health.beat()
            w.check_running()
            time.sleep(0.05)

    def request_batch(self, batch_size: int, n_step: int):
        return self.call(self.sample_client, sample_request(batch_size, self.her, n_step))

    def call(self, client, request):
        """client.call_async of the signed request; the future keeps the request's tag,
        which the answer's tag must cover. The answer is checked where it arrives (the
        executor thread; hashing releases the GIL), beside the training step."""
        future = client.call_async(self.w.auth.sign(request))
        future.request_tag = tag_of(request)
        future.add_done_callback(self.check_answer)
        return future

    def check_answer(self, future) -> None:
        response = future.result()
        if response is not None:
            future.problem = self.w.auth.problem(response, future.request_tag)

    def answer(self, future, what: str):
        """The future's answer, or None when there is none or it is not this run's (an
        impostor's answer: refused, counted and logged)."""
        response = future.result()
        if response is None:
            return None
        problem = getattr(future, "problem", None)
        if problem is None:  # its check has not run yet
            problem = self.w.auth.problem(response, future.request_tag)
        if problem:
            self.w.refusals.refuse(f"a {what} answer", response.run_id or "unsigned", problem)
            return None
        return response

    def update_priorities(self, batch: Batch, td_errors: np.ndarray) -> None:
        request = UpdatePriorities.Request(trajectory_indices=u32(batch.slots),
                                           time_indices=u32(batch.t), td_errors=f32(td_errors))
        self.call(self.priority_client, request).add_done_callback(self.on_priorities_done)

    def on_priorities_done(self, future) -> None:
        response = self.answer(future, "UpdatePriorities")
        if response is not None and not response.success:
            self.w.log.warn(f"UpdatePriorities refused: {response.message}",
                            throttle_duration_sec=10.0)

    def start_refit(self, epoch: int) -> None:
        """Start the end-of-epoch density refit without waiting for it: the replay node fits
        beside sampling and swaps the new priorities in when done, so training goes on."""
        self.collect_refit()
        if self.pending_refit is not None:
            self.w.log.warn(f"epoch {epoch}: the previous refit is still running; skipping "
                            "this one")
            return
        if not self.service_ready(self.refit_client, self.timeout_s):
            self.w.log.warn(f"epoch {epoch}: no refit_density service (replay node "
                            "restarting?); skipping this refit")
            return
        self.pending_refit = self.call(self.refit_client, RefitDensity.Request(epoch=epoch))

    def service_ready(self, client, timeout_s: float | None,
                      hint_after_s: float | None = None) -> bool:
        """client.wait_for_service in 1 s slices, beating meanwhile (a wait is not a hang),
        for at most timeout_s (None: until it serves); a discovery hint once after
        hint_after_s."""
        self.w.doing(f"waiting for the replay node's {client.srv_name} service")
        start = time.monotonic()
        deadline = None if timeout_s is None else start + timeout_s
        hinted = hint_after_s is None
        while not client.wait_for_service(timeout_sec=1.0 if deadline is None else
                                          min(1.0, max(0.0, deadline - time.monotonic()))):
            self.w.health.beat()
            self.w.check_running()
            if not hinted and time.monotonic() - start >= hint_after_s:
                self.w.log.warn(f"no {client.srv_name} service after {hint_after_s:.0f} s: "
                                + discovery_hint())
                hinted = True
            if deadline is not None and time.monotonic() >= deadline:
                return False
        return True

    def collect_refit(self) -> None:
        future = self.pending_refit
        if future is None or not future.done():
            return
        self.pending_refit = None
        response = self.answer(future, "RefitDensity")
        if response is None or not response.success:
            self.w.log.warn(f"RefitDensity failed: {getattr(response, 'message', '')}")
            return
        self.refit_time_s = float(response.fit_time_s)
        if response.fit_samples:
            self.w.log.info(
                f"density refit: {response.fit_samples} trajectories, "
                f"{response.fit_time_s:.2f} s, {response.fit_iterations} iterations, "
                f"{response.effective_components} effective components"
                f"{'' if response.converged else ', not converged'}")

    def last_refit_time_s(self) -> float:
        self.collect_refit()
        return self.refit_time_s
