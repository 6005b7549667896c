"""Frame intake: a micro-batch of messages in, checked model windows out.

Everything the daemon does to a frame before the model: decode it
(:func:`~service.protocol.decode_frame`), track its sequence number, hand a
background frame to the :class:`~service.background.BackgroundStore`, check
the header (:func:`~service.frames.check_header`), then, with array
operations over all frames of one shape, the pixels (saturation, range),
the window (background subtraction and extraction, the function training
uses) and the window's flux. Every object frame comes out as an
:class:`Item`, accepted (its row in the window stack) or rejected (its
reason); the daemon publishes one estimate per item, in arrival order.

:class:`Rejections` counts the rejections for the metrics, the rate-limited
summary log and the ``status`` reply, so that the reasons set here and
those set after the model (``inference``, ``nonfinite_estimate``) are
counted in one place.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from service.background import BackgroundError, BackgroundStore
from service.frames import (
    BACKGROUND,
    INTERNAL,
    MAX_PIXEL_ADU,
    PIXEL_RANGE,
    SATURATED,
    FrameCriteria,
    check_header,
    flux_reason,
    out_of_range_rows,
    saturated_rows,
    window_totals_adu,
)
from service.logs import Logger, RejectionSummary
from service.metrics import Metrics
from service.model_meta import ModelMetadata
from service.protocol import FrameKind, ProtocolError, decode_frame, peek_frame_identity
from service.sampling import Resampling, SamplingError, resampling_to_model
from service.source import Received, SequenceTracker

# Distinct unforeseen errors logged in full; after that they are only counted.
MAX_LOGGED_FAILURES = 100
# Cameras whose rebinning is memoised; a camera whose scale wanders clears it.
MAX_RESAMPLINGS = 64
# Least time between two source_reset log lines, s (each line counts the resets).
RESET_LOG_INTERVAL_S = 10.0


@dataclass(kw_only=True)
class Item:
    """One object frame of a batch, in arrival order."""

    seq: int
    t_recv_s: float  # s since the epoch, when the message was received
    reason: str | None  # None: accepted so far
    index: int  # row in the batch's window stack, -1 if rejected
    resampling: Resampling | None = None  # model.resample: the frame camera's


@dataclass
class Prepared:
    """A decoded, checked micro-batch: its object frames and the accepted ones' windows."""

    items: list[Item]
    stack: npt.NDArray[np.float32] | None  # (n, 1, w, w), row = Item.index; None if n = 0


class Rejections:
    """Rejected frames, counted by reason (metrics, summary log, ``status``).

    Object frames, and background frames that do not decode or that a
    running collection cannot take (their header fails the object frames'
    checks).

    Parameters
    ----------
    metrics
        The daemon's metrics (``focusloop_frames_rejected_total{reason}``).
    summary
        The rate-limited summary log of rejections.
    log
        Structured logger, for unforeseen errors (each distinct one logged once).
    """

    def __init__(self, metrics: Metrics, summary: RejectionSummary, log: Logger) -> None:
        self._metrics = metrics
        self._summary = summary
        self._log = log
        self.by_reason: Counter[str] = Counter()  # since start
        self._failures_logged: set[str] = set()

    @property
    def total(self) -> int:
        """Frames rejected since start, all reasons (see the class)."""
        return sum(self.by_reason.values())

    def reject(self, reason: str) -> None:
        """Count one rejected frame (no logging: hot path)."""
        self.by_reason[reason] += 1
        self._metrics.frames_rejected.labels(reason=reason).inc()
        self._summary.add(reason)

    def failed(self, exc: Exception) -> None:
        """Count a frame that tripped an unforeseen error as ``internal``."""
        # a frame that trips an unforeseen error is rejected, never the daemon stopped
        self.reject(INTERNAL)
        error = repr(exc)[:200]
        # a systematic fault would fail every frame: log each distinct error once, and
        # leave the counting to the rejection summary (never one line per frame)
        if error not in self._failures_logged and len(self._failures_logged) < MAX_LOGGED_FAILURES:
            self._failures_logged.add(error)
            self._log.error("frame_failed", error=error)


class FrameIntake:
    """Decodes and checks micro-batches and cuts their windows.

    Parameters
    ----------
    criteria
        What a frame must be for the model (band, pixel scale, window, limits).
    meta
        The model's metadata, for the rebinning of other cameras (``model.resample``).
    background
        The master background, and the collection of a new one.
    rejections
        Where rejections are counted.
    metrics
        The daemon's metrics (lost frames, source resets).
    log
        Structured logger.
    """

    def __init__(
        self,
        criteria: FrameCriteria,
        meta: ModelMetadata,
        *,
        background: BackgroundStore,
        rejections: Rejections,
        metrics: Metrics,
        log: Logger,
    ) -> None:
        self.criteria = criteria
        self._meta = meta
        self._background = background
        self._rejections = rejections
        self._metrics = metrics
        self._log = log
        self.seq = SequenceTracker()
        self._resets_unlogged = 0  # source resets since the last source_reset line
        self._reset_logged_s = -math.inf
        # model.resample: each camera's rebinning, found once (None: refused)
        self._resamplings: dict[tuple[str, float], Resampling | None] = {}

    def prepare(self, batch: list[Received]) -> Prepared | None:
        """Decode and check a micro-batch and cut its windows (None: no object frame).

        A background frame that a collection takes first has the frames
        before it cut (:meth:`_flush`): should it complete a new master, that
        master applies to the frames after it only, as if each frame had
        been handled on arrival.
        """
        items: list[Item] = []
        pending: list[tuple[Item, np.ndarray[Any, Any]]] = []
        stacks: list[np.ndarray[Any, Any]] = []
        for rec in batch:
            try:
                item = self._decode(rec, pending, stacks)
            except Exception as exc:
                self._rejections.failed(exc)
                item = failed_item(rec)
            if item is not None:
                items.append(item)
        self._flush(pending, stacks)
        if not items:
            return None
        stack = None if not stacks else stacks[0] if len(stacks) == 1 else np.concatenate(stacks)
        return Prepared(items=items, stack=stack)

    def _flush(
        self, pending: list[tuple[Item, np.ndarray[Any, Any]]], stacks: list[np.ndarray[Any, Any]]
    ) -> None:
        """Cut the windows of ``pending`` now, with the current master; append them to ``stacks``.

        Each accepted item's ``index`` becomes its row in the concatenation
        of ``stacks``.
        """
        if not pending:
            return
        stack = self._windows(pending)
        if stack is not None:
            offset = sum(len(s) for s in stacks)
            if offset:
                for it, _ in pending:
                    if it.index >= 0:
                        it.index += offset
            stacks.append(stack)
        pending.clear()

    def _decode(
        self,
        rec: Received,
        pending: list[tuple[Item, np.ndarray[Any, Any]]],
        stacks: list[np.ndarray[Any, Any]],
    ) -> Item | None:
        """Decode and check one message; a frame that passes waits in ``pending``.

        Returns the object frame's item (passed or rejected), or None for a
        background frame or a message without a valid header. The pixel
        checks (saturation, then the window's flux) and the window come later,
        in :meth:`_windows`, with array operations over all frames of a shape.
        A background frame goes to a running collection only if its header
        passes the object frames' checks (shape, band, pixel scale): a master
        of another camera would lock every object frame out
        (``background_shape``). It is counted with its reason otherwise.
        """
        reject = self._rejections.reject
        try:
            header, pixels = decode_frame(rec.parts)
        except ProtocolError as exc:
            reject(exc.reason)
            ident = peek_frame_identity(rec.parts)
            if ident is None:
                return None
            seq, kind = ident
            self._track(seq, rec.t_recv_s)
            if kind is not FrameKind.OBJECT:
                return None
            return Item(seq=seq, t_recv_s=rec.t_recv_s, reason=exc.reason, index=-1)
        self._track(header.seq, rec.t_recv_s)
        crit = self.criteria
        res = (
            self.resampling(header.band, header.pixscale_arcsec)
            if crit.resample and header.band in crit.accept_bands
            else None
        )
        reason = check_header(header, crit, res)
        if header.kind is FrameKind.BACKGROUND:
            if self._background.pending:
                if reason is not None:
                    reject(reason)
                    return None
                self._flush(pending, stacks)
                self._background_frame(pixels)
            return None
        if reason is None and not self._background.usable_for(header.shape):
            reason = BACKGROUND
        if reason is None:
            item = Item(
                seq=header.seq, t_recv_s=rec.t_recv_s, reason=None, index=-1, resampling=res
            )
            pending.append((item, pixels))
            return item
        reject(reason)
        return Item(seq=header.seq, t_recv_s=rec.t_recv_s, reason=reason, index=-1)

    def resampling(self, band: str, pixscale_arcsec: float) -> Resampling | None:
        """The rebinning of frames from ``band`` at ``pixscale_arcsec`` (None: refused)."""
        # to 6 significant digits: a header whose scale jitters in the last bits
        # must not log (and compute) a new rebinning for every frame
        key = (band, float(f"{pixscale_arcsec:.6g}"))
        if key in self._resamplings:
            return self._resamplings[key]
        res: Resampling | None
        try:
            res = resampling_to_model(
                self._meta, frame_band=band, frame_pixscale_arcsec=pixscale_arcsec
            )
        except SamplingError as exc:
            res = None
            self._log.warning(
                "resampling_refused", band=band, pixscale_arcsec=pixscale_arcsec, error=str(exc)
            )
        else:
            self._log.info(
                "resampling",
                band=band,
                pixscale_arcsec=pixscale_arcsec,
                zoom=res.zoom,
                focus_scale=res.focus_scale,
            )
        if len(self._resamplings) >= MAX_RESAMPLINGS:
            self._resamplings.clear()
        self._resamplings[key] = res
        return res

    def _windows(
        self, pending: list[tuple[Item, np.ndarray[Any, Any]]]
    ) -> np.ndarray[Any, Any] | None:
        """Saturation check, windows and flux check of the header-checked frames.

        Frames of one shape and dtype are checked for saturation in one array
        operation and go through ``preprocess_batch`` in one call
        (bit-identical to ``preprocess`` per frame); a lone frame takes the
        per-frame path, which has less fixed overhead. Sets each item's
        ``index`` (its row in the returned ``(n, 1, w, w)`` stack, in arrival
        order) or its rejection reason (``internal`` for a frame whose
        preprocessing failed, as for a failure in :meth:`_decode`).
        Returns None when no window passes.
        """
        crit = self.criteria
        reject = self._rejections.reject
        w = crit.window_px
        wins: list[np.ndarray[Any, Any] | None] = [None] * len(pending)
        groups: dict[tuple[tuple[int, ...], str, Resampling | None], list[int]] = {}
        for i, (it, px) in enumerate(pending):
            groups.setdefault((px.shape, px.dtype.str, it.resampling), []).append(i)
        for (_, _, res), rows in groups.items():
            stack = np.stack([pending[i][1] for i in rows])
            sat = saturated_rows(stack, crit)
            # saturation at or below the limit flags every frame above it already
            wild = out_of_range_rows(stack, above=crit.saturation_adu > MAX_PIXEL_ADU)
            live = []
            for i, is_sat, is_wild in zip(rows, sat.tolist(), wild.tolist(), strict=True):
                if is_sat or is_wild:
                    why = SATURATED if is_sat else PIXEL_RANGE
                    pending[i][0].reason = why
                    reject(why)
                else:
                    live.append(i)
            sat |= wild
            if len(live) > 1:
                try:
                    out = self._background.windows(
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
                    wins[i] = self._background.window(pending[i][1], w, res)
                except Exception as exc:
                    self._rejections.failed(exc)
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
            reason = flux_reason(total, crit)
            if reason is None:
                item.index = len(keep)
                keep.append(k)
            else:
                item.reason = reason
                item.index = -1
                reject(reason)
        if not keep:
            return None
        return arr[keep][:, np.newaxis] if len(keep) < len(arr) else arr[:, np.newaxis]

    def _track(self, seq: int, t_s: float) -> None:
        ev = self.seq.observe(seq)
        if ev.lost:
            self._metrics.frames_lost.inc(ev.lost)
        if ev.reset:
            self._metrics.source_resets.inc()
            # a source whose seq is stuck resets on every frame: never one line per frame
            self._resets_unlogged += 1
            if t_s - self._reset_logged_s >= RESET_LOG_INTERVAL_S:
                self._log.warning("source_reset", seq=seq, resets=self._resets_unlogged)
                self._resets_unlogged = 0
                self._reset_logged_s = t_s

    def _background_frame(self, pixels: np.ndarray[Any, Any]) -> None:
        try:
            built = self._background.add(pixels)
        except BackgroundError as exc:
            # the previous master stays; the operator takes the background again
            self._metrics.backgrounds_refused.inc()
            self._log.error("background_refused", error=str(exc))
            return
        master = self._background.background
        if built and master is not None:
            self._log.info(
                "background_built",
                shape=list(master.shape),
                median_adu=float(np.median(master)),
            )


def failed_item(rec: Received) -> Item | None:
    """The rejected item of an object frame whose handling raised (None if not one)."""
    try:
        ident = peek_frame_identity(rec.parts)
    except Exception:
        return None
    if ident is None or ident[1] is not FrameKind.OBJECT:
        return None
    return Item(seq=ident[0], t_recv_s=rec.t_recv_s, reason=INTERNAL, index=-1)


def to_frame_band(
    items: list[Item], raw_nm: npt.NDArray[np.float64], est_nm: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Raw and guarded estimates (nm at the model's band) times each frame's ``focus_scale``.

    Returns them in nm at each frame's band.
    """
    scale = np.ones(len(raw_nm), dtype=np.float64)
    for it in items:
        if it.index >= 0 and it.reason is None and it.resampling is not None:
            scale[it.index] = it.resampling.focus_scale
    return raw_nm * scale, est_nm * scale
