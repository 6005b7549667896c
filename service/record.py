"""Record TRICK frames from the wire into FITS files that ``sim-bench replay`` can play.

Frames are collected into cubes, one per kind (objects and backgrounds go to
separate files, ``IMAGETYP`` OBJECT or BACKGROUND), and written with
:func:`service.fitswrite.write_frame_file` (atomic) when a cube reaches
``frames_per_file`` frames, when the frame format changes (shape, dtype,
band, pixel scale, exposure time) or when recording stops. Each file carries
a ``FRAMES`` table with the wire ``SEQ`` and exposure start ``TIME`` (s since
the epoch) and, when every frame of the file knew it, the true ``FOCUSNM``.

The directory is created with the first file. File names are
``<prefix>_<counter>_<kind>.fits`` with one counter for both
kinds, so sorted name order is the order in which the files were closed.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from service.fitsfiles import OBJECT_TYPE, FileHeader
from service.fitswrite import write_frame_file
from service.protocol import FrameHeader, FrameKind
from service.source import SequenceTracker


class RecordConfig(BaseModel):
    """Configuration of a recording."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    out_dir: Path = Field(description="Directory the files go to (created with the first file)")
    frames_per_file: int = Field(default=100, ge=1, le=100_000, description="Frames per cube")
    max_frames: int | None = Field(default=None, ge=1, description="Stop after this many frames")
    prefix: str = Field(default="rec", pattern=r"^[A-Za-z0-9_.-]+$", description="File prefix")


def _format_key(h: FrameHeader) -> tuple[Any, ...]:
    return (h.shape, h.dtype, h.band, h.pixscale_arcsec, h.exptime_s)


@dataclass
class _Cube:
    headers: list[FrameHeader] = field(default_factory=list)
    pixels: list[npt.NDArray[Any]] = field(default_factory=list)


def utc_iso(t_s: float) -> str:
    """ISO 8601 UTC of a Unix time (s since the epoch), for ``DATE-OBS``."""
    return dt.datetime.fromtimestamp(t_s, tz=dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3]


class Recorder:
    """Buffers frames per kind and writes them as FITS cubes.

    State: the open cube of each kind, the file counter, frame and gap counts.
    Lost frames are counted by the daemon's :class:`service.source.SequenceTracker`,
    so a corrupt or renumbered ``seq`` is a source reset, not 2**63 lost frames.
    """

    def __init__(self, config: RecordConfig) -> None:
        if config.out_dir.exists() and not config.out_dir.is_dir():
            raise ValueError(f"out_dir {config.out_dir} is not a directory")
        self.config = config
        self._cubes: dict[FrameKind, _Cube] = {k: _Cube() for k in FrameKind}
        self._counter = 0
        self._seq = SequenceTracker()
        self.frames = 0
        self.lost = 0
        self.files: list[Path] = []

    @property
    def done(self) -> bool:
        """True once ``max_frames`` frames are in."""
        return self.config.max_frames is not None and self.frames >= self.config.max_frames

    def seen(self, seq: int) -> None:
        """Count the ``seq`` of a frame that arrived but is not recorded (an invalid one).

        As in the daemon, a frame that came is not lost, whatever was wrong with it.
        """
        if not self.done:
            self.lost += self._seq.observe(seq).lost

    def add(self, header: FrameHeader, pixels: npt.NDArray[Any]) -> list[Path]:
        """Take one frame; returns the files written because of it."""
        if self.done:
            return []
        self.seen(header.seq)
        written: list[Path] = []
        cube = self._cubes[header.kind]
        if cube.headers and _format_key(cube.headers[0]) != _format_key(header):
            written += self._write(header.kind)
            cube = self._cubes[header.kind]
        cube.headers.append(header)
        cube.pixels.append(np.array(pixels, copy=True))
        self.frames += 1
        if len(cube.headers) >= self.config.frames_per_file:
            written += self._write(header.kind)
        return written

    def flush(self) -> list[Path]:
        """Write the partial cubes (at the end of a recording)."""
        written: list[Path] = []
        for kind in FrameKind:
            written += self._write(kind)
        return written

    def _write(self, kind: FrameKind) -> list[Path]:
        cube = self._cubes[kind]
        if not cube.headers:
            return []
        first = cube.headers[0]
        self._counter += 1
        path = self.config.out_dir / f"{self.config.prefix}_{self._counter:06d}_{kind}.fits"
        extra: dict[str, Any] = {}
        if first.source is not None:
            extra["SOURCE"] = first.source[:60]
        header = FileHeader(
            # the FITS keyword's spelling of the wire kind: OBJECT or BACKGROUND
            imagetyp=OBJECT_TYPE if kind is FrameKind.OBJECT else str(kind).upper(),
            exptime_s=first.exptime_s,
            band=first.band,
            pixscale_arcsec=first.pixscale_arcsec,
            date_obs=utc_iso(first.t),
            extra=extra,
        )
        table: dict[str, npt.ArrayLike] = {
            "SEQ": np.array([h.seq for h in cube.headers], dtype=np.int64),
            "TIME": np.array([h.t for h in cube.headers], dtype=np.float64),
        }
        focus = [h.focus_nm for h in cube.headers]
        if all(f is not None for f in focus):
            table["FOCUSNM"] = np.array(focus, dtype=np.float64)
        data = np.stack(cube.pixels).astype(np.dtype(first.dtype).newbyteorder("="))
        # created only now, so a recording that never got a frame leaves no empty directory
        self.config.out_dir.mkdir(parents=True, exist_ok=True)
        write_frame_file(path, data, header, table)
        self._cubes[kind] = _Cube()
        self.files.append(path)
        return [path]
