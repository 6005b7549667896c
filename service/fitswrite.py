"""The writer of the FITS layout (``fits-frames.md``, :mod:`service.fitsfiles`).

Writes are atomic (a temporary file in the same directory, then a rename),
so a killed writer never leaves a half-written ``.fits`` behind; with
``durable`` the file is also fsynced, so that it survives a power cut. The
writer does not compress (a ``.gz`` destination is refused). What the layout
cannot hold is refused, in one line naming the file, before anything is
written (:func:`write_frame_file`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from astropy.io import fits

from service.atomic import write_atomic
from service.fitsfiles import TABLE_NAME, FileHeader, FitsLayoutError, one_line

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
        raise FitsLayoutError(f"{dest.name}: bad header ({one_line(exc)})") from None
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
