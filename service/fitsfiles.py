"""The FITS layout for frames, ramps and data sets (``fits-frames.md``): its types.

A file holds a 2-D frame or a 3-D cube in the primary HDU, with the required
keywords ``IMAGETYP``, ``EXPTIME``, ``FILTER`` and ``PIXSCALE``, and an
optional ``FRAMES`` binary table of per-frame values. Of its columns only
``FOCUSNM`` overrides the header (the true focus of each frame); the others
are read and handed out, but ``EXPTIME``, ``MAG`` and the other keywords
always come from the header.

This module holds the layout's header model (:class:`FileHeader`, which
checks the keywords both ways), a file read into memory (:class:`FrameFile`)
and the one error of the layout (:class:`FitsLayoutError`). One reader and
one writer use them, for the simulator (data sets and ramps), the recorder,
the replay tool, offline estimation and training:
:func:`service.fitsread.read_frame_file` (and the directory listing beside
it) and :func:`service.fitswrite.write_frame_file`. The manifests the
simulator keeps beside its files are :mod:`service.manifests`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from astropy.io import fits

from service.protocol import BANDS, FrameKind

BACKGROUND_TYPES: Final = frozenset({"BACKGROUND", "DARK", "SKY"})
OBJECT_TYPE: Final = "OBJECT"
TABLE_NAME: Final = "FRAMES"


class FitsLayoutError(ValueError):
    """A file that does not follow ``fits-frames.md``; the message is one line."""


def one_line(text: object) -> str:
    """``text`` with its line breaks and runs of blanks collapsed (messages are one line)."""
    return " ".join(str(text).split())


_BANDS_FOLDED: Final = {b.casefold(): b for b in BANDS}


# ISO 8601 as FITS writes DATE-OBS: a date, or a date and time (to the second or a
# fraction, an offset or Z allowed; RFC 3339's space for the T too). By the grammar,
# not datetime: UTC has leap seconds (23:59:60), and ISO 8601 allows 24:00:00.
_ISO_TIME: Final = re.compile(
    r"\d{4}-\d{2}-\d{2}([T ]\d{2}:\d{2}(:\d{2}(\.\d+)?)?)?(Z|[+-]\d{2}(:?\d{2})?)?"
)


def _is_iso_time(text: str) -> bool:
    """Whether ``text`` is an ISO 8601 date, or date and time (``2026-12-25T11:49:00.5``)."""
    return _ISO_TIME.fullmatch(text) is not None


def keyword_number(key: str, value: Any) -> float:
    """The value of numeric keyword ``key`` as a finite float.

    A FITS logical (``T``/``F``, Python bool) is not a number, although
    ``float(True)`` is 1; a numeric string is taken as its number.
    """
    if isinstance(value, bool | np.bool_):
        raise FitsLayoutError(f"keyword {key} is not a number ({value!r})")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise FitsLayoutError(f"keyword {key} is not a number ({one_line(repr(value))})") from None
    if not math.isfinite(number):
        raise FitsLayoutError(f"keyword {key} is {number}, not a finite number")
    return number


def _text(key: str, value: Any) -> str:
    """The value of string keyword ``key`` (a number or a logical is refused)."""
    if not isinstance(value, str):
        raise FitsLayoutError(f"keyword {key} is not a string ({one_line(repr(value))})")
    return value.strip()


@dataclass(frozen=True)
class FileHeader:
    """The layout's header keywords, in the project's units.

    Attributes
    ----------
    imagetyp
        ``OBJECT``, ``BACKGROUND``, ``DARK`` or ``SKY``.
    exptime_s
        Exposure time of one frame, s (``EXPTIME``).
    band
        ``H``, ``K`` or ``Ks`` (``FILTER``).
    pixscale_arcsec
        Arcsec per pixel (``PIXSCALE``).
    focus_nm
        Focus applied for this file, nm RMS, Noll Z4 (``FOCUSNM``).
    mag
        Star magnitude in the band (``MAG``).
    gain_e_per_adu
        e- per ADU (``GAIN``); 1 when absent.
    rdnoise_e
        Read noise, e- (``RDNOISE``).
    date_obs
        ISO 8601 UTC start of the first frame (``DATE-OBS``).
    extra
        Further keywords to write or that were read (upper-case names).
    """

    imagetyp: str
    exptime_s: float
    band: str
    pixscale_arcsec: float
    focus_nm: float | None = None
    mag: float | None = None
    gain_e_per_adu: float | None = None
    rdnoise_e: float | None = None
    date_obs: str | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = self.imagetyp.upper()
        if t != OBJECT_TYPE and t not in BACKGROUND_TYPES:
            raise FitsLayoutError(f"IMAGETYP {self.imagetyp!r} is not OBJECT/BACKGROUND/DARK/SKY")
        # case-folded as IMAGETYP is ('ks' is Ks); the wire takes only the spec's spelling
        band = _BANDS_FOLDED.get(self.band.casefold())
        if band is None:
            raise FitsLayoutError(f"FILTER {self.band!r} is not H, K or Ks")
        if not self.exptime_s > 0:
            raise FitsLayoutError(f"EXPTIME must be > 0 s, got {self.exptime_s}")
        if not self.pixscale_arcsec > 0:
            raise FitsLayoutError(f"PIXSCALE must be > 0 arcsec, got {self.pixscale_arcsec:.4g}")
        if self.gain_e_per_adu is not None and not self.gain_e_per_adu > 0:
            raise FitsLayoutError(f"GAIN must be > 0 e-/ADU, got {self.gain_e_per_adu:.4g}")
        # training draws the extra read noise of its augmentation from RDNOISE
        if self.rdnoise_e is not None and not self.rdnoise_e >= 0:
            raise FitsLayoutError(f"RDNOISE must be >= 0 e-, got {self.rdnoise_e:.4g}")
        if self.date_obs is not None and not _is_iso_time(self.date_obs):
            raise FitsLayoutError(f"DATE-OBS {self.date_obs!r} is not an ISO 8601 time")
        object.__setattr__(self, "imagetyp", t)
        object.__setattr__(self, "band", band)

    @property
    def kind(self) -> FrameKind:
        """The protocol's frame kind for this file."""
        return FrameKind.OBJECT if self.imagetyp == OBJECT_TYPE else FrameKind.BACKGROUND

    def to_fits(self) -> fits.Header:
        """The keywords as a FITS header; the numeric ones as floats.

        Raises :class:`FitsLayoutError` naming the keyword for a value FITS
        cannot hold: NaN or infinite (``EXPTIME``, ``FOCUSNM``, ..., or a
        float of ``extra``).
        """
        h = fits.Header()
        h["IMAGETYP"] = (self.imagetyp, "OBJECT or BACKGROUND/DARK/SKY")
        h["EXPTIME"] = (keyword_number("EXPTIME", self.exptime_s), "[s] exposure time of one frame")
        h["FILTER"] = (self.band, "H, K or Ks")
        h["PIXSCALE"] = (keyword_number("PIXSCALE", self.pixscale_arcsec), "[arcsec/pixel]")
        optional = (
            ("FOCUSNM", self.focus_nm, "[nm RMS] focus applied (Noll Z4)"),
            ("MAG", self.mag, "star magnitude in FILTER"),
            ("GAIN", self.gain_e_per_adu, "[e-/ADU]"),
            ("RDNOISE", self.rdnoise_e, "[e-] read noise"),
        )
        for key, value, comment in optional:
            if value is not None:
                h[key] = (keyword_number(key, value), comment)
        if self.date_obs is not None:
            h["DATE-OBS"] = (self.date_obs, "UTC start of the first frame")
        for key, value in self.extra.items():
            if isinstance(value, float | np.floating) and not math.isfinite(value):
                raise FitsLayoutError(f"keyword {key.upper()} is {value}, not a finite number")
            h[key.upper()] = value
        return h

    @classmethod
    def from_fits(cls, h: fits.Header, where: str) -> FileHeader:
        """Parse the keywords of ``h``; errors name ``where`` (the file) and the keyword."""
        missing = [k for k in ("IMAGETYP", "EXPTIME", "FILTER", "PIXSCALE") if k not in h]
        if missing:
            raise FitsLayoutError(f"{where}: missing required keyword(s) {', '.join(missing)}")

        def num(key: str) -> float | None:
            return keyword_number(key, h[key]) if key in h else None

        known = {"IMAGETYP", "EXPTIME", "FILTER", "PIXSCALE", "FOCUSNM", "MAG", "GAIN"}
        known |= {"RDNOISE", "DATE-OBS"}
        structural = {"SIMPLE", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "NAXIS3", "EXTEND"}
        structural |= {"BZERO", "BSCALE", "COMMENT", "HISTORY", "CHECKSUM", "DATASUM", ""}
        extra = {k: h[k] for k in h if k not in known and k not in structural}
        try:
            return cls(
                imagetyp=str(h["IMAGETYP"]).strip(),
                exptime_s=keyword_number("EXPTIME", h["EXPTIME"]),
                band=str(h["FILTER"]).strip(),
                pixscale_arcsec=keyword_number("PIXSCALE", h["PIXSCALE"]),
                focus_nm=num("FOCUSNM"),
                mag=num("MAG"),
                gain_e_per_adu=num("GAIN"),
                rdnoise_e=num("RDNOISE"),
                # an empty DATE-OBS, which cameras write for "unknown", is an absent one
                date_obs=(_text("DATE-OBS", h["DATE-OBS"]) or None) if "DATE-OBS" in h else None,
                extra=extra,
            )
        except FitsLayoutError as exc:
            raise FitsLayoutError(f"{where}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise FitsLayoutError(f"{where}: bad header ({one_line(exc)})") from None


@dataclass(frozen=True)
class FrameFile:
    """One file of the layout, read into memory.

    Attributes
    ----------
    path
        Where it was read from.
    data
        Pixels, always 3-D ``(n_frames, ny, nx)``, in the file's dtype.
    header
        The layout's keywords.
    table
        The ``FRAMES`` columns (each of length ``n_frames``); empty if absent.
    """

    path: Path
    data: npt.NDArray[Any]
    header: FileHeader
    table: Mapping[str, npt.NDArray[Any]] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        """Frames in the file (the cube's first axis)."""
        return int(self.data.shape[0])

    @property
    def kind(self) -> FrameKind:
        """Object or background, from the header's ``IMAGETYP``."""
        return self.header.kind

    def focus_nm(self, index: int) -> float | None:
        """True focus of frame ``index``, nm RMS: the table's ``FOCUSNM``, else the header's.

        None where unknown: no ``FOCUSNM`` at all, or a NaN in the column (a
        FITS float null), which does not fall back to the header. An infinite
        value is no focus and no null: :class:`FitsLayoutError` (one line),
        for every reader alike (replay, offline estimates, training).
        """
        col = self.table.get("FOCUSNM")
        if col is not None:
            value = float(col[index])
            if math.isinf(value):
                raise FitsLayoutError(
                    f"{self.path}: frame {index} has FOCUSNM {value} "
                    "(not a focus; NaN marks an unknown one)"
                )
            return None if math.isnan(value) else value
        return self.header.focus_nm

    def focus_column(self) -> npt.NDArray[np.float64]:
        """:meth:`focus_nm` of every frame, NaN where unknown."""
        out = np.empty(self.n_frames, dtype=np.float64)
        for i in range(self.n_frames):
            value = self.focus_nm(i)
            out[i] = math.nan if value is None else value
        return out

    def column(self, name: str, index: int) -> Any | None:
        """Per-frame value of column ``name`` (None if the table lacks it)."""
        col = self.table.get(name)
        return None if col is None else col[index]
