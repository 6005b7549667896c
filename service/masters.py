"""Master backgrounds of FITS directories, for the offline readers.

fits-frames.md applies the background files of a directory to its object
files. ``focusloop estimate`` (:class:`Masters`) and ``model-export``'s data
loader build each frame shape's master here, by one rule
(:func:`master_for_shape`), and judge it as the daemon judges its own
(:func:`checked_master`), so an offline score covers the frames the loop
would use.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from service.background import judged_master
from service.fitsfiles import FileHeader, FitsLayoutError, FrameFile
from service.fitsread import list_frame_files, read_file_header, read_frame_file
from service.frames import DEFAULT_SATURATION_ADU
from service.protocol import FrameKind


class BackgroundShapeError(FitsLayoutError):
    """A directory has backgrounds, but none of its object frames' shape (one line)."""


class Masters:
    """Master backgrounds per (directory, frame shape), built once from its background files."""

    def __init__(self) -> None:
        self._cache: dict[tuple[Path, tuple[int, int]], npt.NDArray[np.float32] | None] = {}
        self._frames: dict[Path, list[FrameFile]] = {}

    def _backgrounds(self, directory: Path) -> list[FrameFile]:
        if directory not in self._frames:
            # the headers say which files are backgrounds: the object files are read
            # once, by the caller, whose errors then name the right file
            self._frames[directory] = [
                read_frame_file(p)
                for p in list_frame_files(directory)
                if read_file_header(p).kind is FrameKind.BACKGROUND
            ]
        return self._frames[directory]

    def get(self, directory: Path, shape: tuple[int, int]) -> npt.NDArray[np.float32] | None:
        """The master for frames of ``shape`` in ``directory`` (None: no backgrounds there).

        Raises :class:`~service.fitsfiles.FitsLayoutError` when the directory
        has backgrounds but none of ``shape`` (ny, nx): their frames cannot
        be background-subtracted, and the daemon would reject them; and
        when their master is one the daemon refuses (:func:`checked_master`).
        """
        key = (directory.resolve(), shape)
        if key not in self._cache:
            self._cache[key] = master_for_shape(self._backgrounds(directory), shape, directory)
        return self._cache[key]

    def mismatch(self, directory: Path, shape: tuple[int, int], header: FileHeader) -> str | None:
        """:func:`background_mismatch` of the backgrounds of ``directory``."""
        return background_mismatch(self._backgrounds(directory), shape, header)


def background_mismatch(
    backgrounds: Sequence[FrameFile], shape: tuple[int, ...], header: FileHeader
) -> str | None:
    """How the backgrounds of ``shape`` differ from object frames of ``header`` (None: agree).

    fits-frames.md applies a directory's backgrounds to its object files
    whatever their settings, and so do the readers; but a background of
    another filter, plate scale or exposure time (dark current and sky scale
    with it) is seldom what was meant, so the callers warn.
    """
    differ = set()
    for b in backgrounds:
        if b.data.shape[1:] != tuple(shape):
            continue
        bh = b.header
        if bh.band != header.band:
            differ.add(f"FILTER {bh.band} (the frames: {header.band})")
        if not math.isclose(bh.pixscale_arcsec, header.pixscale_arcsec, rel_tol=1e-3):
            differ.add(
                f"PIXSCALE {bh.pixscale_arcsec:.4g} (the frames: {header.pixscale_arcsec:.4g})"
            )
        if not math.isclose(bh.exptime_s, header.exptime_s, rel_tol=1e-3):
            differ.add(f"EXPTIME {bh.exptime_s:.4g} s (the frames: {header.exptime_s:.4g} s)")
    return ", ".join(sorted(differ)) or None


def master_for_shape(
    backgrounds: Sequence[FrameFile], shape: tuple[int, ...], directory: Path
) -> npt.NDArray[np.float32] | None:
    """The master background for object frames of ``shape`` from a directory's backgrounds.

    None when the directory has no backgrounds (each frame's border median
    is subtracted instead). Raises :class:`BackgroundShapeError` when it has
    backgrounds but none of ``shape`` (ny, nx): such frames cannot be
    background-subtracted, and the daemon would reject them; and
    :class:`~service.fitsfiles.FitsLayoutError` for a master the daemon
    refuses (:func:`checked_master`).
    """
    files = [f for f in backgrounds if f.data.shape[1:] == tuple(shape)]
    if backgrounds and not files:
        have = sorted({_shape_text(f.data.shape[1:]) for f in backgrounds})
        raise BackgroundShapeError(
            f"frames of {_shape_text(shape)} px, but the backgrounds of "
            f"{directory} are {', '.join(have)} px"
        )
    return checked_master(files) if files else None


def checked_master(backgrounds: Sequence[FrameFile]) -> npt.NDArray[np.float32]:
    """The master background of background files of one frame shape, as the daemon takes one.

    Made and judged as the daemon makes and judges one
    (:func:`service.background.judged_master`, at the default saturation
    level, :data:`~service.frames.DEFAULT_SATURATION_ADU`); a refusal is a
    :class:`~service.fitsfiles.FitsLayoutError` naming the files, one line.
    """
    frames = np.concatenate([f.data for f in backgrounds])
    master, problem = judged_master(frames, saturation_adu=DEFAULT_SATURATION_ADU)
    if problem is not None:
        names = ", ".join(str(f.path) for f in backgrounds)
        raise FitsLayoutError(f"the master background of {names} cannot be used: {problem}")
    return master


def _shape_text(shape: tuple[int, ...]) -> str:
    return " x ".join(str(int(n)) for n in shape)
