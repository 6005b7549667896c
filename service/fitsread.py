"""The reader of the FITS layout (``fits-frames.md``, :mod:`service.fitsfiles`).

One reader for every user of the layout: the replay tool, offline
estimation, the daemon's masters and training. It also reads whole-file
gzip (``.fits.gz``). It refuses, in one line naming the file, what would
mislead every reader after it: a truncated file, NaN or infinite pixels,
0 frames, ``BSCALE`` 0 (:func:`read_frame_file`). Beside it, the listing of
a ramp or data set directory (:func:`list_frame_files`,
:func:`split_directory`).
"""

from __future__ import annotations

import gzip
import math
import os
import re
import warnings
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from astropy.io import fits

from service.fitsfiles import (
    TABLE_NAME,
    FileHeader,
    FitsLayoutError,
    FrameFile,
    keyword_number,
    one_line,
)
from service.protocol import FrameKind

FITS_SUFFIXES: Final = (".fits", ".fit", ".fts", ".fits.gz")
# The first word of a FOCUSNM TUNIT that a reader takes as the layout's nm RMS: the
# words after it say what of ("nm RMS", "nm (RMS) OPD"), and are not judged.
_NM_UNITS: Final = frozenset({"nm", "nanometer", "nanometers", "nanometre", "nanometres"})


def _fits_problem(exc: BaseException) -> str:
    """astropy's reason a file is not FITS, without its advice to programmers."""
    # "..., try with ignore_missing_simple=True" is an argument of fits.open, not
    # something the user of a command can give
    return re.sub(r"\.?\s*If this is really a FITS file.*$", "", one_line(exc))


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
        raise FitsLayoutError(f"{p}: not a readable gzip file ({one_line(exc)})") from None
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
            bscale = keyword_number("BSCALE", h["BSCALE"])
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
        raise FitsLayoutError(f"{p}: too large to read ({one_line(exc)})") from None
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


def split_directory(
    directory: str | os.PathLike[str],
) -> tuple[list[FrameFile], list[FrameFile]]:
    """Read a directory and split it into (backgrounds, objects)."""
    bgs: list[FrameFile] = []
    objs: list[FrameFile] = []
    for f in iter_directory(directory):
        (bgs if f.kind is FrameKind.BACKGROUND else objs).append(f)
    return bgs, objs
