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
import time
from collections.abc import Sequence
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from service.outgoing import OutgoingFrame
from service.protocol import DEFAULT_FRAME_ENDPOINT

log = logging.getLogger("sim_bench.replay")


class ReplayConfig(BaseModel):
    """Configuration of a replay."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rate_hz: float = Field(default=20.0, gt=0.0, le=10_000.0, description="Frames per second")
    loop: bool = Field(default=False, description="Repeat the directory until stopped")
    endpoint: str = Field(default=DEFAULT_FRAME_ENDPOINT, description="PUB endpoint to bind")
    startup_delay_s: float = Field(
        default=1.0, ge=0.0, le=60.0, description="Wait after bind for subscribers (slow joiner)"
    )
    source: str = Field(default="sim-bench-replay", description="Source name in the headers")


class Clock:
    """Wall and monotonic clocks and sleeping, injectable for tests."""

    def time(self) -> float:
        return time.time()

    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float, stop: threading.Event) -> bool:
        """Sleep up to ``seconds``; return True if ``stop`` was set meanwhile."""
        return stop.wait(max(seconds, 0.0))


def replay(
    frames: Sequence[OutgoingFrame],
    *,
    config: ReplayConfig,
    send: Any,
    stop: threading.Event,
    clock: Clock | None = None,
    progress: Any = None,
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
    period_s = 1.0 / config.rate_hz
    seq = 0
    next_t = clk.monotonic()
    behind_logged = False
    while not stop.is_set():
        for fr in frames:
            if stop.is_set():
                break
            send(fr.parts(seq=seq, t=clk.time(), source=config.source))
            seq += 1
            if progress is not None:
                progress(seq)
            next_t += period_s
            wait_s = next_t - clk.monotonic()
            if wait_s < -period_s:
                if not behind_logged:
                    log.warning(
                        "replay cannot keep up with %.1f Hz; publishing as fast as it can",
                        config.rate_hz,
                    )
                    behind_logged = True
                next_t = clk.monotonic()
            elif clk.sleep(wait_s, stop):
                break
        if not config.loop:
            break
    return seq
