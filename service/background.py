"""The master background and bad-pixel mask, and the window cut for the model.

The background comes from a FITS file named in the configuration, from the
next N ``background`` frames on the ``background`` control command, or both
(the command replaces the file's). Subtraction and the window cut are
:func:`service.window.preprocess`, the one implementation shared with
training and evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from service.frames import MAX_PIXEL_ADU
from service.protocol import FrameKind
from service.sampling import Resampling
from service.window import master_background, preprocess, preprocess_batch


class BackgroundError(ValueError):
    """A background or mask file that cannot be used (one line)."""


# Memory a collection may take at its peak, bytes: the frames as received, their
# float32 stack, and the median's working copy of it (PEAK_F32_COPIES of it).
MAX_COLLECTION_BYTES: Final = 2 << 30
_PEAK_F32_COPIES: Final = 3


def collection_peak_bytes(n_frames: int, pixels: npt.NDArray[Any]) -> int:
    """Estimated peak memory of collecting ``n_frames`` frames like ``pixels`` and their median."""
    return n_frames * (pixels.nbytes + _PEAK_F32_COPIES * 4 * pixels.size)


def master_problem(master: npt.NDArray[Any], saturation_adu: float) -> str | None:
    """Why a master background cannot be subtracted, or None if it can.

    A NaN or infinite pixel would make every window non-finite; a median at
    or beyond the saturation level (ADU) would leave every star frame
    saturated or hugely negative; a pixel beyond 2^32 ADU
    would overflow the model's float32 input (:data:`~service.frames.MAX_PIXEL_ADU`,
    the limit the daemon holds object frames to). Hot pixels are fine: they do
    not move the median.
    """
    if not np.isfinite(master).all():
        return "it has NaN or infinite pixels"
    peak = float(np.abs(master).max())
    # judged before the median, which could overflow float32 beyond it
    if peak > MAX_PIXEL_ADU:
        return _beyond_range(peak)
    level = float(np.median(master))
    if abs(level) >= saturation_adu:
        return f"its median {level:.6g} ADU is at or beyond saturation ({saturation_adu:g} ADU)"
    return None


def _beyond_range(peak_adu: float) -> str:
    return f"a pixel of {peak_adu:.6g} ADU is beyond any detector's range"


def judged_master(
    frames: npt.NDArray[Any],
    *,
    saturation_adu: float,
    bad_pixel_mask: npt.NDArray[np.bool_] | None = None,
) -> tuple[npt.NDArray[np.float32], str | None]:
    """The master of ``(n, ny, nx)`` background frames, and :func:`master_problem`'s verdict.

    The one way a master is made and judged: from a collection, from the
    daemon's ``background.file``, and offline (``focusloop estimate``,
    training). Each caller words the refusal for its own source.
    """
    # frames near the float32 limit overflow in the median: refused by the verdict
    with np.errstate(over="ignore", invalid="ignore"):
        master = master_background(frames, bad_pixel_mask=bad_pixel_mask)
        problem = master_problem(master, saturation_adu)
    if problem is not None and not np.isfinite(master).all():
        # finite frames whose median overflowed: name their pixel, not an inf they lack
        cube = np.asarray(frames)
        peak = max(abs(float(cube.max())), abs(float(cube.min())))
        if math.isfinite(peak) and peak > MAX_PIXEL_ADU:
            problem = _beyond_range(peak)
    return master, problem


def load_background_file(
    path: Path, mask: npt.NDArray[np.bool_] | None, *, saturation_adu: float = math.inf
) -> npt.NDArray[np.float32]:
    """Master background from a FITS file of background frames (fits-frames.md).

    Refused, one line, if :func:`master_problem` finds one (``saturation_adu``
    is ``checks.saturation_adu``, ADU).
    """
    # astropy is slow to import; only a configured background file needs it
    from service.fitsfiles import FitsLayoutError
    from service.fitsread import read_frame_file

    try:
        ff = read_frame_file(path)
    except FitsLayoutError as exc:
        raise BackgroundError(f"background.file: {exc}") from None
    if ff.kind is not FrameKind.BACKGROUND:
        raise BackgroundError(f"background.file: {path} has IMAGETYP OBJECT, not a background")
    if mask is not None and mask.shape != ff.data.shape[1:]:
        raise BackgroundError(
            f"background.bad_pixel_mask: shape {mask.shape} does not match the background "
            f"{ff.data.shape[1:]}"
        )
    master, problem = judged_master(ff.data, saturation_adu=saturation_adu, bad_pixel_mask=mask)
    if problem is not None:
        raise BackgroundError(f"background.file: {path}: {problem}")
    return master


def load_mask(path: Path) -> npt.NDArray[np.bool_]:
    """Bad-pixel mask from a 2-D FITS image; nonzero means bad."""
    from astropy.io import fits

    try:
        with fits.open(path, memmap=False) as hdul:
            data = hdul[0].data
    except (OSError, ValueError, TypeError) as exc:
        raise BackgroundError(f"background.bad_pixel_mask: {path}: not readable ({exc})") from None
    if data is None or np.ndim(data) != 2:
        raise BackgroundError(f"background.bad_pixel_mask: {path} must hold a 2-D image")
    return np.asarray(data) != 0


@dataclass
class _Collection:
    wanted: int
    deadline_s: float
    frames: list[npt.NDArray[Any]]


class BackgroundStore:
    """The current master background, the mask, and a pending collection of frames.

    Parameters
    ----------
    background
        Master background at start (ADU) or None.
    mask
        Bad-pixel mask (True = bad) or None.
    saturation_adu
        The saturation level, ADU: a collected master whose median reaches
        it is refused (:func:`master_problem`).
    """

    def __init__(
        self,
        background: npt.NDArray[np.float32] | None = None,
        mask: npt.NDArray[np.bool_] | None = None,
        *,
        saturation_adu: float = math.inf,
    ) -> None:
        self.background = background
        self.mask = mask
        self.saturation_adu = saturation_adu
        self._pending: _Collection | None = None

    @property
    def pending(self) -> int:
        """Background frames still wanted by a running collection (0: none)."""
        p = self._pending
        return 0 if p is None else p.wanted - len(p.frames)

    def start(self, n_frames: int, deadline_s: float) -> None:
        """Collect the next ``n_frames`` background frames (replaces a running collection)."""
        self._pending = _Collection(wanted=n_frames, deadline_s=deadline_s, frames=[])

    def expire(self, now_s: float) -> bool:
        """Give up a collection past its deadline; True if one was dropped."""
        if self._pending is not None and now_s > self._pending.deadline_s:
            self._pending = None
            return True
        return False

    def add(self, pixels: npt.NDArray[Any]) -> bool:
        """Offer one background frame; True when it completed a new master background.

        A frame whose shape differs from the first collected one restarts
        the collection with it (the camera window changed).

        Raises
        ------
        BackgroundError
            The collection is complete but its master cannot be used
            (:func:`master_problem`); the collection ends and the previous
            master stays.
        """
        p = self._pending
        if p is None:
            return False
        if p.frames and pixels.shape != p.frames[0].shape:
            p.frames.clear()
        need = collection_peak_bytes(p.wanted, pixels)
        if need > MAX_COLLECTION_BYTES:
            self._pending = None
            raise BackgroundError(
                f"{p.wanted} background frames of {pixels.shape[0]} x {pixels.shape[1]} "
                f"{pixels.dtype} would need about {need / 2**30:.1f} GiB for their median "
                f"(at most {MAX_COLLECTION_BYTES / 2**30:g}); ask for fewer frames"
            )
        p.frames.append(np.array(pixels, copy=True))
        if len(p.frames) < p.wanted:
            return False
        mask = self.mask if self.mask is not None and self.mask.shape == pixels.shape else None
        master, problem = judged_master(
            np.stack(p.frames), saturation_adu=self.saturation_adu, bad_pixel_mask=mask
        )
        self._pending = None
        if problem is not None:
            raise BackgroundError(f"the {len(p.frames)} background frames were refused: {problem}")
        self.background = master
        return True

    def usable_for(self, shape: tuple[int, int]) -> bool:
        """Whether the background (if any) and mask fit frames of ``shape``."""
        bg_ok = self.background is None or self.background.shape == shape
        mask_ok = self.mask is None or self.mask.shape == shape
        return bg_ok and mask_ok

    def window(
        self, pixels: npt.NDArray[Any], window_px: int, resampling: Resampling | None = None
    ) -> npt.NDArray[np.float32]:
        """Background-subtracted model window around the star (``service.window.preprocess``)."""
        return preprocess(
            pixels,
            window_px=window_px,
            background=self.background,
            bad_pixel_mask=self.mask,
            resampling=resampling,
        )

    def windows(
        self, stack: npt.NDArray[Any], window_px: int, resampling: Resampling | None = None
    ) -> npt.NDArray[np.float32]:
        """:meth:`window` of each ``(n, ny, nx)`` frame, ``(n, 1, w, w)`` (``preprocess_batch``)."""
        return preprocess_batch(
            stack,
            window_px=window_px,
            background=self.background,
            bad_pixel_mask=self.mask,
            resampling=resampling,
        )
