"""Replay a FITS directory (ramp, recording, data set) as TRICK frames.

The files follow ``fits-frames.md`` and are read into
:class:`~service.outgoing.OutgoingFrame` by
:func:`service.outgoing.directory_frames`. Background files go out first, so that
a daemon asked to build its master from the next N background frames gets
them before the star; then the object files, in sorted name order, one frame
per message. Header fields come from the file keywords (``FILTER``,
``PIXSCALE``, ``EXPTIME``); ``focus_nm`` from the ``FRAMES`` table or the
``FOCUSNM`` keyword when the file knows it. ``t`` is the time of publication
(not the recorded time): a replay is a new exposure sequence as far as the
daemon's staleness guard is concerned. The reader refuses what the protocol
forbids on the wire (NaN or infinite pixels, an infinite ``FOCUSNM``) with
one line naming the file, before anything is sent.

ZeroMQ PUB/SUB drops what is sent before a subscriber has connected (the
"slow joiner"), so the publisher waits ``startup_delay_s`` after binding
before the first frame.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence

from pydantic import BaseModel, ConfigDict, Field

from service.outgoing import OutgoingFrame
from service.protocol import DEFAULT_FRAME_ENDPOINT

# re-exported: the clock was defined here first
from sim_bench.pacing import Clock as Clock
from sim_bench.pacing import Ticker

log = logging.getLogger("sim_bench.replay")


class ReplayConfig(BaseModel):
    """Configuration of a replay."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    rate_hz: float = Field(default=20.0, gt=0.0, le=10_000.0, description="Frames per second")
    loop: bool = Field(default=False, description="Repeat the directory until stopped")
    endpoint: str = Field(default=DEFAULT_FRAME_ENDPOINT, description="PUB endpoint to bind")
    startup_delay_s: float = Field(
        default=1.0, ge=0.0, le=60.0, description="Wait after bind for subscribers (slow joiner)"
    )
    source: str = Field(default="sim-bench-replay", description="Source name in the headers")


def replay(
    frames: Sequence[OutgoingFrame],
    *,
    config: ReplayConfig,
    send: Callable[[list[bytes]], object],
    stop: threading.Event,
    clock: Clock | None = None,
    progress: Callable[[int], object] | None = None,
) -> int:
    """Publish ``frames`` at ``config.rate_hz`` through ``send(parts)``.

    Parameters
    ----------
    frames
        Frames in replay order (see :func:`service.outgoing.directory_frames`).
    config
        Rate, looping and start-up delay.
    send
        Callable taking the multipart message (a bound PUB socket's
        ``send_multipart``).
    stop
        Set to stop early (Ctrl-C, SIGTERM).
    clock
        Time source; the system clock by default.
    progress
        Optional callable ``progress(n_sent)`` called after each frame.

    Returns
    -------
    The number of frames published.
    """
    clk = clock or Clock()
    if not frames:
        return 0
    if clk.sleep(config.startup_delay_s, stop):
        return 0
    ticker = Ticker(clk, period_s=1.0 / config.rate_hz, start_s=clk.monotonic())
    seq = 0
    behind_logged = False
    while not stop.is_set():
        for fr in frames:
            if stop.is_set():
                break
            send(fr.parts(seq=seq, t=clk.time(), source=config.source))
            seq += 1
            if progress is not None:
                progress(seq)
            if ticker.wait(stop):
                break
            if ticker.behind_at_s is not None and not behind_logged:
                log.warning(
                    "replay cannot keep up with %.1f Hz; publishing as fast as it can",
                    config.rate_hz,
                )
                behind_logged = True
        if not config.loop:
            break
    return seq
