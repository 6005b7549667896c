"""The focus-loop daemon: frames in, estimates and offsets out, control on the side.

:class:`Daemon` wires the stages, each a small typed callable or a class
holding state: :class:`~service.source.FrameSource` (SUB, drained into
micro-batches) -> :func:`~service.protocol.decode_frame` -> sequence
tracking -> :mod:`service.frames` checks -> :class:`~service.background.BackgroundStore`
window -> :class:`~service.estimator.Estimator` (one session call per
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
from collections import Counter, deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import zmq

from service.background import BackgroundError, BackgroundStore
from service.clitools import error_line
from service.config import DaemonConfig
from service.control import CommandRefusedError, ControlServer
from service.estimator import Estimator, LoadedModel
from service.frames import (
    BACKGROUND,
    INFERENCE,
    INTERNAL,
    MAX_PIXEL_ADU,
    NONFINITE_ESTIMATE,
    PIXEL_RANGE,
    SATURATED,
    FrameCriteria,
    check_header,
    flux_reason,
    out_of_range_rows,
    saturated_rows,
    window_totals_adu,
)
from service.guard import range_guard
from service.inference import Inference, InferenceWorker, run_timed
from service.logs import RejectionSummary
from service.loop import RANGE_CLIP, FocusLoop, LoopParams, Update
from service.metrics import Metrics
from service.notify import SystemdNotifier
from service.persist import StateWriter
from service.protocol import (
    EstimateMsg,
    FrameKind,
    LoopState,
    OffsetMsg,
    ProtocolError,
    decode_frame,
    peek_frame_identity,
)
from service.publish import Publisher
from service.sampling import Resampling, SamplingError, resampling_to_model
from service.sodium import sodium_change_km
from service.source import FrameSource, Received, SequenceTracker
from service.state import (
    PersistedState,
)


class DaemonStartError(RuntimeError):
    """The daemon cannot start (one line naming the config key or file)."""


@dataclass(frozen=True)
class Clocks:
    """Injected clocks: ``wall`` (s since the epoch) and ``mono`` (s, for intervals)."""

    wall: Callable[[], float] = time.time
    mono: Callable[[], float] = time.monotonic


# Seconds between refreshes of the systemd STATUS= line (and at every state change).
STATUS_INTERVAL_S: Final = 5.0


@dataclass
class _Item:
    """One object frame of a batch, in arrival order."""

    seq: int
    t_recv: float
    reason: str | None
    index: int  # row in the batch's window stack, -1 if rejected
    resampling: Resampling | None = None  # model.resample: the frame camera's


@dataclass
class _Prepared:
    """A decoded, checked micro-batch: its object frames and the accepted ones' windows."""

    items: list[_Item]
    stack: np.ndarray[Any, Any] | None  # (n, 1, w, w) float32, row = _Item.index; None if n = 0


@dataclass(frozen=True)
class _InFlight:
    """A batch handed to the inference thread (``future`` None: no windows, nothing to run)."""

    prep: _Prepared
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

    Build it with :func:`start`; the constructor only wires injected parts.
    """

    def __init__(
        self,
        cfg: DaemonConfig,
        model: LoadedModel,
        *,
        context: zmq.Context,
        metrics: Metrics,
        log: Any,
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
        self.criteria = FrameCriteria(
            window_px=meta.window_px,
            accept_bands=frozenset(cfg.model.accept_bands or (meta.band,)),
            pixscale_arcsec=meta.pixscale_arcsec,
            pixscale_rtol=cfg.model.pixscale_rtol,
            saturation_adu=cfg.checks.saturation_adu,
            min_flux_adu=cfg.checks.min_flux_adu,
            resample=cfg.model.resample,
        )
        # model.resample: each camera's rebinning, found once (None: refused)
        self._resamplings: dict[tuple[str, float], Resampling | None] = {}
        self._failures_logged: set[str] = set()  # frame_failed: once per distinct error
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
        self.seq = SequenceTracker()
        path = cfg.state.path
        # fsync at every update would stall the loop: a thread writes the newest state
        self.state_writer = (
            StateWriter(path, self._state_save_failed, min_interval_s=cfg.state.min_interval_s)
            if path is not None
            else None
        )
        self.summary = RejectionSummary(log, cfg.logging.rejection_summary_s, clocks.mono)
        self.frames_received = 0
        self._started_mono = clocks.mono()
        self._last_state = self.loop.state
        self._status_due_s = 0.0  # monotonic time of the next STATUS= refresh
        self._rejected_by_reason: Counter[str] = Counter()  # since start, for status
        ep = cfg.endpoints
        self.source = FrameSource(
            context, ep.frames, ep.rcvhwm, clocks.wall, max_message_bytes=ep.max_message_bytes
        )
        self.publisher = _bind(
            lambda: Publisher(context, ep.publish, ep.sndhwm), "publish", ep.publish
        )
        self.control = _bind(lambda: ControlServer(context, ep.control), "control", ep.control)
        self.poller = zmq.Poller()
        self.poller.register(self.source.socket, zmq.POLLIN)
        self.poller.register(self.control.socket, zmq.POLLIN)
        metrics.set_model(
            id=model.id,
            band=meta.band,
            pixscale_arcsec=meta.pixscale_arcsec,
            input_shape=f"{meta.input_shape[0]}x{meta.input_shape[1]}",
            valid_range_nm=f"{meta.valid_range_nm[0]:g},{meta.valid_range_nm[1]:g}",
            name=meta.name,
            scenario=meta.scenario,
        )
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

    def _prepare_batch(self, batch: list[Received]) -> _Prepared | None:
        """Decode and check a micro-batch and cut its windows (everything before the model)."""
        self.metrics.frames_received.inc(len(batch))
        self.frames_received += len(batch)
        self.loop.touch()
        items: list[_Item] = []
        pending: list[tuple[_Item, np.ndarray[Any, Any]]] = []
        for rec in batch:
            try:
                item = self._prepare(rec, pending)
            except Exception as exc:
                self._frame_failed(exc)
                item = _failed_item(rec)
            if item is not None:
                items.append(item)
        stack = self._windows(pending)
        if not items:
            return None
        return _Prepared(items=items, stack=stack)

    def _infer_now(self, prep: _Prepared) -> Inference | Exception | None:
        """The session call in this thread: the result, the model's exception, or None."""
        if prep.stack is None:
            return None
        try:
            return run_timed(self.estimator.estimate, prep.stack)
        except Exception as exc:  # a model failing at run time must not stop the daemon
            return exc

    def _advance(
        self, worker: InferenceWorker, inflight: deque[_InFlight], prep: _Prepared | None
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

    def _finish(self, prep: _Prepared, result: Inference | Exception | None) -> None:
        """Guard the estimates, publish one ``focus.estimate`` per frame and feed the loop."""
        m = self.metrics
        items = prep.items
        est = raw = clipped = None
        if isinstance(result, Exception):
            self.log.error("inference_failed", error=error_line(result))
            for it in items:
                if it.reason is None:
                    it.reason = INFERENCE
                    self._reject(INFERENCE)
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
                        self._reject(NONFINITE_ESTIMATE)
            # the guard acts in the model's own units: its valid range is measured there
            est, clipped = range_guard(raw, self.model.meta.valid_range_nm)
            clipped &= ~bad  # a rejected inf is not a range_clip
            if self.criteria.resample:
                raw, est = _to_frame_band(items, raw, est)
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
            latency = max(0.0, now - it.t_recv)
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

    def _prepare(
        self, rec: Received, pending: list[tuple[_Item, np.ndarray[Any, Any]]]
    ) -> _Item | None:
        """Decode and check one message; a frame that passes waits in ``pending``.

        Returns the object frame's item (passed or rejected), or None for a
        background frame or a message without a valid header. The pixel
        checks (saturation, then the window's flux) and the window come later,
        in :meth:`_windows`, with array operations over all frames of a shape.
        """
        try:
            header, pixels = decode_frame(rec.parts)
        except ProtocolError as exc:
            self._reject(exc.reason)
            ident = peek_frame_identity(rec.parts)
            if ident is None:
                return None
            seq, kind = ident
            self._track(seq)
            return _Item(seq, rec.t_recv, exc.reason, -1) if kind is FrameKind.OBJECT else None
        self._track(header.seq)
        if header.kind is FrameKind.BACKGROUND:
            self._background_frame(pixels)
            return None
        res = (
            self._resampling(header.band, header.pixscale_arcsec)
            if self.criteria.resample and header.band in self.criteria.accept_bands
            else None
        )
        reason = check_header(header, self.criteria, res)
        if reason is None and not self.background.usable_for(header.shape):
            reason = BACKGROUND
        if reason is None:
            item = _Item(header.seq, rec.t_recv, None, -1, res)
            pending.append((item, pixels))
            return item
        self._reject(reason)
        return _Item(header.seq, rec.t_recv, reason, -1)

    def _resampling(self, band: str, pixscale_arcsec: float) -> Resampling | None:
        """The rebinning of frames from ``band`` at ``pixscale_arcsec`` (None: refused)."""
        # to 6 significant digits: a header whose scale jitters in the last bits
        # must not log (and compute) a new rebinning for every frame
        key = (band, float(f"{pixscale_arcsec:.6g}"))
        if key in self._resamplings:
            return self._resamplings[key]
        res: Resampling | None
        try:
            res = resampling_to_model(
                self.model.meta, frame_band=band, frame_pixscale_arcsec=pixscale_arcsec
            )
        except SamplingError as exc:
            res = None
            self.log.warning(
                "resampling_refused", band=band, pixscale_arcsec=pixscale_arcsec, error=str(exc)
            )
        else:
            self.log.info(
                "resampling",
                band=band,
                pixscale_arcsec=pixscale_arcsec,
                zoom=res.zoom,
                focus_scale=res.focus_scale,
            )
        if len(self._resamplings) >= 64:  # a camera whose scale wanders: keep the memo small
            self._resamplings.clear()
        self._resamplings[key] = res
        return res

    def _windows(
        self, pending: list[tuple[_Item, np.ndarray[Any, Any]]]
    ) -> np.ndarray[Any, Any] | None:
        """Saturation check, windows and flux check of the header-checked frames.

        Frames of one shape and dtype are checked for saturation in one array
        operation and go through ``preprocess_batch`` in one call
        (bit-identical to ``preprocess`` per frame); a lone frame takes the
        per-frame path, which has less fixed overhead. Sets each item's
        ``index`` (its row in the returned ``(n, 1, w, w)`` stack, in arrival
        order) or its rejection reason (``internal`` for a frame whose
        preprocessing failed, as for a failure in :meth:`_prepare`).
        Returns None when no window passes.
        """
        w = self.criteria.window_px
        wins: list[np.ndarray[Any, Any] | None] = [None] * len(pending)
        groups: dict[tuple[tuple[int, ...], str, Resampling | None], list[int]] = {}
        for i, (it, px) in enumerate(pending):
            groups.setdefault((px.shape, px.dtype.str, it.resampling), []).append(i)
        for (_, _, res), rows in groups.items():
            stack = np.stack([pending[i][1] for i in rows])
            sat = saturated_rows(stack, self.criteria)
            # saturation at or below the limit flags every frame above it already
            wild = out_of_range_rows(stack, above=self.criteria.saturation_adu > MAX_PIXEL_ADU)
            live = []
            for i, is_sat, is_wild in zip(rows, sat.tolist(), wild.tolist(), strict=True):
                if is_sat or is_wild:
                    why = SATURATED if is_sat else PIXEL_RANGE
                    pending[i][0].reason = why
                    self._reject(why)
                else:
                    live.append(i)
            sat |= wild
            if len(live) > 1:
                try:
                    out = self.background.windows(
                        stack[~sat] if len(live) < len(rows) else stack, w, res
                    )
                except Exception:
                    pass  # one bad frame must not cost the group: redo it frame by frame
                else:
                    for k, i in enumerate(live):
                        wins[i] = out[k, 0]
                    continue
            for i in live:
                try:
                    wins[i] = self.background.window(pending[i][1], w, res)
                except Exception as exc:
                    self._frame_failed(exc)
                    pending[i][0].reason = INTERNAL
        found = [(j, win) for j, win in enumerate(wins) if win is not None]
        if not found:
            return None
        arr = np.stack([win for _, win in found])
        keep: list[int] = []
        for k, ((j, _), total) in enumerate(
            zip(found, window_totals_adu(arr).tolist(), strict=True)
        ):
            item = pending[j][0]
            reason = flux_reason(total, self.criteria)
            if reason is None:
                item.index = len(keep)
                keep.append(k)
            else:
                item.reason = reason
                item.index = -1
                self._reject(reason)
        if not keep:
            return None
        return arr[keep][:, np.newaxis] if len(keep) < len(arr) else arr[:, np.newaxis]

    def _frame_failed(self, exc: Exception) -> None:
        # a frame that trips an unforeseen error is rejected, never the daemon stopped
        self._reject(INTERNAL)
        error = repr(exc)[:200]
        # a systematic fault would fail every frame: log each distinct error once, and
        # leave the counting to the rejection summary (never one line per frame)
        if error not in self._failures_logged and len(self._failures_logged) < 100:
            self._failures_logged.add(error)
            self.log.error("frame_failed", error=error)

    @property
    def frames_rejected(self) -> int:
        """Object frames rejected since start, all reasons."""
        return sum(self._rejected_by_reason.values())

    def _reject(self, reason: str) -> None:
        self._rejected_by_reason[reason] += 1
        self.metrics.frames_rejected.labels(reason=reason).inc()
        self.summary.add(reason)

    def _track(self, seq: int) -> None:
        ev = self.seq.observe(seq)
        if ev.lost:
            self.metrics.frames_lost.inc(ev.lost)
        if ev.reset:
            self.metrics.source_resets.inc()
            self.log.warning("source_reset", seq=seq)

    def _background_frame(self, pixels: np.ndarray[Any, Any]) -> None:
        try:
            built = self.background.add(pixels)
        except BackgroundError as exc:
            # the previous master stays; the operator takes the background again
            self.log.error("background_refused", error=str(exc))
            return
        if built:
            assert self.background.background is not None
            self.log.info(
                "background_built",
                shape=list(self.background.background.shape),
                median_adu=float(np.median(self.background.background)),
            )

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

    def status(self) -> dict[str, Any]:
        """Reply fields of ``status`` (protocol section 3)."""
        meta = self.model.meta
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
            "rejected_by_reason": dict(self._rejected_by_reason.most_common()),
            "hold_cause": self.loop.auto_hold,
            "model": {
                "id": self.model.id,
                "band": meta.band,
                "pixscale": meta.pixscale_arcsec,
                "input_shape": list(meta.input_shape),
                "valid_range_nm": list(meta.valid_range_nm),
            },
        }

    def set_state(self, state: LoopState) -> dict[str, Any]:
        """``open``, ``close``, ``hold``."""
        self.loop.command(state)
        self._after_change(f"command {state}")
        self._persist()
        return {"state": str(self.loop.state), "offset_nm": self.loop.offset_nm}

    def reset(self) -> dict[str, Any]:
        """``reset``: offset back to 0."""
        self.loop.reset()
        self.metrics.offset_nm.set(0.0)
        self.log.info("offset_reset")
        self._persist()
        return {"state": str(self.loop.state), "offset_nm": self.loop.offset_nm}

    def set_params(self, gain: float | None, frames_per_update: int | None) -> dict[str, Any]:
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

    def start_background(self, frames: int) -> dict[str, Any]:
        """``background``: collect the next ``frames`` background frames."""
        limit = 10_000  # frames are held in memory until the median is taken
        if frames > limit:
            raise CommandRefusedError(f"frames must be <= {limit}, got {frames}")
        self.background.start(frames, self.clocks.mono() + self.cfg.runtime.background_timeout_s)
        self.log.info("background_started", frames=frames)
        return {"frames": frames}


def _failed_item(rec: Received) -> _Item | None:
    """The rejected item of an object frame whose handling raised (None if not one)."""
    try:
        ident = peek_frame_identity(rec.parts)
    except Exception:
        return None
    if ident is None or ident[1] is not FrameKind.OBJECT:
        return None
    return _Item(ident[0], rec.t_recv, INTERNAL, -1)


def _to_frame_band(
    items: list[_Item], raw: np.ndarray[Any, Any], est: np.ndarray[Any, Any]
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """Raw and guarded estimates times each frame's ``focus_scale`` (nm at its band)."""
    scale = np.ones(len(raw), dtype=np.float64)
    for it in items:
        if it.index >= 0 and it.reason is None and it.resampling is not None:
            scale[it.index] = it.resampling.focus_scale
    return raw * scale, est * scale


def _bind(make: Callable[[], Any], key: str, endpoint: str) -> Any:
    try:
        return make()
    except zmq.ZMQError as exc:
        raise DaemonStartError(f"endpoints.{key}: cannot bind {endpoint} ({exc})") from None
