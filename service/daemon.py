"""The focus-loop daemon: frames in, estimates and offsets out, control on the side.

:class:`Daemon` wires the stages, each a small typed callable or a class
holding state: :class:`~service.source.FrameSource` (SUB, drained into
micro-batches) -> :class:`~service.intake.FrameIntake` (decoding, sequence
tracking, the :mod:`service.frames` checks and the
:class:`~service.background.BackgroundStore` window) ->
:class:`~service.estimator.Estimator` (one session call per
batch) -> :func:`~service.guard.range_guard` -> :class:`~service.loop.FocusLoop`
-> :class:`~service.publish.Publisher`. The control REP socket shares the
poller with the SUB socket, so one thread does everything and a control
request is answered between two batches.

:func:`service.startup.start` builds a daemon from a configuration (every
failure there is a :class:`DaemonStartError` with one line); :meth:`Daemon.run`
serves until asked to stop, then publishes a final ``focus.offset``, persists
the state and returns.
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Final, TypeVar

import numpy as np
import zmq

from service.background import BackgroundStore
from service.clitools import error_line
from service.config import DaemonConfig
from service.control import CommandRefusedError, ControlServer
from service.control_protocol import BackgroundReply, ParamsReply, StateReply, StatusReply
from service.estimator import Estimator, LoadedModel
from service.frames import INFERENCE, NONFINITE_ESTIMATE, FrameCriteria
from service.guard import range_guard
from service.inference import Inference, InferenceWorker, run_timed
from service.intake import FrameIntake, Prepared, Rejections, to_frame_band
from service.logs import Logger, RejectionSummary
from service.loop import RANGE_CLIP, FocusLoop, LoopParams, Update
from service.metrics import Metrics
from service.notify import SystemdNotifier
from service.persist import StateWriter
from service.protocol import EstimateMsg, LoopState, OffsetMsg
from service.publish import Publisher
from service.sodium import sodium_change_km
from service.source import FrameSource, Received
from service.state import PersistedState


class DaemonStartError(RuntimeError):
    """The daemon cannot start (one line naming the config key or file)."""


@dataclass(frozen=True)
class Clocks:
    """Injected clocks: ``wall`` (s since the epoch) and ``mono`` (s, for intervals)."""

    wall: Callable[[], float] = time.time
    mono: Callable[[], float] = time.monotonic


# Seconds between refreshes of the systemd STATUS= line (and at every state change).
STATUS_INTERVAL_S: Final = 5.0


@dataclass(frozen=True)
class _InFlight:
    """A batch handed to the inference thread (``future`` None: no windows, nothing to run)."""

    prep: Prepared
    future: Future[Inference] | None

    def done(self) -> bool:
        return self.future is None or self.future.done()

    def outcome(self) -> Inference | Exception | None:
        """The finished session call (waits for it), the model's exception, or None."""
        if self.future is None:
            return None
        try:
            return self.future.result()
        except Exception as exc:  # a model failing at run time must not stop the daemon
            return exc


class Daemon:
    """The running daemon: sockets, model, loop and counters.

    Build it with :func:`service.startup.start`, which loads the model, the
    master background and the saved state. The constructor makes the rest
    from the configuration, on what it is given: the frame, publish and
    control sockets on the injected ZeroMQ context (publish and control
    bound, a failure naming the key), the state writer's thread, the
    estimator on the injected session, and the loop on the injected clocks.
    Metrics registry, logger and systemd notifier are injected as they are.
    """

    def __init__(
        self,
        cfg: DaemonConfig,
        model: LoadedModel,
        *,
        context: zmq.Context,
        metrics: Metrics,
        log: Logger,
        notifier: SystemdNotifier,
        background: BackgroundStore,
        restored: PersistedState | None,
        clocks: Clocks,
    ) -> None:
        self.cfg = cfg
        self.model = model
        self.metrics = metrics
        self.log = log
        self.notifier = notifier
        self.background = background
        self.clocks = clocks
        meta = model.meta
        self.estimator = Estimator(model.session, meta)
        criteria = FrameCriteria.for_model(meta, cfg.model, cfg.checks)
        lc = cfg.loop
        params = LoopParams(
            gain=lc.gain,
            frames_per_update=lc.frames_per_update,
            step_limit_nm=lc.step_limit_nm,
            offset_limit_nm=lc.offset_limit_nm,
            min_valid_fraction=lc.min_valid_fraction,
            stale_after_s=lc.stale_after_s,
            clip_sigma=lc.clip_sigma,
            clip_iters=lc.clip_iters,
        )
        if restored is not None:
            self.loop = FocusLoop(
                params,
                clock=clocks.mono,
                state=restored.state,
                offset_nm=max(-lc.offset_limit_nm, min(lc.offset_limit_nm, restored.offset_nm)),
                update_seq=restored.update_seq,
            )
        else:
            self.loop = FocusLoop(params, clock=clocks.mono, state=LoopState(lc.initial_state))
        path = cfg.state.path
        # fsync at every update would stall the loop: a thread writes the newest state
        self.state_writer = (
            StateWriter(path, self._state_save_failed, min_interval_s=cfg.state.min_interval_s)
            if path is not None
            else None
        )
        self.summary = RejectionSummary(
            log, interval_s=cfg.logging.rejection_summary_s, clock=clocks.mono
        )
        self.rejections = Rejections(metrics, self.summary, log)
        self.intake = FrameIntake(
            criteria,
            meta,
            background=background,
            rejections=self.rejections,
            metrics=metrics,
            log=log,
        )
        self.frames_received = 0
        self._started_mono = clocks.mono()
        self._last_state = self.loop.state
        self._status_due_s = 0.0  # monotonic time of the next STATUS= refresh
        ep = cfg.endpoints
        self.source = FrameSource(
            context,
            ep.frames,
            rcvhwm=ep.rcvhwm,
            clock=clocks.wall,
            max_message_bytes=ep.max_message_bytes,
        )
        self.publisher = _bind(
            lambda: Publisher(context, ep.publish, sndhwm=ep.sndhwm), "publish", ep.publish
        )
        self.control = _bind(lambda: ControlServer(context, ep.control), "control", ep.control)
        self.poller = zmq.Poller()
        self.poller.register(self.source.socket, zmq.POLLIN)
        self.poller.register(self.control.socket, zmq.POLLIN)
        metrics.set_model(meta, model_id=model.id)
        metrics.offset_nm.set(self.loop.offset_nm)
        metrics.loop_state.state(str(self.loop.state))

    # ------------------------------------------------------------------ main loop

    def run(self, should_stop: Callable[[], bool]) -> int:
        """Serve until ``should_stop()``; then the final offset, state and exit code 0."""
        poll_ms = max(1, round(self.cfg.runtime.poll_interval_s * 1e3))  # s -> ms for zmq
        max_batch = self.cfg.model.max_batch
        worker = InferenceWorker(self.estimator.estimate) if self.cfg.model.pipeline else None
        inflight: deque[_InFlight] = deque()
        self.notifier.ready()
        self.log.info("ready", state=str(self.loop.state), offset_nm=self.loop.offset_nm)
        try:
            try:
                while not should_stop():
                    # with a batch in the model, only look for what is already waiting
                    events = dict(self.poller.poll(0 if inflight else poll_ms))
                    prep = None
                    if self.source.socket in events:
                        batch = self.source.drain(max_batch)
                        if batch:
                            prep = self._prepare_batch(batch)
                    if worker is not None and (
                        inflight or (prep is not None and self.source.waiting())
                    ):
                        self._advance(worker, inflight, prep)
                    elif prep is not None:
                        # nothing else waiting: a hand-off to the worker would only add
                        # two thread wake-ups to this batch's latency
                        self._finish(prep, self._infer_now(prep))
                    if self.control.socket in events:
                        self.control.serve_pending(self)
                        self._after_change("command")
                    self.housekeeping()
            finally:
                while inflight:  # frames already in the model get their estimates
                    done = inflight.popleft()
                    self._finish(done.prep, done.outcome())
                if worker is not None:
                    worker.close()
            return self.shutdown()
        except BaseException:
            # the loop, the last batches or the shutdown failed: close the sockets
            # so that the context can terminate, then let the error end the process
            self._abort()
            raise

    def _abort(self) -> None:
        """Close the sockets after an error escaped :meth:`run` (the error propagates).

        Without this the process would hang in ``zmq.Context.term`` on the
        open sockets instead of exiting for systemd to restart it.
        """
        self.log.error("run_failed", state=str(self.loop.state), offset_nm=self.loop.offset_nm)
        for sock in (self.source, self.control, self.publisher):
            # closing is best effort: the error that got us here is the one to report
            with contextlib.suppress(Exception):
                sock.close()

    def housekeeping(self) -> None:
        """Timers: stale guard, rejection summary, background deadline, watchdog."""
        upd = self.loop.tick()
        if upd is not None:
            self._publish_update(upd)
        self.summary.maybe_log()
        now = self.clocks.mono()
        if self.background.expire(now):
            self.log.warning("background_timeout", timeout_s=self.cfg.runtime.background_timeout_s)
        self.notifier.watchdog()
        if now >= self._status_due_s:
            # systemctl status shows the last STATUS=: keep its offset current
            self._status_due_s = now + STATUS_INTERVAL_S
            self._report_status()

    def shutdown(self) -> int:
        """Final ``focus.offset``, persist, close; returns the exit code 0."""
        self.notifier.stopping()
        self.summary.flush()
        self._publish_update(self.loop.final())
        if self.state_writer is not None and not self.state_writer.close(timeout_s=1.0):
            self.log.error("state_save_timeout", path=str(self.state_writer.path))
        self.source.close()
        self.control.close()
        self.publisher.close()
        self.log.info("stopped", state=str(self.loop.state), offset_nm=self.loop.offset_nm)
        return 0

    # ------------------------------------------------------------------ frames

    def process(self, batch: list[Received]) -> None:
        """Decode, check, estimate (one session call) and feed the loop, in arrival order.

        The synchronous path: :meth:`run` does the same with the session call
        in the inference thread (``model.pipeline``).
        """
        prep = self._prepare_batch(batch)
        if prep is not None:
            self._finish(prep, self._infer_now(prep))

    def _prepare_batch(self, batch: list[Received]) -> Prepared | None:
        """Decode and check a micro-batch and cut its windows (everything before the model)."""
        self.metrics.frames_received.inc(len(batch))
        self.frames_received += len(batch)
        self.loop.touch()
        return self.intake.prepare(batch)

    def _infer_now(self, prep: Prepared) -> Inference | Exception | None:
        """The session call in this thread: the result, the model's exception, or None."""
        if prep.stack is None:
            return None
        try:
            return run_timed(self.estimator.estimate, prep.stack)
        except Exception as exc:  # a model failing at run time must not stop the daemon
            return exc

    def _advance(
        self, worker: InferenceWorker, inflight: deque[_InFlight], prep: Prepared | None
    ) -> None:
        """One pipeline step: queue ``prep`` behind the running batch, publish the oldest.

        The new batch is queued in the worker before anything is awaited, so
        the model starts it the moment the running one ends, without waiting
        for this thread. Then the oldest batch is awaited and published while
        the model runs the next; at most two are in flight. When no new
        batch came, the one in flight is awaited (there is nothing else to
        do). Batches are published in arrival order; one without windows
        (all its frames rejected) waits its turn.
        """
        if prep is not None:
            fut = worker.submit(prep.stack) if prep.stack is not None else None
            inflight.append(_InFlight(prep, fut))
        while len(inflight) > 1 or (inflight and (prep is None or inflight[0].done())):
            done = inflight.popleft()
            self._finish(done.prep, done.outcome())

    def _finish(self, prep: Prepared, result: Inference | Exception | None) -> None:
        """Guard the estimates, publish one ``focus.estimate`` per frame and feed the loop."""
        m = self.metrics
        items = prep.items
        est = raw = clipped = None
        if isinstance(result, Exception):
            self.log.error("inference_failed", error=error_line(result))
            for it in items:
                if it.reason is None:
                    it.reason = INFERENCE
                    self.rejections.reject(INFERENCE)
        elif result is not None:
            raw = result.raw_nm
            m.inference_latency.observe(result.duration_s)
            m.batch_size.observe(len(raw))
            bad = ~np.isfinite(raw)
            if bad.any():
                # NaN or inf out of the model (a window near the float32 limit): the
                # frame is rejected, so no non-finite value reaches the guard or the loop
                for it in items:
                    if it.reason is None and it.index >= 0 and bad[it.index]:
                        it.reason = NONFINITE_ESTIMATE
                        self.rejections.reject(NONFINITE_ESTIMATE)
            # the guard acts in the model's own units: its valid range is measured there
            est, clipped = range_guard(raw, self.model.meta.valid_range_nm)
            clipped &= ~bad  # a rejected inf is not a range_clip
            if self.intake.criteria.resample:
                raw, est = to_frame_band(items, raw, est)
            n_clip = int(clipped.sum())
            if n_clip:
                m.guard_actions.labels(guard=RANGE_CLIP).inc(n_clip)
        latencies: list[float] = []
        last_accepted: float | None = None
        for it in items:
            ok = it.reason is None and est is not None
            e = float(est[it.index]) if ok and est is not None else None
            r = float(raw[it.index]) if ok and raw is not None else None
            c = bool(clipped[it.index]) if ok and clipped is not None else False
            now = self.clocks.wall()
            latency = max(0.0, now - it.t_recv_s)
            self.publisher.estimate(
                EstimateMsg(
                    frame_seq=it.seq,
                    t=now,
                    accepted=ok,
                    reason=it.reason,
                    estimate_nm=e,
                    raw_estimate_nm=r,
                    latency_s=latency,
                )
            )
            latencies.append(latency)
            if e is not None:
                last_accepted = e
            upd = self.loop.add(it.seq, e, reason=it.reason, clipped=c)
            if upd is not None:
                self._publish_update(upd)
        m.end_to_end_latency.observe_many(latencies)
        if last_accepted is not None:  # the gauge shows accepted estimates only
            m.estimate_nm.set(last_accepted)

    @property
    def frames_rejected(self) -> int:
        """Frames rejected since start, all reasons: object frames, and background
        frames that do not decode or that a collection cannot take."""
        return self.rejections.total

    # ------------------------------------------------------------------ output

    def _publish_update(self, upd: Update) -> None:
        msg = OffsetMsg(
            seq=upd.seq,
            t=self.clocks.wall(),
            state=upd.state,
            estimate_nm=upd.estimate_nm,
            estimate_err_nm=upd.estimate_err_nm,
            frames_used=upd.frames_used,
            frames_rejected=upd.frames_rejected,
            first_frame_seq=upd.first_frame_seq,
            last_frame_seq=upd.last_frame_seq,
            delta_nm=upd.delta_nm,
            offset_nm=upd.offset_nm,
            sodium_km=sodium_change_km(upd.offset_nm),
            guards=upd.guards,
            model=self.model.id,
        )
        self.publisher.offset(msg)
        # debug only: at 1 kHz and 30 frames per update this is 33 events/s
        self.log.debug("update", **msg.to_wire())
        m = self.metrics
        m.updates.inc()
        m.offset_nm.set(upd.offset_nm)
        for g in upd.guards:
            if g != RANGE_CLIP:  # range_clip is counted per frame in _finish
                m.guard_actions.labels(guard=g).inc()
        self._after_change(self.loop.auto_hold or "update", dict(upd.rejected_by))
        self._persist()

    def _after_change(self, cause: str, rejected_by: dict[str, int] | None = None) -> None:
        state = self.loop.state
        if state is not self._last_state:
            # an automatic hold's cause is low_flux or saturated; the window's
            # rejections by reason say what actually happened (pixscale, band, ...)
            extra = {"rejected_by": rejected_by} if rejected_by else {}
            self.log.info(
                "state_changed",
                previous=str(self._last_state),
                state=str(state),
                cause=cause,
                offset_nm=self.loop.offset_nm,
                **extra,
            )
            self._last_state = state
            self.metrics.loop_state.state(str(state))
            self._report_status()

    def _report_status(self) -> None:
        self.notifier.status(f"state {self.loop.state}, offset {self.loop.offset_nm:.1f} nm")

    def _persist(self) -> None:
        if self.state_writer is None:
            return
        try:
            state = PersistedState(
                offset_nm=self.loop.offset_nm,
                state=self.loop.commanded_state,
                update_seq=self.loop.update_seq,
            )
        except ValueError as exc:  # pydantic's ValidationError: an offset the file cannot hold
            self._state_save_failed(self.state_writer.path, exc)
            return
        self.state_writer.submit(state)

    def _state_save_failed(self, path: Path, exc: Exception) -> None:
        # the loop keeps running; the operator sees the event and the next save retries
        error = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        self.log.error("state_save_failed", path=str(path), error=(error.splitlines() or [""])[0])

    # ------------------------------------------------------------------ control (ControlTarget)

    def status(self) -> StatusReply:
        """Reply fields of ``status`` (protocol section 3)."""
        meta = self.model.meta
        master = self.background.background
        return {
            "state": str(self.loop.state),
            "offset_nm": self.loop.offset_nm,
            "gain": self.loop.params.gain,
            "frames_per_update": self.loop.params.frames_per_update,
            "frames_received": self.frames_received,
            "frames_rejected": self.frames_rejected,
            "uptime_s": self.clocks.mono() - self._started_mono,
            # beyond protocol.md's keys (receivers ignore unknown keys): why frames
            # are rejected, and what holds the loop
            "rejected_by_reason": dict(self.rejections.by_reason.most_common()),
            "hold_cause": self.loop.auto_hold,
            # and the master background: its shape (None: the border median is
            # subtracted) and the frames a running collection still wants (0: none)
            "background_shape": None if master is None else list(master.shape),
            "background_pending": self.background.pending,
            "model": {
                "id": self.model.id,
                "band": meta.band,
                "pixscale": meta.pixscale_arcsec,
                "input_shape": list(meta.input_shape),
                "valid_range_nm": list(meta.valid_range_nm),
            },
        }

    def set_state(self, state: LoopState) -> StateReply:
        """``open``, ``close``, ``hold``.

        The command clears any automatic hold; without frames the stale guard
        holds again at once, before the reply, so that the reply gives the
        state the loop is in (and ``hold_cause``), not only the one asked for.
        """
        self.loop.command(state)
        self._after_change(f"command {state}")
        upd = self.loop.tick()
        if upd is not None:
            self._publish_update(upd)
        self._persist()
        return self._state_reply()

    def reset(self) -> StateReply:
        """``reset``: offset back to 0."""
        self.loop.reset()
        self.metrics.offset_nm.set(0.0)
        self.log.info("offset_reset")
        self._persist()
        return self._state_reply()

    def _state_reply(self) -> StateReply:
        # hold_cause: beyond the spec's keys, as in status
        return {
            "state": str(self.loop.state),
            "offset_nm": self.loop.offset_nm,
            "hold_cause": self.loop.auto_hold,
        }

    def set_params(self, gain: float | None, frames_per_update: int | None) -> ParamsReply:
        """``set``: refused as a whole if any value is out of range."""
        from pydantic import ValidationError

        try:
            self.loop.set_params(gain=gain, frames_per_update=frames_per_update)
        except ValidationError as exc:
            first = exc.errors()[0]
            raise CommandRefusedError(f"{first['loc'][0]}: {first['msg']}") from None
        p = self.loop.params
        self.log.info("params_set", gain=p.gain, frames_per_update=p.frames_per_update)
        return {"gain": p.gain, "frames_per_update": p.frames_per_update}

    def start_background(self, frames: int) -> BackgroundReply:
        """``background``: collect the next ``frames`` background frames."""
        limit = 10_000  # frames are held in memory until the median is taken
        if frames > limit:
            raise CommandRefusedError(f"frames must be <= {limit}, got {frames}")
        self.background.start(frames, self.clocks.mono() + self.cfg.runtime.background_timeout_s)
        self.log.info("background_started", frames=frames)
        return {"frames": frames}


_Bound = TypeVar("_Bound")


def _bind(make: Callable[[], _Bound], key: str, endpoint: str) -> _Bound:
    """``make()``, which binds ``endpoint``; a failed bind is a start-up error naming ``key``."""
    try:
        return make()
    except zmq.ZMQError as exc:
        raise DaemonStartError(f"endpoints.{key}: cannot bind {endpoint} ({exc})") from None
