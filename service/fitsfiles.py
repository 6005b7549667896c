"""The FITS layout for frames, ramps and data sets (``fits-frames.md``).

One reader and one writer, used by the simulator (data sets and ramps), the
recorder, the replay tool, offline estimation and training. A file holds a
2-D frame or a 3-D cube in the primary HDU, with the required keywords
``IMAGETYP``, ``EXPTIME``, ``FILTER`` and ``PIXSCALE``, and an optional
``FRAMES`` binary table of per-frame values. Of its columns only
``FOCUSNM`` overrides the header (the true focus of each frame); the others
are read and handed out, but ``EXPTIME``, ``MAG`` and the other keywords
always come from the header.

Writes are atomic (a temporary file in the same directory, then a rename),
so a killed writer never leaves a half-written ``.fits`` behind; with
``durable`` the file is also fsynced, so that it survives a power cut. The
writer does not compress (a ``.gz`` destination is refused); the reader
also reads whole-file gzip (``.fits.gz``). The reader refuses, in one line
naming the file, what would mislead every reader after it: a truncated file,
NaN or infinite pixels, 0 frames, ``BSCALE`` 0 (:func:`read_frame_file`).
"""

from __future__ import annotations

import gzip
import json
import math
import os
import re
import warnings
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from astropy.io import fits

from service.atomic import write_atomic
from service.protocol import BANDS, FrameKind

FITS_SUFFIXES: Final = (".fits", ".fit", ".fts", ".fits.gz")
BACKGROUND_TYPES: Final = frozenset({"BACKGROUND", "DARK", "SKY"})
OBJECT_TYPE: Final = "OBJECT"
TABLE_NAME: Final = "FRAMES"
# Names the writer refuses: it writes plain FITS, never compressed.
COMPRESSED_SUFFIXES: Final = (".gz", ".bz2", ".zip")
# FRAMES column formats for the numpy kinds the writer stores (strings: ``A``).
_COLUMN_FORMATS: Final = {"f": "D", "i": "K", "u": "K", "b": "L"}
# The TUNIT the writer gives the FRAMES columns it knows (docs/fits-layout.md);
# STEP has none, being loop steps in data sets and an index in ramps; TIME is in s
# in both (from the batch's start in data sets, since the epoch in recordings).
COLUMN_UNITS: Final[Mapping[str, str]] = MappingProxyType(
    {
        "FOCUSNM": "nm",
        "ASTIGNM": "nm",
        "DIVERSNM": "nm",
        "SODIUMKM": "km",
        "TIME": "s",
    }
)
# The first word of a FOCUSNM TUNIT that a reader takes as the layout's nm RMS: the
# words after it say what of ("nm RMS", "nm (RMS) OPD"), and are not judged.
_NM_UNITS: Final = frozenset({"nm", "nanometer", "nanometers", "nanometre", "nanometres"})


class FitsLayoutError(ValueError):
    """A file that does not follow ``fits-frames.md``; the message is one line."""


def _one_line(text: object) -> str:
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


def _fits_problem(exc: BaseException) -> str:
    """astropy's reason a file is not FITS, without its advice to programmers."""
    # "..., try with ignore_missing_simple=True" is an argument of fits.open, not
    # something the user of a command can give
    return re.sub(r"\.?\s*If this is really a FITS file.*$", "", _one_line(exc))


def _number(key: str, value: Any) -> float:
    """The value of numeric keyword ``key`` as a finite float.

    A FITS logical (``T``/``F``, Python bool) is not a number, although
    ``float(True)`` is 1; a numeric string is taken as its number.
    """
    if isinstance(value, bool | np.bool_):
        raise FitsLayoutError(f"keyword {key} is not a number ({value!r})")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise FitsLayoutError(f"keyword {key} is not a number ({_one_line(repr(value))})") from None
    if not math.isfinite(number):
        raise FitsLayoutError(f"keyword {key} is {number}, not a finite number")
    return number


def _text(key: str, value: Any) -> str:
    """The value of string keyword ``key`` (a number or a logical is refused)."""
    if not isinstance(value, str):
        raise FitsLayoutError(f"keyword {key} is not a string ({_one_line(repr(value))})")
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
        h["EXPTIME"] = (_number("EXPTIME", self.exptime_s), "[s] exposure time of one frame")
        h["FILTER"] = (self.band, "H, K or Ks")
        h["PIXSCALE"] = (_number("PIXSCALE", self.pixscale_arcsec), "[arcsec/pixel]")
        optional = (
            ("FOCUSNM", self.focus_nm, "[nm RMS] focus applied (Noll Z4)"),
            ("MAG", self.mag, "star magnitude in FILTER"),
            ("GAIN", self.gain_e_per_adu, "[e-/ADU]"),
            ("RDNOISE", self.rdnoise_e, "[e-] read noise"),
        )
        for key, value, comment in optional:
            if value is not None:
                h[key] = (_number(key, value), comment)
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
            return _number(key, h[key]) if key in h else None

        known = {"IMAGETYP", "EXPTIME", "FILTER", "PIXSCALE", "FOCUSNM", "MAG", "GAIN"}
        known |= {"RDNOISE", "DATE-OBS"}
        structural = {"SIMPLE", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "NAXIS3", "EXTEND"}
        structural |= {"BZERO", "BSCALE", "COMMENT", "HISTORY", "CHECKSUM", "DATASUM", ""}
        extra = {k: h[k] for k in h if k not in known and k not in structural}
        try:
            return cls(
                imagetyp=str(h["IMAGETYP"]).strip(),
                exptime_s=_number("EXPTIME", h["EXPTIME"]),
                band=str(h["FILTER"]).strip(),
                pixscale_arcsec=_number("PIXSCALE", h["PIXSCALE"]),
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
            raise FitsLayoutError(f"{where}: bad header ({_one_line(exc)})") from None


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


def write_frame_file(
    path: str | os.PathLike[str],
    data: npt.NDArray[Any],
    header: FileHeader,
    table: Mapping[str, npt.ArrayLike] | None = None,
    *,
    overwrite: bool = False,
    durable: bool = False,
) -> Path:
    """Write one file of the layout atomically.

    Raises :class:`FitsLayoutError` (one line, naming the file and the
    keyword or column) before anything is written for what the layout
    cannot hold.

    Parameters
    ----------
    path
        Destination (``.fits``). Its directory must exist. A compressed name
        (``.gz``, ``.bz2``, ``.zip``) is refused: the writer does not compress.
    data
        ``(ny, nx)`` frame or ``(n, ny, nx)`` cube. ``uint16`` is stored as
        BITPIX 16 with BZERO 32768; int32 as 32; float32/64 as -32/-64.
        8-bit integers are widened to int16, float16 to float32; uint32 and
        int64 to int32, or to float64 where a value does not fit (exact up to
        2**53).
    header
        The keywords. Numeric ones are written as floats; a NaN or infinite
        value is refused.
    table
        Optional per-frame columns, each of length n (1 for a 2-D frame):
        floats (stored as 64-bit, ``D``), integers (64-bit, ``K``; a uint64
        value >= 2**63 is refused, never wrapped), booleans (``L``) or
        strings (``A``). Other dtypes (complex, object, ...) are refused.
    overwrite
        Replace an existing file; otherwise an existing file is an error.
    durable
        fsync the file and its directory (:func:`service.atomic.write_atomic`),
        so that it survives a power cut or a crash of the machine, not only
        of the writer.
    """
    dest = Path(path)
    if dest.name.lower().endswith(COMPRESSED_SUFFIXES):
        raise FitsLayoutError(
            f"{dest.name}: the writer does not compress; give the file a .fits name"
        )
    arr = np.asarray(data)
    if arr.ndim not in (2, 3):
        raise FitsLayoutError(f"{dest.name}: data must be 2-D or 3-D, got {arr.ndim}-D")
    if arr.dtype.kind not in "uif":
        raise FitsLayoutError(f"{dest.name}: data dtype {arr.dtype} is not numeric")
    # fits-frames.md allows BITPIX 16 (uint16 via BZERO), 32, -32 and -64 only:
    # every other integer type is widened, never wrapped
    if arr.dtype.kind in "ui" and arr.dtype.itemsize == 1:
        arr = arr.astype(np.int16)
    elif arr.dtype.kind == "f" and arr.dtype.itemsize < 4:
        arr = arr.astype(np.float32)
    elif (arr.dtype.kind == "u" and arr.dtype.itemsize > 2) or arr.dtype == np.int64:
        fits_int32 = arr.size == 0 or (int(arr.min()) >= -(2**31) and int(arr.max()) < 2**31)
        arr = arr.astype(np.int32) if fits_int32 else arr.astype(np.float64)
    if not dest.parent.is_dir():
        raise FitsLayoutError(f"output directory {dest.parent} does not exist")
    if dest.exists() and not overwrite:
        raise FitsLayoutError(f"{dest} exists (refusing to overwrite)")
    n = 1 if arr.ndim == 2 else arr.shape[0]
    try:
        hdus: list[Any] = [fits.PrimaryHDU(data=arr, header=header.to_fits(), uint=True)]
    except FitsLayoutError as exc:
        raise FitsLayoutError(f"{dest.name}: {exc}") from None
    except ValueError as exc:  # astropy refusing an ``extra`` keyword or value
        raise FitsLayoutError(f"{dest.name}: bad header ({_one_line(exc)})") from None
    if table:
        cols = []
        for name, values in table.items():
            col = np.asarray(values)
            if col.shape != (n,):
                raise FitsLayoutError(f"{dest.name}: FRAMES column {name} has shape {col.shape}")
            fmt = _column_format(col, f"{dest.name}: FRAMES column {name}")
            unit = COLUMN_UNITS.get(name.upper())
            cols.append(fits.Column(name=name.upper(), format=fmt, unit=unit, array=col))
        hdus.append(fits.BinTableHDU.from_columns(cols, name=TABLE_NAME))
    # No CHECKSUM cards: their comments carry the write time, and the same
    # seed must give byte-identical files.
    return write_atomic(
        dest, lambda tmp: fits.HDUList(hdus).writeto(tmp, overwrite=True), durable=durable
    )


def _column_format(col: npt.NDArray[Any], what: str) -> str:
    """The ``FRAMES`` format of a 1-D column; refuses what FITS would not store exactly."""
    if col.dtype.kind in "US":
        return f"{max(1, int(np.char.str_len(col.astype(str)).max(initial=1)))}A"
    fmt = _COLUMN_FORMATS.get(col.dtype.kind)
    if fmt is None:
        raise FitsLayoutError(f"{what} has dtype {col.dtype}, which the writer cannot store")
    if col.dtype.kind == "u" and col.size and int(col.max()) >= 2**63:
        raise FitsLayoutError(
            f"{what} holds {int(col.max())}, beyond the 64-bit signed integers of FITS"
        )
    return fmt


def read_frame_file(path: str | os.PathLike[str]) -> FrameFile:
    """Read one file of the layout; raises :class:`FitsLayoutError` (one line).

    Refused, besides a broken layout: a truncated or corrupt file (shorter
    than its primary header says, checked before any pixel is read; an
    extension header that cannot be read; a ``.fits.gz`` without its end), a
    cube of 0 frames, ``BSCALE`` 0, and float pixels that are NaN or
    infinite (the message names the first such frame). A file too large for
    memory is one line too.
    """
    p = Path(path)
    error: FitsLayoutError | None = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            frame = _read_frame_file(p)
        except FitsLayoutError as exc:
            error = exc
    # astropy only warns about a short file (and may pad it): a truncated file is an
    # error of this layout, reported in the one line, not on a line of its own
    if any("truncated" in str(w.message) for w in caught):
        raise FitsLayoutError(f"{p}: truncated (shorter than its header says)")
    if error is not None:
        raise error
    # a file cut inside an extension's header (the FRAMES table): astropy reads the
    # rest without it, with only this warning, which would silently lose every
    # frame's focus
    for w in caught:
        bad_hdu = re.search(r"Error validating header for HDU #(\d+)", str(w.message))
        if bad_hdu:
            raise FitsLayoutError(
                f"{p}: truncated or corrupt (the header of HDU #{bad_hdu.group(1)} cannot be read)"
            )
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return frame


def _is_gzip(p: Path) -> bool:
    try:
        with p.open("rb") as f:
            return f.read(2) == b"\x1f\x8b"
    except OSError:
        return False  # fits.open says why


def _gzip_size(p: Path) -> int:
    """Uncompressed size of a whole-file gzip, bytes; a stream without its end is refused.

    astropy reads a ``.fits.gz`` cut short without a word, as if it ended
    after its last whole HDU (the ``FRAMES`` table lost): so the stream is
    read through once, in chunks, first.
    """
    size = 0
    try:
        with gzip.open(p, "rb") as g:
            while chunk := g.read(1 << 22):
                size += len(chunk)
    except EOFError:
        raise FitsLayoutError(f"{p}: truncated (the gzip stream ends early)") from None
    except (OSError, zlib.error) as exc:
        raise FitsLayoutError(f"{p}: not a readable gzip file ({_one_line(exc)})") from None
    return size


def _data_bytes(h: fits.Header) -> int | None:
    """Bytes of primary data ``h`` implies, ``|BITPIX|/8 * prod(NAXISn)``; None if it cannot say."""
    try:
        bitpix, naxis = int(h["BITPIX"]), int(h["NAXIS"])
        axes = [int(h[f"NAXIS{i}"]) for i in range(1, naxis + 1)]
    except (KeyError, TypeError, ValueError, fits.VerifyError):
        return None  # astropy refuses such a header in its own words
    return abs(bitpix) // 8 * math.prod(axes) if naxis > 0 else 0


def _check_primary(p: Path, gzipped: bool) -> None:
    """Refuse what the primary header alone shows is wrong, before astropy reads the file.

    A header that claims more data than the file holds is refused from the
    file size (``.fits.gz``: of the whole stream), so that a short file never
    allocates what its header claims (astropy would first try, and only
    then warn that the file is truncated). A header this cannot parse is
    left to ``fits.open``, which says why in its own words.
    """
    size = _gzip_size(p) if gzipped else p.stat().st_size
    try:
        with gzip.open(p, "rb") if gzipped else p.open("rb") as f, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            h = fits.Header.fromfile(f)  # reads up to END and its padding
            start = f.tell()
    except (OSError, EOFError, ValueError, TypeError, fits.VerifyError):
        return
    need = _data_bytes(h)
    if need is not None and start + need > size:
        raise FitsLayoutError(f"{p}: truncated (shorter than its header says)")
    if "BSCALE" in h:
        try:
            bscale = _number("BSCALE", h["BSCALE"])
        except (FitsLayoutError, fits.VerifyError):
            return  # fits.open refuses it in its own words
        if bscale == 0:
            raise FitsLayoutError(f"{p}: BSCALE is 0, which makes every pixel BZERO")


def _read_frame_file(p: Path) -> FrameFile:
    try:
        _check_primary(p, _is_gzip(p))
        with fits.open(p, memmap=False, uint=True) as hdul:
            prim = hdul[0]
            if prim.data is None:
                raise FitsLayoutError(f"{p}: primary HDU holds no image")
            data = np.asarray(prim.data)
            # FITS is big-endian; hand out native arrays (as for the table)
            data = data.astype(data.dtype.newbyteorder("="), copy=False)
            header = FileHeader.from_fits(prim.header, str(p))
            table: dict[str, npt.NDArray[Any]] = {}
            if TABLE_NAME in hdul:
                hdu = hdul[TABLE_NAME]
                if not isinstance(hdu, fits.BinTableHDU | fits.TableHDU):
                    raise FitsLayoutError(
                        f"{p}: the {TABLE_NAME} extension is {type(hdu).__name__}, not a table"
                    )
                rec = hdu.data
                focus_unit = _focus_unit(hdu)
                if focus_unit is not None:
                    raise FitsLayoutError(
                        f"{p}: FRAMES column FOCUSNM is in {focus_unit!r} (TUNIT); "
                        "the layout's focus is in nm RMS"
                    )
                if rec is not None:
                    for name in rec.columns.names:
                        col = np.asarray(rec[name])
                        # FITS tables are big-endian; hand out native arrays
                        table[name.upper()] = col.astype(col.dtype.newbyteorder("="))
    except FitsLayoutError:
        raise
    except MemoryError as exc:  # a header that claims more than memory holds
        raise FitsLayoutError(f"{p}: too large to read ({_one_line(exc)})") from None
    except fits.VerifyError as exc:  # a header card astropy cannot parse
        card = re.search(r"card \((.*?)\)", str(exc))
        what = f"header card {card.group(1)}" if card else "a header card"
        raise FitsLayoutError(f"{p}: {what} cannot be parsed") from None
    except (OSError, ValueError, TypeError) as exc:
        raise FitsLayoutError(f"{p}: not a readable FITS file ({_fits_problem(exc)})") from None
    if data.ndim == 2:
        data = data[np.newaxis]
    if data.ndim != 3:
        raise FitsLayoutError(f"{p}: image must be 2-D or 3-D, got {data.ndim}-D")
    if data.shape[0] == 0:
        raise FitsLayoutError(f"{p}: holds no frames (NAXIS3 = 0)")
    if data.size == 0:
        raise FitsLayoutError(f"{p}: frames of {data.shape[1]} x {data.shape[2]} px hold no pixels")
    # integers cannot be NaN or infinite: one pass over float data only
    if data.dtype.kind == "f" and not np.isfinite(data).all():
        bad = int(np.flatnonzero(~np.isfinite(data).reshape(data.shape[0], -1).all(axis=1))[0])
        raise FitsLayoutError(f"{p}: frame {bad} has NaN or inf pixels")
    for name, col in table.items():
        if len(col) != data.shape[0]:
            raise FitsLayoutError(
                f"{p}: FRAMES column {name} has {len(col)} rows for {data.shape[0]} frames"
            )
    focus = table.get("FOCUSNM")
    if focus is not None and (focus.ndim != 1 or focus.dtype.kind not in "iuf"):
        # found now, not as a bare ValueError when some reader asks for a frame's focus
        raise FitsLayoutError(
            f"{p}: FRAMES column FOCUSNM is not one number per frame ({focus.dtype})"
        )
    frame = FrameFile(path=p, data=data, header=header, table=table)
    if focus is not None:
        frame.focus_column()  # an infinite FOCUSNM: refused now, by the accessor's rule
    return frame


def _focus_unit(hdu: fits.BinTableHDU | fits.TableHDU) -> str | None:
    """The TUNIT of the table's FOCUSNM column when it is not nm (None: nm, or none given)."""
    for col in hdu.columns:
        if col.name.upper() == "FOCUSNM" and col.unit is not None:
            words = re.findall(r"[a-z]+", str(col.unit).casefold())
            return None if not words or words[0] in _NM_UNITS else str(col.unit).strip()
    return None


def read_file_header(path: str | os.PathLike[str]) -> FileHeader:
    """The layout's keywords of one file, from its primary header alone (no pixel is read).

    For a reader that only needs to know what a file is (an object or a
    background, which camera): the file's pixels and table are checked
    when it is read with :func:`read_frame_file`. Raises
    :class:`FitsLayoutError` (one line naming the file) for a file whose
    primary header cannot be read or breaks the layout.
    """
    p = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            h = fits.getheader(p, 0)
    except fits.VerifyError:
        raise FitsLayoutError(f"{p}: a header card cannot be parsed") from None
    except (OSError, ValueError, TypeError, EOFError, zlib.error) as exc:  # zlib: a bad .gz
        raise FitsLayoutError(f"{p}: not a readable FITS file ({_fits_problem(exc)})") from None
    return FileHeader.from_fits(h, str(p))


def is_fits_name(path: Path) -> bool:
    """Whether ``path``'s name is a FITS file's (:data:`FITS_SUFFIXES`, not hidden)."""
    name = path.name.lower()
    return not name.startswith(".") and name.endswith(FITS_SUFFIXES)


def list_frame_files(directory: str | os.PathLike[str]) -> list[Path]:
    """FITS files of a ramp or data set directory, in sorted name order."""
    d = Path(directory)
    if not d.is_dir():
        raise FitsLayoutError(f"{d} is not a directory")
    return sorted(p for p in d.iterdir() if p.is_file() and is_fits_name(p))


def iter_directory(directory: str | os.PathLike[str]) -> Iterator[FrameFile]:
    """Read each file of a directory in sorted name order."""
    for p in list_frame_files(directory):
        yield read_frame_file(p)


# Manifests the simulator's writers keep beside their files (``sim_bench.outdir``):
# ``"complete": false`` marks a run that was interrupted and can be resumed.
# Ours carry ``"format": MANIFEST_FORMAT`` and the ``"kind"`` of their file name;
# a file of the same name that another tool wrote says nothing to our readers.
DATASET_MANIFEST: Final = "dataset.json"
RAMP_MANIFEST: Final = "ramp.json"
MANIFEST_NAMES: Final = (DATASET_MANIFEST, RAMP_MANIFEST)
MANIFEST_FORMAT: Final = 1
DATASET_KIND: Final = "dataset"
RAMP_KIND: Final = "ramp"
MANIFEST_KINDS: Final = {DATASET_MANIFEST: DATASET_KIND, RAMP_MANIFEST: RAMP_KIND}


def is_our_manifest(manifest: object, name: str) -> bool:
    """Whether ``manifest`` (parsed JSON of the file ``name``) was written by our writers."""
    return (
        isinstance(manifest, dict)
        and manifest.get("format") == MANIFEST_FORMAT
        and manifest.get("kind") == MANIFEST_KINDS.get(name)
    )


def unfinished_manifest(directory: str | os.PathLike[str]) -> Path | None:
    """The manifest of ``directory`` that says its run is incomplete, if any.

    fits-frames.md needs no manifest, and every file present is complete (the
    writers rename finished files into place), so a reader may replay such a
    directory. Scoring one is another matter: a half-written data set or ramp
    gives a score, or a valid range, of the part that happens to exist.

    Only a manifest of our writers counts (:func:`is_our_manifest`): a
    ``dataset.json`` of another tool is one of the "other files" the layout
    ignores, whatever it says.
    """
    d = Path(directory)
    for name in MANIFEST_NAMES:
        manifest = our_manifest(d, name)
        if manifest is not None and manifest.get("complete") is False:
            return d / name
    return None


def our_manifest(directory: str | os.PathLike[str], name: str) -> dict[str, Any] | None:
    """The parsed manifest ``name`` of ``directory``, if our writers wrote it.

    None where it is absent, unreadable, or another tool's (:func:`is_our_manifest`).
    """
    try:
        manifest = json.loads((Path(directory) / name).read_text())
    except (OSError, ValueError):
        return None
    return manifest if is_our_manifest(manifest, name) else None


def split_directory(
    directory: str | os.PathLike[str],
) -> tuple[list[FrameFile], list[FrameFile]]:
    """Read a directory and split it into (backgrounds, objects)."""
    bgs: list[FrameFile] = []
    objs: list[FrameFile] = []
    for f in iter_directory(directory):
        (bgs if f.kind is FrameKind.BACKGROUND else objs).append(f)
    return bgs, objs
