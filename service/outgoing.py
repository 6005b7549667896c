"""Frames to publish: from FITS files (``fits-frames.md``) to wire messages (``protocol.md``).

One source of truth for everything that sends TRICK frames: the replay of a
recorded ramp (``sim-bench replay``), the live bench, and the daemon's
benchmark (``focusloop bench --data``). An :class:`OutgoingFrame` is a
frame's pixels and header fields other than ``seq`` and ``t``, which the
sender gives at publication; :func:`wire_dtype` picks the little-endian
wire dtype that carries the pixels without loss (FITS is big-endian).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from service.fitsfiles import FrameFile
from service.fitsread import split_directory
from service.protocol import FrameHeader, FrameKind, encode_frame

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
class OutgoingFrame:
    """One frame to publish, everything but ``seq`` and ``t``.

    Attributes
    ----------
    pixels
        ``(ny, nx)`` detector values, ADU, any dtype :func:`wire_dtype` takes.
    kind, band
        The header's ``kind`` and ``band``.
    pixscale_arcsec
        Pixel scale, arcsec/px.
    exptime_s
        Exposure time, s.
    focus_nm
        True focus, nm RMS, where the source knows it (simulations, ramps).
    origin
        Where the frame came from, for messages (``file.fits[3]``).
    """

    pixels: npt.NDArray[Any]
    kind: FrameKind
    band: str
    pixscale_arcsec: float
    exptime_s: float
    focus_nm: float | None = None
    origin: str = ""

    def header(self, *, seq: int, t: float, source: str) -> FrameHeader:
        """The wire header of this frame as frame number ``seq`` published at ``t`` (s)."""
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

    def parts(self, *, seq: int, t: float, source: str) -> list[bytes]:
        """The three-part wire message (pixels converted to the wire dtype)."""
        return encode_frame(self.header(seq=seq, t=t, source=source), self.pixels)


def file_frames(f: FrameFile) -> Iterator[OutgoingFrame]:
    """The frames of one file, with their per-frame truth."""
    for i in range(f.n_frames):
        yield OutgoingFrame(
            pixels=f.data[i],
            kind=f.kind,
            band=f.header.band,
            pixscale_arcsec=f.header.pixscale_arcsec,
            exptime_s=f.header.exptime_s,
            # None where unknown; an infinite FOCUSNM raises (FrameFile.focus_nm)
            focus_nm=f.focus_nm(i),
            origin=f"{f.path.name}[{i}]",
        )


def directory_frames(directory: Path) -> list[OutgoingFrame]:
    """All frames of a directory in replay order: backgrounds first, then objects.

    Raises ``service.fitsfiles.FitsLayoutError`` (one line) for a bad file.
    """
    backgrounds, objects = split_directory(directory)
    frames = [fr for f in backgrounds for fr in file_frames(f)]
    frames += [fr for f in objects for fr in file_frames(f)]
    return frames
