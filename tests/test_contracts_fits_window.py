"""The FITS layout, the shared window extraction, the sodium formula and model metadata."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from service import fitsfiles as F
from service import fitsread as FR
from service import fitswrite as FW
from service import manifests as MF
from service import model_meta as M
from service import sodium as S
from service import window as W


def _hdr(**kw: object) -> F.FileHeader:
    base: dict[str, object] = {
        "imagetyp": "OBJECT",
        "exptime_s": 0.01,
        "band": "K",
        "pixscale_arcsec": 0.05,
    }
    base.update(kw)
    return F.FileHeader(**base)  # type: ignore[arg-type]


def test_uint16_cube_round_trip_uses_bzero(tmp_path: Path) -> None:
    cube = (np.arange(2 * 3 * 5).reshape(2, 3, 5) + 65000).astype(np.uint16)
    table = {"FOCUSNM": np.array([-10.0, 20.0]), "BATCH": np.array([4, 4])}
    p = FW.write_frame_file(tmp_path / "a.fits", cube, _hdr(focus_nm=5.0, mag=11.2), table)
    with fits.open(p) as hdul:
        assert hdul[0].header["BITPIX"] == 16 and hdul[0].header["BZERO"] == 32768
        assert hdul[0].header["NAXIS1"] == 5  # NAXIS1 is x
    f = FR.read_frame_file(p)
    np.testing.assert_array_equal(f.data, cube)
    assert f.header.mag == 11.2 and f.kind.value == "object"
    assert f.focus_nm(1) == 20.0  # the table overrides the header
    assert f.table["BATCH"].dtype.isnative


def test_2d_frame_reads_as_one_frame_and_header_focus(tmp_path: Path) -> None:
    p = FW.write_frame_file(tmp_path / "b.fits", np.ones((3, 4), np.float32), _hdr(focus_nm=7.0))
    f = FR.read_frame_file(p)
    assert f.data.shape == (1, 3, 4) and f.focus_nm(0) == 7.0


def test_directory_is_sorted_and_split(tmp_path: Path) -> None:
    for name, typ in [("c.fits", "OBJECT"), ("a.fits", "DARK"), ("b.fits", "OBJECT")]:
        FW.write_frame_file(tmp_path / name, np.zeros((2, 2), np.int32), _hdr(imagetyp=typ))
    (tmp_path / "notes.txt").write_text("ignored")
    assert [p.name for p in FR.list_frame_files(tmp_path)] == ["a.fits", "b.fits", "c.fits"]
    bgs, objs = FR.split_directory(tmp_path)
    assert [f.path.name for f in bgs] == ["a.fits"]
    assert [f.path.name for f in objs] == ["b.fits", "c.fits"]


def test_bad_files_give_one_line_errors(tmp_path: Path) -> None:
    (tmp_path / "junk.fits").write_bytes(b"not fits at all")
    with pytest.raises(F.FitsLayoutError) as exc:
        FR.read_frame_file(tmp_path / "junk.fits")
    assert "\n" not in str(exc.value)
    fits.PrimaryHDU(np.zeros((2, 2))).writeto(tmp_path / "nokw.fits")
    with pytest.raises(F.FitsLayoutError, match="IMAGETYP"):
        FR.read_frame_file(tmp_path / "nokw.fits")
    with pytest.raises(F.FitsLayoutError, match="FILTER"):
        _hdr(band="V")


def test_write_is_atomic_and_refuses_overwrite(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    p = FW.write_frame_file(tmp_path / "a.fits", np.zeros((2, 2), np.int32), _hdr())
    with pytest.raises(F.FitsLayoutError, match="exists"):
        FW.write_frame_file(p, np.zeros((2, 2), np.int32), _hdr())
    with pytest.raises(F.FitsLayoutError):
        FW.write_frame_file(tmp_path / "x.fits", np.zeros((2, 2)), _hdr(), {"FOCUSNM": [1, 2]})
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.fits"]  # no temporaries left
    # a write interrupted halfway: no file under the new name, the replaced one unchanged
    before = p.read_bytes()

    def half_then_interrupt(self: fits.HDUList, name: object, **kw: object) -> None:
        Path(str(name)).write_bytes(before[:1000])
        raise KeyboardInterrupt

    monkeypatch.setattr(fits.HDUList, "writeto", half_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        FW.write_frame_file(tmp_path / "new.fits", np.ones((2, 2), np.int32), _hdr())
    with pytest.raises(KeyboardInterrupt):
        FW.write_frame_file(p, np.ones((2, 2), np.int32), _hdr(), overwrite=True)
    monkeypatch.undo()
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.fits"]
    assert p.read_bytes() == before
    np.testing.assert_array_equal(FR.read_frame_file(p).data, np.zeros((1, 2, 2)))


@pytest.mark.parametrize(
    ("data", "bitpix"),
    [
        (np.array([[0, 255]], np.uint8), 16),
        (np.array([[-128, 127]], np.int8), 16),
        (np.array([[0.5, -2.0]], np.float16), -32),
        (np.array([[0, 2**31 - 1]], np.uint32), 32),
        (np.array([[-(2**31), 7]], np.int64), 32),
        (np.array([[0, 2**32 + 5]], np.uint64), -64),
        (np.array([[-(2**40), 3]], np.int64), -64),
    ],
)
def test_other_dtypes_are_widened_never_wrapped(
    tmp_path: Path, data: np.ndarray, bitpix: int
) -> None:
    # fits-frames.md has BITPIX 16, 32, -32 and -64 only; values must survive
    p = FW.write_frame_file(tmp_path / "w.fits", data, _hdr())
    with fits.open(p) as hdul:
        assert hdul[0].header["BITPIX"] == bitpix
    got = FR.read_frame_file(p).data.astype(np.float64)
    np.testing.assert_array_equal(got.ravel(), data.astype(np.float64).ravel())


def test_a_truncated_file_is_one_error_and_no_warning(tmp_path: Path) -> None:
    import warnings

    cube = np.arange(4 * 40 * 40, dtype=np.float32).reshape(4, 40, 40)
    whole = FW.write_frame_file(tmp_path / "whole.fits", cube, _hdr())
    cut = tmp_path / "cut.fits"
    cut.write_bytes(whole.read_bytes()[:20_000])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # astropy's own warning would fail here
        with pytest.raises(F.FitsLayoutError, match=r"cut\.fits: truncated"):
            FR.read_frame_file(cut)
        assert FR.read_frame_file(whole).data.shape == (4, 40, 40)


def test_window_is_centred_on_the_star_and_background_removed() -> None:
    rng = np.random.default_rng(1)
    img = 1000.0 + rng.normal(0, 1, (40, 50))
    yy, xx = np.mgrid[:40, :50]
    img += 500.0 * np.exp(-((yy - 23) ** 2 + (xx - 31) ** 2) / 4.0)
    bg = np.full((40, 50), 1000.0)
    win = W.preprocess(img, window_px=16, background=bg)
    assert win.shape == (16, 16) and win.dtype == np.float32
    assert np.unravel_index(np.argmax(win), win.shape) == (8, 8)
    assert abs(float(win.sum()) - 500.0 * 4.0 * np.pi) < 0.05 * 500.0 * 4.0 * np.pi


def test_window_pads_at_the_edge_and_masks_bad_pixels() -> None:
    img = np.zeros((10, 10), np.float32)
    img[0, 0] = 50.0
    img[5, 5] = 1e6
    mask = np.zeros((10, 10), bool)
    mask[5, 5] = True
    win = W.preprocess(img, window_px=6, bad_pixel_mask=mask)
    assert win[3, 3] == 50.0 and win.sum() == 50.0  # zero-padded, hot pixel removed


def test_master_background_median_rejects_outliers() -> None:
    frames = np.full((5, 3, 3), 10.0)
    frames[2, 1, 1] = 1e5
    np.testing.assert_allclose(W.master_background(frames), 10.0)


def test_sodium_focus_matches_conventions() -> None:
    a = S.sodium_focus_nm(np.array([88e3, 90e3, 92e3]))
    # conventions.md: 88-92 km gives about +1092 to -1045 nm RMS
    np.testing.assert_allclose(a, [1092.4, 0.0, -1044.9], atol=0.5)
    np.testing.assert_allclose(S.sodium_altitude_m(a), [88e3, 90e3, 92e3])
    assert S.sodium_change_km(float(a[0])) == pytest.approx(-2.0)
    # the focus interval of a layer, low to high, whichever way the altitudes come
    assert S.focus_range_nm((88e3, 92e3)) == (float(a[2]), float(a[0]))
    assert S.focus_range_nm((92e3, 88e3)) == (float(a[2]), float(a[0]))


def test_sodium_focus_is_the_z4_part_of_the_layer_distance_change() -> None:
    """Physics: a source at distance h instead of h0 curves the wavefront by r^2/2 (1/h - 1/h0).

    Its Noll Z4 coefficient over the unobstructed pupil (projected numerically,
    piston beside it; r^2 is exactly piston + Z4, so on any grid) is the focus; a
    lower layer curves it more: positive focus.
    """
    from sim_bench.zernike import ModeProjector, polar_grid, zernike_basis

    n = 128
    rho, _ = polar_grid(n_px=n, diameter_m=S.KECK_DIAMETER_M)
    disk = (rho <= 1.0).astype(np.float64)
    proj = ModeProjector(
        basis=zernike_basis([1, 4], n_px=n, diameter_m=S.KECK_DIAMETER_M), weights=disk
    )
    r_m = rho * S.KECK_DIAMETER_M / 2
    for h_m in (88e3, 89.3e3, 91e3, 92e3):
        sag_nm = 1e9 * r_m**2 / 2 * (1 / h_m - 1 / S.SODIUM_REFERENCE_M)
        a4_nm = float(proj.coefficients(sag_nm * disk)[1])
        assert a4_nm == pytest.approx(float(S.sodium_focus_nm(h_m)), rel=1e-9)


def _meta(**kw: object) -> M.ModelMetadata:
    base: dict[str, object] = {
        "name": "t",
        "band": "H",
        "pixscale_arcsec": 0.0467,
        "input_shape": (32, 32),
        "scenario": "S4",
        "valid_range_nm": (-1200.0, 1200.0),
    }
    base.update(kw)
    return M.ModelMetadata(**base)  # type: ignore[arg-type]


def test_model_metadata_round_trip_and_validation() -> None:
    meta = _meta(metrics={"rmse_nm": 20.0})
    assert M.parse_metadata(meta.to_props()) == meta
    assert meta.window_px == 32
    with pytest.raises(M.ModelMetadataError, match="not a focusloop model"):
        M.parse_metadata({})
    bad = meta.model_dump()
    bad["valid_range_nm"] = (5.0, -5.0)
    with pytest.raises(M.ModelMetadataError, match=r"valid_range_nm|lo < hi"):
        M.parse_metadata({M.METADATA_KEY: M.ModelMetadata.model_construct(**bad).model_dump_json()})
    # the range guard clips every estimate into the range: it must hold 0
    bad["valid_range_nm"] = (200.0, 300.0)
    with pytest.raises(M.ModelMetadataError, match="must contain 0"):
        M.parse_metadata({M.METADATA_KEY: M.ModelMetadata.model_construct(**bad).model_dump_json()})
    assert M.model_id("ab" * 32) == "ab" * 6


def test_read_gives_native_byte_order_and_plain_permissions(tmp_path: Path) -> None:
    import os
    import stat

    p = FW.write_frame_file(tmp_path / "f.fits", np.ones((2, 3), np.float32), _hdr())
    f = FR.read_frame_file(p)
    assert f.data.dtype.isnative and f.data.dtype == np.float32
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask


def _one_line_error(path: Path) -> str:
    with pytest.raises(F.FitsLayoutError) as exc:
        FR.read_frame_file(path)
    message = str(exc.value)
    assert "\n" not in message and message.startswith(f"{path}: ")
    return path.name + message.removeprefix(str(path))


def test_malformed_files_are_one_line_errors_naming_the_file(tmp_path: Path) -> None:
    cube = np.ones((2, 4, 5), np.float32)
    good = FW.write_frame_file(tmp_path / "good.fits", cube, _hdr())
    raw = bytearray(good.read_bytes())
    i = raw.find(b"EXPTIME =")
    raw[i : i + 80] = b"EXPTIME = 1.0.0x".ljust(80)  # a card astropy cannot parse
    (tmp_path / "badcard.fits").write_bytes(bytes(raw))
    assert "header card EXPTIME cannot be parsed" in _one_line_error(tmp_path / "badcard.fits")
    image = fits.ImageHDU(np.zeros(2), name="FRAMES")
    fits.HDUList([fits.PrimaryHDU(cube, _hdr().to_fits()), image]).writeto(tmp_path / "img.fits")
    assert "FRAMES extension is ImageHDU, not a table" in _one_line_error(tmp_path / "img.fits")
    FW.write_frame_file(tmp_path / "strfocus.fits", cube, _hdr(), {"FOCUSNM": ["x", "y"]})
    message = _one_line_error(tmp_path / "strfocus.fits")
    assert "FRAMES column FOCUSNM is not one number per frame" in message


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("FOCUSNM", "abc", "keyword FOCUSNM is not a number ('abc')"),
        ("MAG", "bright", "keyword MAG is not a number ('bright')"),
        ("EXPTIME", "abc", "keyword EXPTIME is not a number ('abc')"),
        ("PIXSCALE", "x", "keyword PIXSCALE is not a number ('x')"),
        ("EXPTIME", True, "keyword EXPTIME is not a number (True)"),
        ("GAIN", False, "keyword GAIN is not a number (False)"),
    ],
)
def test_bad_numeric_keywords_name_the_file_once_and_the_keyword(
    tmp_path: Path, key: str, value: object, expected: str
) -> None:
    h = _hdr().to_fits()
    h[key] = value
    fits.PrimaryHDU(np.ones((3, 4), np.float32), h).writeto(tmp_path / "k.fits")
    assert _one_line_error(tmp_path / "k.fits") == f"k.fits: {expected}"


def test_writer_casts_numbers_and_refuses_what_fits_cannot_hold(tmp_path: Path) -> None:
    frame = np.ones((3, 4), np.float32)
    p = FW.write_frame_file(tmp_path / "a.fits", frame, _hdr(focus_nm=0, mag=11, gain_e_per_adu=2))
    with fits.open(p) as hdul:
        for key in ("FOCUSNM", "MAG", "GAIN", "EXPTIME"):
            assert type(hdul[0].header[key]) is float  # fits-frames.md: float keywords
    bad: list[tuple[str, F.FileHeader, dict[str, object] | None, str]] = [
        ("nan.fits", _hdr(focus_nm=float("nan")), None, "keyword FOCUSNM is nan"),
        ("inf.fits", _hdr(exptime_s=float("inf")), None, "keyword EXPTIME is inf"),
        ("x.fits", _hdr(extra={"SODIUMKM": float("nan")}), None, "keyword SODIUMKM is nan"),
        ("c.fits", _hdr(), {"PHASE": np.array([1j])}, "FRAMES column PHASE has dtype complex"),
        ("u.fits", _hdr(), {"ID": np.array([2**63 + 5], np.uint64)}, "FRAMES column ID holds"),
        ("o.fits", _hdr(), {"OBJ": np.array([None], object)}, "FRAMES column OBJ has dtype"),
        ("z.fits.gz", _hdr(), None, "the writer does not compress"),
    ]
    for name, header, table, expected in bad:
        with pytest.raises(F.FitsLayoutError) as exc:
            FW.write_frame_file(tmp_path / name, frame, header, table)  # type: ignore[arg-type]
        assert str(exc.value).startswith(f"{name}: ") and expected in str(exc.value)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.fits"]  # nothing else written
    ok = FW.write_frame_file(
        tmp_path / "b.fits", frame, _hdr(), {"ID": np.array([2**63 - 1], np.uint64)}
    )
    assert int(FR.read_frame_file(ok).table["ID"][0]) == 2**63 - 1


def test_a_nan_focus_in_the_table_is_unknown(tmp_path: Path) -> None:
    cube = np.ones((2, 3, 3), np.float32)
    p = FW.write_frame_file(tmp_path / "n.fits", cube, _hdr(focus_nm=5.0), {"FOCUSNM": [np.nan, 2]})
    f = FR.read_frame_file(p)
    assert f.focus_nm(0) is None and f.focus_nm(1) == 2.0  # no fall-back to the header


def test_durable_write_fsyncs_the_file_and_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.atomic

    synced: list[int] = []
    monkeypatch.setattr(service.atomic.os, "fsync", synced.append)
    FW.write_frame_file(tmp_path / "a.fits", np.ones((2, 2), np.float32), _hdr())
    assert synced == []
    FW.write_frame_file(tmp_path / "b.fits", np.ones((2, 2), np.float32), _hdr(), durable=True)
    assert len(synced) == 2


def test_only_our_manifests_say_a_run_is_unfinished(tmp_path: Path) -> None:
    import json

    assert MF.unfinished_manifest(tmp_path) is None
    (tmp_path / "dataset.json").write_text(json.dumps({"tool": "other", "complete": False}))
    assert MF.unfinished_manifest(tmp_path) is None
    ramp = {"format": 1, "kind": "dataset", "complete": False}  # the wrong kind for its name
    (tmp_path / "ramp.json").write_text(json.dumps(ramp))
    assert MF.unfinished_manifest(tmp_path) is None
    (tmp_path / "ramp.json").write_text(json.dumps({**ramp, "kind": "ramp"}))
    assert MF.unfinished_manifest(tmp_path) == tmp_path / "ramp.json"
