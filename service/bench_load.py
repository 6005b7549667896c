"""The benchmark's load: frames to send, paced sending, and the estimates' receipt.

The sending side builds wire messages from templates (synthetic stars the
size of the model window, or the frames of a recorded FITS ramp) and
publishes them on an absolute monotonic schedule, so pacing errors never
accumulate into drift. The receiving side records, for every ``frame_seq``,
when its ``focus.estimate`` came, its own latency and its rejection reason.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zmq

from service.model_meta import ModelMetadata
from service.outgoing import OutgoingFrame
from service.protocol import EstimateMsg, FrameKind, ProtocolError, decode_published

Clock = Callable[[], float]


class BenchError(RuntimeError):
    """The benchmark could not run (no daemon answering, no frames...); one line."""


# --------------------------------------------------------------------------- frames


def synthetic_templates(
    meta: ModelMetadata, rng: np.random.Generator, *, n: int = 16, exptime_s: float = 0.01
) -> list[OutgoingFrame]:
    """``n`` noisy star frames the size of the model window, in uint16 ADU.

    An elliptical Gaussian star (the diversity astigmatism makes real
    spots elongated) of about 2e5 ADU total on a 1000 ADU bias with Gaussian
    read noise, centred within a pixel of the middle so the window search has
    work to do. The physics does not matter here, only that the daemon treats
    them like real frames (none saturated, none below the flux floor).
    """
    ny, nx = meta.input_shape
    yy, xx = np.mgrid[0:ny, 0:nx].astype(np.float64)
    out = []
    for _ in range(n):
        cy, cx = ny / 2 + rng.uniform(-1, 1), nx / 2 + rng.uniform(-1, 1)
        sy, sx = rng.uniform(1.5, 3.0), rng.uniform(1.5, 3.0)
        star = np.exp(-0.5 * (((yy - cy) / sy) ** 2 + ((xx - cx) / sx) ** 2))
        star *= 2e5 / star.sum()
        img = 1000.0 + star + rng.normal(0.0, 5.0, size=star.shape)
        out.append(
            OutgoingFrame(
                pixels=np.clip(np.rint(img), 0, 65535).astype("<u2"),
                kind=FrameKind.OBJECT,
                band=meta.band,
                pixscale_arcsec=meta.pixscale_arcsec,
                exptime_s=exptime_s,
            )
        )
    return out


def fits_templates(directory: Path, *, max_frames: int = 2000) -> list[OutgoingFrame]:
    """Object frames of a recorded ramp or data set (``fits-frames.md``), in file order."""
    from service.fitsfiles import FitsLayoutError
    from service.fitsread import split_directory
    from service.outgoing import file_frames, wire_dtype

    try:
        _, objects = split_directory(directory)
    except FitsLayoutError as exc:
        raise BenchError(f"--data {directory}: {exc}") from None
    out: list[OutgoingFrame] = []
    for f in objects:
        for frame in file_frames(f):
            if len(out) >= max_frames:
                return out
            # in the wire dtype now (FITS is big-endian), not once per send in the paced loop
            wire = np.ascontiguousarray(frame.pixels, dtype=wire_dtype(frame.pixels.dtype))
            out.append(dataclasses.replace(frame, pixels=wire))
    if not out:
        raise BenchError(f"--data {directory}: no OBJECT frames")
    return out


def frame_parts(tpl: OutgoingFrame, seq: int, t: float) -> list[bytes]:
    """The wire message of ``tpl`` with sequence number ``seq`` and time ``t`` (s)."""
    return tpl.parts(seq=seq, t=t, source="focusloop-bench")


# --------------------------------------------------------------------------- receive


class EstimateCollector:
    """Receives ``focus.estimate`` in a thread and records when each ``frame_seq`` came.

    Parameters
    ----------
    sock
        A SUB socket already connected to the daemon's results endpoint.
    clock
        Monotonic clock shared with the publisher (send-to-receive latency).
    on_estimate
        Called (in the receiver thread) after each recorded estimate.
    """

    def __init__(
        self,
        sock: zmq.Socket[Any],
        *,
        clock: Clock = time.monotonic,
        on_estimate: Callable[[], None] | None = None,
    ) -> None:
        self._sock = sock
        self._clock = clock
        self._on_estimate = on_estimate
        self.recv_s: dict[int, float] = {}
        self.latency_s: dict[int, float] = {}
        self.reason: dict[int, str | None] = {}
        self.invalid = 0
        self.first = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-collector", daemon=True)

    def start(self) -> None:
        """Start receiving in a thread of its own."""
        self._thread.start()

    def stop(self) -> None:
        """Stop the receiving thread (waits up to 5 s for it)."""
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._sock.poll(20):
                self.receive_ready()

    def receive_ready(self) -> int:
        """Record every message already waiting; returns how many estimates came.

        The thread calls it; so does the closed-loop run, in its own thread,
        after :meth:`stop` (a ZeroMQ socket belongs to one thread at a time).
        """
        n = 0
        while True:
            try:
                parts = self._sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return n
            now = self._clock()
            try:
                msg = decode_published(parts)
            except ProtocolError:
                self.invalid += 1
                continue
            if not isinstance(msg, EstimateMsg):
                continue
            self.recv_s[msg.frame_seq] = now
            self.latency_s[msg.frame_seq] = msg.latency_s
            self.reason[msg.frame_seq] = None if msg.accepted else (msg.reason or "?")
            self.first.set()
            n += 1
            if self._on_estimate is not None:
                self._on_estimate()


# --------------------------------------------------------------------------- send


def publish_paced(
    sock: zmq.Socket[Any],
    templates: Sequence[OutgoingFrame],
    *,
    seq0: int,
    n_frames: int,
    rate_hz: float,
    clock: Clock = time.monotonic,
    wall: Clock = time.time,
    sleep: Callable[[float], None] = time.sleep,
    permits: threading.Semaphore | None = None,
    progress: Callable[[int], None] | None = None,
) -> tuple[npt.NDArray[np.float64], int]:
    """Send ``n_frames`` frames with seq ``seq0 ...``; return their send times and late count.

    Frame i is due at ``t0 + i / rate_hz`` (absolute schedule on the monotonic
    clock: a late frame does not delay the ones after it). A frame sent more
    than one period after its due time counts as late. With ``rate_hz = 0``
    each send first takes one of ``permits`` (released per estimate), giving
    up after 50 ms so that a lost frame cannot stall the run.
    """
    send_s = np.empty(n_frames, dtype=np.float64)
    period_s = 1.0 / rate_hz if rate_hz > 0 else 0.0
    late = 0
    t0 = clock()
    for i in range(n_frames):
        if rate_hz > 0:
            due = t0 + i * period_s
            wait = due - clock()
            if wait > 0:
                sleep(wait)
            elif -wait > period_s:
                late += 1
        elif permits is not None:
            permits.acquire(timeout=0.05)
        parts = frame_parts(templates[i % len(templates)], seq0 + i, wall())
        send_s[i] = clock()
        sock.send_multipart(parts, copy=False)
        if progress is not None and i % 1000 == 0:
            progress(i)
    return send_s, late
