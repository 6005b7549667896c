"""Hostile FITS files (fuzz audit F2, F3, F7, F10, F13): refused at read, in one line.

The reader (``service.fitsread.read_frame_file``) is the one place every
offline path goes through: ``sim-bench replay``, ``focusloop estimate``,
``focusloop bench --data``, ``model-export`` and the daemon's
``background.file``.
"""

from __future__ import annotations

import gzip
import json
import re
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits
from conftest import TinyModel

import service.fitsfiles as F
import service.fitsread as FR
import service.fitswrite as FW
from service.outgoing import directory_frames, wire_dtype


def _hdr(kind: str = "OBJECT", **kw: object) -> F.FileHeader:
    base: dict[str, object] = dict(imagetyp=kind, exptime_s=0.01, band="K", pixscale_arcsec=0.05)
    base.update(kw)
    return F.FileHeader(**base)  # type: ignore[arg-type]


def _error(path: Path) -> str:
    """The one-line error of reading ``path``, which names the file by the path it was given.

    Returned with the file's name in place of that path.
    """
    with pytest.raises(F.FitsLayoutError) as exc:
        FR.read_frame_file(path)
    message = str(exc.value)
    assert "\n" not in message and message.startswith(f"{path}: "), message
    return path.name + message.removeprefix(str(path))  # the asserts below read shorter


def _set_card(raw: bytes, key: bytes, card: bytes) -> bytes:
    """``raw`` with the first header card of keyword ``key`` replaced by ``card``."""
    b = bytearray(raw)
    i = b.find(key.ljust(8) + b"=")
    assert i >= 0 and i % 80 == 0
    b[i : i + 80] = card.ljust(80)
    return bytes(b)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_pixels_are_refused_naming_the_frame(
    tmp_path: Path, dtype: type, bad: float
) -> None:
    cube: np.ndarray = np.ones((5, 6, 7), dtype)
    cube[3, 2, 4] = bad
    FW.write_frame_file(tmp_path / "x.fits", cube, _hdr())
    assert _error(tmp_path / "x.fits") == "x.fits: frame 3 has NaN or inf pixels"
    # a background file as well, and so replay sends neither
    bg: np.ndarray = np.ones((2, 6, 7), dtype)
    bg[0, 0, 0] = bad
    (tmp_path / "x.fits").unlink()
    FW.write_frame_file(tmp_path / "bg.fits", bg, _hdr("DARK"))
    FW.write_frame_file(tmp_path / "ok.fits", np.ones((2, 6, 7), dtype), _hdr())
    bg_path = re.escape(str(tmp_path / "bg.fits"))
    with pytest.raises(F.FitsLayoutError, match=rf"^{bg_path}: frame 0 has NaN or inf pixels$"):
        directory_frames(tmp_path)


def test_the_daemons_background_file_is_refused_in_its_own_words(tmp_path: Path) -> None:
    from service.background import BackgroundError, load_background_file

    bg = np.ones((2, 6, 7), np.float32)
    bg[1, 0, 0] = np.nan
    path = FW.write_frame_file(tmp_path / "sky.fits", bg, _hdr("SKY"))
    where = re.escape(str(path))
    with pytest.raises(BackgroundError, match=rf"^background\.file: {where}: frame 1 has NaN"):
        load_background_file(path, None)


def test_integer_and_finite_float_pixels_read_as_they_are(tmp_path: Path) -> None:
    for dtype in (np.uint16, np.int32, np.float32):
        cube = (np.arange(2 * 3 * 4).reshape(2, 3, 4) * 1000).astype(dtype)
        FW.write_frame_file(tmp_path / "f.fits", cube, _hdr(), overwrite=True)
        np.testing.assert_array_equal(FR.read_frame_file(tmp_path / "f.fits").data, cube)


def test_a_cube_of_no_frames_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "empty.fits"
    fits.PrimaryHDU(np.zeros((0, 6, 7), np.float32), _hdr().to_fits()).writeto(path)
    assert _error(path) == "empty.fits: holds no frames (NAXIS3 = 0)"
    fits.PrimaryHDU(np.zeros((2, 0, 7), np.float32), _hdr().to_fits()).writeto(tmp_path / "z.fits")
    assert _error(tmp_path / "z.fits") == "z.fits: frames of 0 x 7 px hold no pixels"


def _claiming(tmp_path: Path, name: str, nx: int, ny: int, nz: int, dtype: type = np.int16) -> Path:
    """A 2-block file whose header (of ``dtype``) claims ``nz`` frames of ``ny`` x ``nx`` px."""
    good = FW.write_frame_file(
        tmp_path / "good.fits", np.ones((2, 6, 7), dtype), _hdr(), overwrite=True
    )
    raw = good.read_bytes()[: 2 * 2880]
    raw = _set_card(raw, b"NAXIS1", b"NAXIS1  = %20d" % nx)
    raw = _set_card(raw, b"NAXIS2", b"NAXIS2  = %20d" % ny)
    raw = _set_card(raw, b"NAXIS3", b"NAXIS3  = %20d" % nz)
    (tmp_path / name).write_bytes(raw)
    return tmp_path / name


# float32 too: its BITPIX is negative (-32), and must count by its size all the same
@pytest.mark.parametrize("dtype", [np.int16, np.float32])
def test_a_header_claiming_more_than_the_file_is_refused_before_reading(
    tmp_path: Path, dtype: type
) -> None:
    # 64 MiB (int16) claimed by a 5760-byte file: refused from the file size, nothing allocated
    path = _claiming(tmp_path, "short.fits", 4096, 4096, 2, dtype)
    tracemalloc.start()
    try:
        assert _error(path) == "short.fits: truncated (shorter than its header says)"
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20, f"{peak / 2**20:.0f} MiB allocated"
    # 80 TB claimed (fuzz case huge_naxis_truncated): the same line, no MemoryError
    path = _claiming(tmp_path, "huge.fits", 200_000, 200_000, 1000, dtype)
    assert _error(path) == "huge.fits: truncated (shorter than its header says)"
    # the same in a .fits.gz: its size is that of the stream
    gz = tmp_path / "huge.fits.gz"
    gz.write_bytes(gzip.compress(path.read_bytes()))
    assert _error(gz) == "huge.fits.gz: truncated (shorter than its header says)"


def test_a_memory_error_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = FW.write_frame_file(tmp_path / "big.fits", np.ones((2, 6, 7), np.float32), _hdr())

    def no_memory(*args: object) -> None:
        raise MemoryError("Unable to allocate 1.46 TiB for an array with shape (8e11,)")

    monkeypatch.setattr(FR, "_check_primary", no_memory)
    message = _error(path)
    assert message == (
        "big.fits: too large to read (Unable to allocate 1.46 TiB for an array with shape (8e11,))"
    )


def test_a_file_cut_inside_its_frames_table_is_refused(tmp_path: Path) -> None:
    """Fuzz F7: astropy drops an extension it cannot read, and with it every true focus."""
    good = FW.write_frame_file(
        tmp_path / "good.fits", np.ones((4, 6, 7), np.uint16), _hdr(), {"FOCUSNM": np.arange(4.0)}
    )
    raw = good.read_bytes()
    primary = 2880 + 2880  # header block + the 336 bytes of data, padded
    assert len(raw) > primary + 2880
    for cut in (primary + 10, primary + 2870):  # inside the FRAMES header
        (tmp_path / "cut.fits").write_bytes(raw[:cut])
        message = _error(tmp_path / "cut.fits")
        assert message == "cut.fits: truncated or corrupt (the header of HDU #1 cannot be read)"
    # whole-file gzip cut anywhere, even within its last bytes
    packed = gzip.compress(raw)
    for cut in (len(packed) // 3, len(packed) - 200, len(packed) - 4):
        (tmp_path / "cut.fits.gz").write_bytes(packed[:cut])
        assert _error(tmp_path / "cut.fits.gz") == (
            "cut.fits.gz: truncated (the gzip stream ends early)"
        )
    (tmp_path / "whole.fits.gz").write_bytes(packed)
    whole = FR.read_frame_file(tmp_path / "whole.fits.gz")
    assert whole.focus_nm(3) == 3.0


def test_bscale_zero_is_refused(tmp_path: Path) -> None:
    good = FW.write_frame_file(tmp_path / "good.fits", np.ones((2, 6, 7), np.uint16), _hdr())
    raw = _set_card(good.read_bytes(), b"BSCALE", b"BSCALE  =                  0.0")
    (tmp_path / "b.fits").write_bytes(raw)
    assert _error(tmp_path / "b.fits") == "b.fits: BSCALE is 0, which makes every pixel BZERO"


@pytest.mark.parametrize("gain", [0.0, -2.0])
def test_a_gain_of_zero_or_less_is_refused(tmp_path: Path, gain: float) -> None:
    h = _hdr().to_fits()
    h["GAIN"] = gain
    fits.PrimaryHDU(np.ones((2, 6, 7), np.float32), h).writeto(tmp_path / "g.fits")
    assert _error(tmp_path / "g.fits") == f"g.fits: GAIN must be > 0 e-/ADU, got {gain:.4g}"
    with pytest.raises(F.FitsLayoutError, match="GAIN must be > 0"):
        _hdr(gain_e_per_adu=gain)
    assert _hdr(gain_e_per_adu=2.5).gain_e_per_adu == 2.5


def test_bitpix_8_and_64_are_read_leniently(tmp_path: Path) -> None:
    """Outside fits-frames.md, but read (docs/fits-layout.md); int64 goes out as <f8."""
    for dtype in (np.uint8, np.int64):
        cube = np.arange(2 * 6 * 7).reshape(2, 6, 7).astype(dtype)
        path = tmp_path / f"{np.dtype(dtype).name}.fits"
        fits.PrimaryHDU(cube, _hdr().to_fits()).writeto(path)
        f = FR.read_frame_file(path)
        assert f.data.dtype == dtype and fits.getheader(path)["BITPIX"] in (8, 64)
        np.testing.assert_array_equal(f.data, cube)
    assert wire_dtype(np.int64) == "<f8" and wire_dtype(np.uint8) == "<u2"


def test_an_infinite_focus_is_refused_and_a_nan_one_is_unknown(tmp_path: Path) -> None:
    """Fuzz F10: one rule, in FrameFile.focus_nm, for every reader."""
    cube = np.ones((3, 6, 7), np.uint16)
    FW.write_frame_file(tmp_path / "n.fits", cube, _hdr(focus_nm=5.0), {"FOCUSNM": [1, np.nan, 2]})
    f = FR.read_frame_file(tmp_path / "n.fits")
    assert [f.focus_nm(i) for i in range(3)] == [1.0, None, 2.0]
    np.testing.assert_array_equal(f.focus_column(), [1.0, np.nan, 2.0])
    for bad in (np.inf, -np.inf):
        table = {"FOCUSNM": [1.0, 2.0, bad]}
        FW.write_frame_file(tmp_path / "i.fits", cube, _hdr(), table, overwrite=True)
        assert _error(tmp_path / "i.fits") == (
            f"i.fits: frame 2 has FOCUSNM {bad} (not a focus; NaN marks an unknown one)"
        )
    # a FrameFile built by hand: the accessor itself refuses it
    hand = F.FrameFile(
        path=tmp_path / "h.fits",
        data=cube,
        header=_hdr(),
        table={"FOCUSNM": np.array([0, np.inf, 0])},
    )
    assert hand.focus_nm(0) == 0.0
    with pytest.raises(
        F.FitsLayoutError, match=rf"^{re.escape(str(hand.path))}: frame 1 has FOCUSNM"
    ):
        hand.focus_nm(1)


def test_the_daemons_benchmark_refuses_an_infinite_focus_as_it_reads(tmp_path: Path) -> None:
    """``focusloop bench --data``: refused with the files, not as a traceback while sending."""
    from service.bench_load import BenchError, fits_templates

    table = {"FOCUSNM": [0.0, np.inf]}
    FW.write_frame_file(tmp_path / "a.fits", np.ones((2, 6, 7), np.uint16), _hdr(), table)
    with pytest.raises(BenchError, match=r"a\.fits: frame 1 has FOCUSNM inf") as exc:
        fits_templates(tmp_path)
    assert "\n" not in str(exc.value)


def _star_data(data: Path, header: F.FileHeader) -> Path:
    """A labelled data set of 3 batches of 2 frames of a 24 px star, with ``header``."""
    data.mkdir()
    yy, xx = np.mgrid[:24, :24]
    star = 100.0 + 3000.0 * np.exp(-((yy - 12) ** 2 + (xx - 12) ** 2) / 6.0)
    for b in range(3):
        FW.write_frame_file(
            data / f"o{b}.fits",
            np.stack([star, star]).astype(np.float32),
            header,
            {"FOCUSNM": [10.0, 20.0], "BATCH": [b, b]},
        )
    return data


def test_evaluate_prints_an_absurd_pixel_scale_in_a_few_digits(
    tiny_model: TinyModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Fuzz F10: PIXSCALE = 1e300 is read (> 0), and said as 1e+300, not in 300 digits."""
    from model_export.cli import main

    data = _star_data(tmp_path / "data", _hdr(pixscale_arcsec=1e300))
    argv = ["evaluate", "--model", str(tiny_model.path), "--data", str(data)]
    assert main([*argv, "--out", str(tmp_path / "ev")]) == 0
    err = capsys.readouterr().err
    warning = next(line for line in err.splitlines() if "arcsec/px" in line)
    assert "data K 1e+300 arcsec/px, model K 0.05 arcsec/px" in warning and len(warning) < 300
    # and the report says it too: a compare against it is seen to be of another camera
    report = json.loads((tmp_path / "ev" / "report.json").read_text())
    assert report["daemon_verdict"] == "pixscale" and report["resampled"] is False


def test_optional_keywords_are_checked_as_the_layout_types_them(tmp_path: Path) -> None:
    """Black-box FITS audit 2026-12-25, F5: RDNOISE and DATE-OBS were taken unchecked."""
    cube = np.ones((2, 6, 7), np.float32)
    for name, key, value, want in (
        ("r.fits", "RDNOISE", -5.0, "r.fits: RDNOISE must be >= 0 e-, got -5"),
        ("d.fits", "DATE-OBS", "yesterday", "d.fits: DATE-OBS 'yesterday' is not an ISO 8601 time"),
        ("n.fits", "DATE-OBS", 12.5, "n.fits: keyword DATE-OBS is not a string (12.5)"),
        (
            "t.fits",
            "DATE-OBS",
            "2026-12-25Tx",
            "t.fits: DATE-OBS '2026-12-25Tx' is not an ISO 8601 time",
        ),
    ):
        h = _hdr().to_fits()
        h[key] = value
        fits.PrimaryHDU(cube, h).writeto(tmp_path / name)
        assert _error(tmp_path / name) == want
    # what the layout allows reads as it is: a date and time (a leap second, the end of a
    # day, an offset, RFC 3339's space), a date alone, no read noise
    dates = ["2026-12-25T11:49:00.125", "2016-12-31T23:59:60.250", "2026-12-25T24:00:00"]
    dates += ["2026-12-25T11:49:00+05:30", "2026-12-25 11:49:00Z", "2026-12-25"]
    for i, date in enumerate(dates):
        path = FW.write_frame_file(tmp_path / f"ok{i}.fits", cube, _hdr(date_obs=date, rdnoise_e=0))
        header = FR.read_frame_file(path).header
        assert header.date_obs == date and header.rdnoise_e == 0.0
    # an empty DATE-OBS, which cameras write for "unknown", is an absent one
    h = _hdr().to_fits()
    h["DATE-OBS"] = ""
    fits.PrimaryHDU(cube, h).writeto(tmp_path / "empty.fits")
    assert FR.read_frame_file(tmp_path / "empty.fits").header.date_obs is None


def test_filter_is_case_folded_to_the_wire_spelling(tmp_path: Path) -> None:
    """F4: IMAGETYP was case-folded and FILTER refused ('k'); both are now, FILTER to H, K, Ks."""
    for written, band in (("k", "K"), ("ks", "Ks"), ("KS", "Ks"), ("h", "H")):
        h = _hdr().to_fits()
        h["FILTER"] = written
        path = tmp_path / f"{written}.fits"
        fits.PrimaryHDU(np.ones((2, 6, 7), np.float32), h).writeto(path, overwrite=True)
        assert FR.read_frame_file(path).header.band == band
        assert FR.read_file_header(path).band == band
    h = _hdr().to_fits()
    h["FILTER"] = "J"
    fits.PrimaryHDU(np.ones((2, 6, 7), np.float32), h).writeto(tmp_path / "j.fits")
    assert _error(tmp_path / "j.fits") == "j.fits: FILTER 'J' is not H, K or Ks"
    with pytest.raises(F.FitsLayoutError) as exc:  # the header reader names the path too
        FR.read_file_header(tmp_path / "j.fits")
    assert str(exc.value) == f"{tmp_path / 'j.fits'}: FILTER 'J' is not H, K or Ks"


def test_a_focus_column_in_another_unit_is_refused(tmp_path: Path) -> None:
    """F3: a FOCUSNM column with TUNIT 'um' was read as nm (R^2 of -7e5, no word said)."""
    prim = fits.PrimaryHDU(np.ones((3, 6, 7), np.float32), _hdr().to_fits())
    units = [("um", False), ("mm", False), ("micron", False), ("nm", True), ("nm RMS", True)]
    units += [("NM", True), ("nm (RMS)", True), ("nm RMS OPD", True), ("nanometres", True)]
    units += [("UM", False)]  # case-folded before it is judged
    for unit, ok in units:
        col = fits.Column(name="FOCUSNM", format="D", unit=unit, array=np.array([-0.3, 0, 0.3]))
        path = tmp_path / "u.fits"
        fits.HDUList([prim, fits.BinTableHDU.from_columns([col], name="FRAMES")]).writeto(
            path, overwrite=True
        )
        if ok:
            assert FR.read_frame_file(path).focus_nm(2) == 0.3
        else:
            assert _error(path) == (
                f"u.fits: FRAMES column FOCUSNM is in {unit!r} (TUNIT); "
                "the layout's focus is in nm RMS"
            )


def test_the_writer_gives_known_columns_their_units(tmp_path: Path) -> None:
    """F9: the columns fits-layout.md gives a unit carry it as TUNIT; the others carry none."""
    table: dict[str, list[float] | list[int]] = {
        "FOCUSNM": [1.0],
        "ASTIGNM": [200.0],
        "SODIUMKM": [90.0],
        "TIME": [0.5],
        "BATCH": [3],
    }
    path = FW.write_frame_file(tmp_path / "t.fits", np.ones((6, 7), np.float32), _hdr(), table)
    with fits.open(path) as hdul:
        units = dict(zip(hdul["FRAMES"].columns.names, hdul["FRAMES"].columns.units, strict=True))
    assert units == {"FOCUSNM": "nm", "ASTIGNM": "nm", "SODIUMKM": "km", "TIME": "s", "BATCH": ""}
    assert FR.read_frame_file(path).focus_nm(0) == 1.0  # and reads back as nm


def test_a_corrupt_gzip_is_one_line_for_the_header_reader_too(tmp_path: Path) -> None:
    """Review 2026-12-25: read_file_header let zlib.error out of a bad deflate stream."""
    path = FW.write_frame_file(tmp_path / "a.fits", np.ones((2, 6, 7), np.float32), _hdr())
    packed = bytearray(gzip.compress(path.read_bytes()))
    packed[20:60] = bytes(40)  # the deflate stream's start overwritten
    bad = tmp_path / "a.fits.gz"
    bad.write_bytes(bytes(packed))
    cut = tmp_path / "cut.fits.gz"  # a stream that ends inside the primary header
    cut.write_bytes(gzip.compress(path.read_bytes())[:40])
    for read in (FR.read_frame_file, FR.read_file_header):
        for broken in (bad, cut):
            with pytest.raises(F.FitsLayoutError) as exc:
                read(broken)
            message = str(exc.value)
            assert message.startswith(f"{broken}: ") and "\n" not in message


def test_a_file_that_is_not_fits_gets_no_advice_for_programmers(tmp_path: Path) -> None:
    """F6: astropy's 'try with ignore_missing_simple=True' is an argument no command has."""
    path = tmp_path / "g.fits"
    path.write_bytes(b"not a FITS file " * 300)
    want = (
        "g.fits: not a readable FITS file (No SIMPLE card found, this file does not appear "
        "to be a valid FITS file)"
    )
    assert _error(path) == want
    with pytest.raises(F.FitsLayoutError) as exc:
        FR.read_file_header(path)
    assert str(exc.value) == f"{path}: " + want.removeprefix("g.fits: ")


def test_model_export_warns_of_backgrounds_of_another_setting(
    tiny_model: TinyModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """F8, in model-export: backgrounds of another exposure time are said, and subtracted."""
    from model_export.cli import main
    from model_export.data import load_dataset

    data = _star_data(tmp_path / "data", _hdr())
    sky = np.full((2, 24, 24), 100.0, np.float32)
    FW.write_frame_file(data / "bg.fits", sky, _hdr("SKY"))
    assert load_dataset(data, window_px=16).background_mismatch is None  # nothing to say
    FW.write_frame_file(data / "bg.fits", sky, _hdr("SKY", exptime_s=1.0), overwrite=True)
    mismatch = load_dataset(data, window_px=16).background_mismatch
    assert mismatch == "EXPTIME 1 s (the frames: 0.01 s)"
    argv = ["evaluate", "--model", str(tiny_model.path), "--data", str(data)]
    assert main([*argv, "--out", str(tmp_path / "ev")]) == 0
    assert (
        f"model-export: warning: the backgrounds of {data} have EXPTIME 1 s (the frames: 0.01 s); "
        "they are subtracted all the same"
    ) in capsys.readouterr().err.splitlines()
    # and training says it too, in its log
    train = ["train", "--data", str(data), "--epochs", "1", "--window", "16", "--width", "8"]
    assert main([*train, "--threads", "1", "--out", str(tmp_path / "run")]) == 0
    assert (
        f"[S4] warning: the backgrounds of {data} have EXPTIME 1 s (the frames: 0.01 s); "
        "they are subtracted all the same"
    ) in capsys.readouterr().out.splitlines()
