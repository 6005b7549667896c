"""The live simulated bench: a TRICK that publishes frames in real time.

Each tick the bench

1. applies the newest ``focus.offset`` from the daemon (the focus in the
   frames is the sodium focus minus the applied offset, conventions.md);
   an offset that is not finite or beyond :data:`MAX_OFFSET_NM`, or a
   message that cannot be decoded, is ignored and counted, with one warning
   per kind of problem, so that no message can stop the bench,
2. answers its small control socket (``background``: publish N background
   frames next; ``status``), a bench extension documented in docs/bench.md,
3. asks the drift model for the sodium focus at the compressed drift time,
   renders the next exposure with that focus from the exposure stream and
   publishes it as ``trick.frame`` with the true focus in ``focus_nm``,
4. logs the true residual to the truth log, so the loop can be scored,
5. sleeps until the next tick on the monotonic clock (if the simulator cannot
   keep up it says so and publishes as fast as it can).

Like the replay, it waits ``startup_delay_s`` after binding before the first
frame, so that subscribers that connect at start (the daemon) miss nothing.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter
from typing import TYPE_CHECKING, Any, Final, Protocol

import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from service.control_protocol import Command, decode_request, encode_reply
from service.outgoing import OutgoingFrame
from service.protocol import (
    DEFAULT_FRAME_ENDPOINT,
    DEFAULT_PUB_ENDPOINT,
    FrameKind,
    ProtocolError,
    decode_offset,
)
from service.sodium import SODIUM_MAX_M, SODIUM_MIN_M
from sim_bench.bench_endpoint import DEFAULT_BENCH_CONTROL_ENDPOINT
from sim_bench.drift import Drift, in_sodium_range
from sim_bench.pacing import Clock, Ticker
from sim_bench.units import M_PER_KM

if TYPE_CHECKING:
    from sim_bench.live_sockets import BenchSockets
    from sim_bench.truthlog import TruthLog

log = logging.getLogger("sim_bench.live")

# Largest |offset_nm| the bench applies, nm RMS. The 88-92 km sodium range the
# model was trained on is about +-1100 nm and the whole 80-100 km layer -4800..+6000 nm, so a
# real loop never asks for more. Beyond about 15,000 nm of focus the simulated
# PSF (160 px pupil, H band) aliases on its Fourier grid: the window's flux,
# which falls steadily up to there, rises again as light wraps back in; and
# beyond ~3e47 nm the float32 OPD overflows and the photon draw raises. 10,000 nm
# is nine times the sodium range and still short of the aliasing.
MAX_OFFSET_NM: Final = 10_000.0


class ExposureSource(Protocol):
    """What the bench needs from ``sim_bench.stream.ExposureStream``."""

    @property
    def band(self) -> str: ...

    @property
    def pixscale_arcsec(self) -> float: ...

    @property
    def exptime_s(self) -> float: ...

    def next_exposure(self, focus_nm: float) -> tuple[npt.NDArray[Any], dict[str, Any]]: ...

    def background(self) -> npt.NDArray[Any]: ...


class LiveConfig(BaseModel):
    """Configuration of the live bench."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    rate_hz: float = Field(default=10.0, gt=0.0, le=10_000.0, description="Frames per second")
    frames_endpoint: str = Field(default=DEFAULT_FRAME_ENDPOINT, description="PUB bind")
    offsets_endpoint: str | None = Field(
        default=DEFAULT_PUB_ENDPOINT, description="Daemon PUB to connect to (None: no feedback)"
    )
    control_endpoint: str | None = Field(
        default=DEFAULT_BENCH_CONTROL_ENDPOINT, description="Bench REP bind (None: none)"
    )
    time_compression: float = Field(
        default=1.0, gt=0.0, le=1e6, description="Drift clock / wall clock"
    )
    background_every_s: float | None = Field(
        default=None, gt=0.0, description="Publish a background burst this often, s (None: never)"
    )
    background_frames: int = Field(default=20, ge=1, le=10_000, description="Frames per burst")
    duration_s: float | None = Field(default=None, gt=0.0, description="Stop after this, s")
    startup_delay_s: float = Field(
        default=1.0, ge=0.0, le=60.0, description="Wait after bind for subscribers (slow joiner)"
    )
    progress_every_s: float = Field(default=10.0, gt=0.0, description="Progress log period, s")
    source: str = Field(default="sim-bench", description="Source name in the frame headers")


def offset_problem(offset_nm: float) -> str | None:
    """Why the bench must not apply ``offset_nm`` (the kind of problem), or None if it may.

    Returns ``"non-finite"`` or ``"out-of-range"`` (beyond +-:data:`MAX_OFFSET_NM`).
    """
    if not math.isfinite(offset_nm):
        return "non-finite"
    if abs(offset_nm) > MAX_OFFSET_NM:
        return "out-of-range"
    return None


class LiveBench:
    """The publishing loop of the simulated bench (state: seq, offset, pending backgrounds).

    Parameters
    ----------
    config
        Rate, endpoints, time compression, background bursts, duration.
    stream
        Renders exposures for a given focus (``ExposureStream``).
    drift
        Sodium focus (nm RMS) versus drift time.
    sockets
        Bound/connected sockets (:func:`sim_bench.live_sockets.open_sockets`).
    truth
        Where to log the true residual (:mod:`sim_bench.truthlog`; None: no log).
    clock
        Time source (system clock by default).
    """

    def __init__(
        self,
        *,
        config: LiveConfig,
        stream: ExposureSource,
        drift: Drift,
        sockets: BenchSockets,
        truth: TruthLog | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.config = config
        self._stream = stream
        self._drift = drift
        self._sockets = sockets
        self._truth = truth
        self._clock = clock or Clock()
        self.seq = 0
        self.offset_nm = 0.0
        self.sodium_focus_nm = drift.focus_nm(0.0)
        self.pending_backgrounds = 0
        self.offsets_received = 0
        self.offsets_ignored: Counter[str] = Counter()
        self._warned_range = False

    # ----------------------------------------------------------------- inputs

    def poll_offsets(self) -> None:
        """Apply the newest ``focus.offset`` waiting on the SUB socket.

        A message that cannot be used is ignored (the offset stays as it was)
        and counted in :attr:`offsets_ignored` by kind; the first of each kind
        is logged, so that a daemon sending nonsense at 100 Hz does not flood
        the log. Nothing a message holds stops the bench.
        """
        sock = self._sockets.offsets
        if sock is None:
            return
        while sock.poll(0):
            parts = sock.recv_multipart()
            try:
                self._handle_offset(parts)
            except Exception as exc:  # a live bench must outlive any one message
                kind = type(exc).__name__
                self._ignore_offset(kind, f"cannot handle a focus.offset ({kind}: {exc})")

    def _handle_offset(self, parts: list[bytes]) -> None:
        """Decode one message and apply its offset if it is usable (state changes last)."""
        try:
            msg = decode_offset(parts)
        except ProtocolError as exc:
            self._ignore_offset("invalid", f"invalid focus.offset: {exc}")
            return
        problem = offset_problem(msg.offset_nm)
        if problem is not None:
            self._ignore_offset(
                problem,
                f"focus.offset seq {msg.seq}: offset_nm {msg.offset_nm:g} is not a finite "
                f"number within +-{MAX_OFFSET_NM:g} nm",
            )
            return
        self.offset_nm = float(msg.offset_nm)
        self.offsets_received += 1

    def _ignore_offset(self, kind: str, message: str) -> None:
        """Count an unusable message under ``kind``; log ``message`` for the first of a kind."""
        self.offsets_ignored[kind] += 1
        if self.offsets_ignored[kind] == 1:
            log.warning(
                "%s; not applied, the offset stays %.1f nm (further %r offsets are only counted)",
                message,
                self.offset_nm,
                kind,
            )

    def poll_control(self) -> None:
        """Answer at most one waiting control request."""
        sock = self._sockets.control
        if sock is None or not sock.poll(0):
            return
        raw = sock.recv()
        try:
            req = decode_request(raw)
        except ProtocolError as exc:
            sock.send(encode_reply(False, str(exc)))
            return
        if req.cmd is Command.BACKGROUND and req.frames is not None:
            self.pending_backgrounds += req.frames
            sock.send(encode_reply(True, frames=req.frames))
        elif req.cmd is Command.STATUS:
            sock.send(
                encode_reply(
                    True,
                    seq=self.seq,
                    offset_nm=self.offset_nm,
                    sodium_focus_nm=self.sodium_focus_nm,
                    rate_hz=self.config.rate_hz,
                    pending_backgrounds=self.pending_backgrounds,
                    offsets_ignored=sum(self.offsets_ignored.values()),
                )
            )
        else:
            sock.send(
                encode_reply(False, f"the bench supports only background and status, not {req.cmd}")
            )

    # ----------------------------------------------------------------- output

    def _publish(
        self, pixels: npt.NDArray[Any], kind: FrameKind, time_s: float, focus_nm: float | None
    ) -> None:
        frame = OutgoingFrame(
            pixels=pixels,
            kind=kind,
            band=self._stream.band,
            pixscale_arcsec=self._stream.pixscale_arcsec,
            exptime_s=self._stream.exptime_s,
            focus_nm=focus_nm,
        )
        self._sockets.frames.send_multipart(
            frame.parts(seq=self.seq, t=time_s, source=self.config.source)
        )
        self.seq += 1

    def step(self, drift_time_s: float) -> None:
        """Publish one frame: a pending background, else the next exposure."""
        time_s = self._clock.time()  # s since the epoch: the frame's timestamp
        self.sodium_focus_nm = self._drift.focus_nm(drift_time_s)
        if not self._warned_range and not in_sodium_range(self.sodium_focus_nm):
            log.warning(
                "sodium focus %.0f nm is outside the %g-%g km training range",
                self.sodium_focus_nm,
                SODIUM_MIN_M / M_PER_KM,  # m -> km
                SODIUM_MAX_M / M_PER_KM,
            )
            self._warned_range = True
        if self.pending_backgrounds > 0:
            self._publish(self._stream.background(), FrameKind.BACKGROUND, time_s, None)
            self.pending_backgrounds -= 1
            return
        focus_nm = self.sodium_focus_nm - self.offset_nm
        pixels, _truth = self._stream.next_exposure(focus_nm)
        if self._truth is not None:
            # logged before publishing: whoever sees the frame finds its row
            self._truth.write(
                time_s=time_s,
                sodium_focus_nm=self.sodium_focus_nm,
                offset_nm=self.offset_nm,
                seq=self.seq,
            )
        self._publish(pixels, FrameKind.OBJECT, time_s, focus_nm)

    def run(self, stop: threading.Event) -> int:
        """Publish until ``stop`` is set or the duration is over; returns frames published."""
        clk, cfg = self._clock, self.config
        # PUB/SUB drops what is sent before a subscriber has joined
        if clk.sleep(cfg.startup_delay_s, stop):
            return 0
        t0 = clk.monotonic()
        ticker = Ticker(clk, period_s=1.0 / cfg.rate_hz, start_s=t0)
        next_bg = t0 if cfg.background_every_s is not None else math.inf
        next_progress = t0 + cfg.progress_every_s
        behind_since: float | None = None
        log.info(
            "bench publishing %s-band frames at %.1f Hz on %s",
            self._stream.band,
            cfg.rate_hz,
            cfg.frames_endpoint,
        )
        while not stop.is_set():
            now = clk.monotonic()
            if cfg.duration_s is not None and now - t0 >= cfg.duration_s:
                break
            if now >= next_bg and cfg.background_every_s is not None:
                self.pending_backgrounds += cfg.background_frames
                next_bg += cfg.background_every_s
            self.poll_offsets()
            self.poll_control()
            self.step((now - t0) * cfg.time_compression)
            if now >= next_progress:
                log.info(
                    "seq %d, sodium %.1f nm, offset %.1f nm, residual %.1f nm, "
                    "%d offsets applied, %d ignored",
                    self.seq,
                    self.sodium_focus_nm,
                    self.offset_nm,
                    self.sodium_focus_nm - self.offset_nm,
                    self.offsets_received,
                    sum(self.offsets_ignored.values()),
                )
                next_progress += cfg.progress_every_s
            if ticker.wait(stop):
                break
            behind_at_s = ticker.behind_at_s
            # behind by more than a frame, the ticker restarts from now: say so once a minute
            if behind_at_s is not None and (
                behind_since is None or behind_at_s - behind_since > 60.0
            ):
                log.warning(
                    "simulator cannot keep up with %.1f Hz; publishing as fast as it can",
                    cfg.rate_hz,
                )
                behind_since = behind_at_s
        log.info("bench stopped after %d frames", self.seq)
        if self.offsets_ignored:
            kinds = ", ".join(f"{k} {n}" for k, n in sorted(self.offsets_ignored.items()))
            log.warning("ignored focus.offset messages: %s", kinds)
        return self.seq
