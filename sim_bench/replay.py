"""Replay a FITS directory (ramp, recording, data set) as TRICK frames.

The files follow ``fits-frames.md``. Background files go out first, so that
a daemon asked to build its master from the next N background frames gets
them before the star; then the object files, in sorted name order, one frame
per message. Header fields come from the file keywords (``FILTER``,
``PIXSCALE``, ``EXPTIME``); ``focus_nm`` from the ``FRAMES`` table or the
``FOCUSNM`` keyword when the file knows it. ``t`` is the time of publication
(not the recorded time): a replay is a new exposure sequence as far as the
daemon's staleness guard is concerned.

ZeroMQ PUB/SUB drops what is sent before a subscriber has connected (the
"slow joiner"), so the publisher waits ``startup_delay_s`` after binding
before the first frame.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from service.fitsfiles import FrameFile, split_directory
from service.protocol import DEFAULT_FRAME_ENDPOINT, FrameHeader, FrameKind, encode_frame

log = logging.getLogger("sim_bench.replay")

# Numpy dtype kind+size -> the protocol's little-endian wire dtypes. 8-bit
# integers widen to 16 bit; 64-bit integers go as float64 (exact below 2**53).
_WIRE_DTYPES: dict[tuple[str, int], str] = {
    ("u", 1): "<u2",
    ("u", 2): "<u2",
    ("i", 1): "<i2",
    ("i", 2): "<i2",
    ("u", 4): "<u4",
    ("i", 4): "<i4",
    ("u", 8): "<f8",
    ("i", 8): "<f8",
    ("f", 2): "<f4",
    ("f", 4): "<f4",
    ("f", 8): "<f8",
}


def wire_dtype(dtype: npt.DTypeLike) -> str:
    """The wire dtype that carries pixels of ``dtype`` without loss."""
    dt = np.dtype(dtype)
    try:
        return _WIRE_DTYPES[(dt.kind, dt.itemsize)]
    except KeyError:
        raise ValueError(f"pixel dtype {dt} has no wire dtype") from None


@dataclass(frozen=True)
class ReplayFrame:
    """One frame to publish, everything but ``seq`` and ``t``."""

    pixels: npt.NDArray[Any]
    kind: FrameKind
    band: str
    pixscale_arcsec: float
    exptime_s: float
    focus_nm: float | None
    origin: str

    def header(self, *, seq: int, t: float, source: str) -> FrameHeader:
        """The wire header of this frame as frame number ``seq`` published at ``t``."""
        return FrameHeader(
            seq=seq,
            t=t,
            exptime_s=self.exptime_s,
            shape=(int(self.pixels.shape[0]), int(self.pixels.shape[1])),
            dtype=wire_dtype(self.pixels.dtype),
            kind=self.kind,
            band=self.band,
            pixscale_arcsec=self.pixscale_arcsec,
            focus_nm=self.focus_nm,
            source=source,
        )


def file_frames(f: FrameFile) -> Iterator[ReplayFrame]:
    """The frames of one file, with their per-frame truth."""
    for i in range(f.n_frames):
        focus = f.focus_nm(i)
        yield ReplayFrame(
            pixels=f.data[i],
            kind=f.kind,
            band=f.header.band,
            pixscale_arcsec=f.header.pixscale_arcsec,
            exptime_s=f.header.exptime_s,
            focus_nm=None if focus is None or not np.isfinite(focus) else float(focus),
            origin=f"{f.path.name}[{i}]",
        )


def directory_frames(directory: Path) -> list[ReplayFrame]:
    """All frames of a directory in replay order: backgrounds first, then objects.

    Raises ``service.fitsfiles.FitsLayoutError`` (one line) for a bad file.
    """
    backgrounds, objects = split_directory(directory)
    frames = [fr for f in backgrounds for fr in file_frames(f)]
    frames += [fr for f in objects for fr in file_frames(f)]
    return frames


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
    frames: Sequence[ReplayFrame],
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
        Frames in replay order (see :func:`directory_frames`).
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
            header = fr.header(seq=seq, t=clk.time(), source=config.source)
            send(encode_frame(header, fr.pixels))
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
