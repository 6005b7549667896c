"""Offline estimation: the shared preprocessing, range clip, cube averages, scores, the CLI."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from conftest import TinyModel
from test_daemon_support import star_frame
from test_e2e_support import (
    BAND,
    CODE_DX,
    PIXSCALE_ARCSEC,
    OracleStream,
    oracle_metadata,
    write_oracle_model,
)

from service.clitools import run_cli
from service.fitsfiles import FileHeader
from service.fitswrite import write_frame_file
from service.offline import CUBE_INDEX, OnnxEstimator, estimate_files, score

ESTIMATE = ["service.commands.estimate"]


def _cli(*argv: str) -> int:
    return run_cli("focusloop", "", ESTIMATE, ["estimate", *argv])


def _ramp(d: Path, steps: list[float], shots: int, noise_adu: float = 20.0) -> None:
    stream = OracleStream(np.random.default_rng(5), noise_adu=noise_adu)
    hdr = dict(exptime_s=0.01, band=BAND, pixscale_arcsec=PIXSCALE_ARCSEC)
    write_frame_file(
        d / "bg.fits",
        np.stack([stream.background() for _ in range(10)]),
        FileHeader(imagetyp="BACKGROUND", **hdr),  # type: ignore[arg-type]
    )
    for i, f in enumerate(steps):
        cube = np.stack([stream.next_exposure(f)[0] for _ in range(shots)])
        write_frame_file(
            d / f"step_{i:03d}.fits",
            cube,
            FileHeader(imagetyp="OBJECT", focus_nm=f, **hdr),  # type: ignore[arg-type]
        )


def _read(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_score_mean_removed() -> None:
    truth = np.linspace(-300, 300, 61)
    s = score(truth + 100.0, truth)
    assert s.rmse_nm == pytest.approx(100.0)
    assert s.rmse_mean_removed_nm == pytest.approx(0.0, abs=1e-9)
    assert s.r2_mean_removed == pytest.approx(1.0)
    assert s.r2 < 0.9
    with pytest.raises(ValueError):
        score([1.0], [1.0])


def test_cli_per_frame_and_range_clip(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "ramp"
    data.mkdir()
    _ramp(data, [-800.0, -200.0, 0.0, 200.0, 800.0], shots=6)
    model = write_oracle_model(tmp_path / "oracle.onnx", valid_range_nm=(-500.0, 500.0))
    out = tmp_path / "est.csv"
    rc = _cli(str(data), "--model", str(model), "--out", str(out))
    assert rc == 0
    rows = _read(out)
    assert list(rows[0]) == ["file", "index", "estimate_nm", "raw_estimate_nm", "focus_nm"]
    assert len(rows) == 30  # backgrounds are not estimated
    truth = np.array([float(r["focus_nm"]) for r in rows])
    raw = np.array([float(r["raw_estimate_nm"]) for r in rows])
    est = np.array([float(r["estimate_nm"]) for r in rows])
    # per-frame noise: 20 ADU / 2 ADU per nm = 10 nm
    assert np.abs(raw - truth).max() < 50.0
    np.testing.assert_allclose(est, np.clip(raw, -500.0, 500.0))
    assert est.max() == 500.0 and raw.max() > 700.0
    printed = capsys.readouterr().out
    assert "R^2" in printed and "raw estimate" in printed and "oracle-test" in printed


def test_cli_warns_about_an_interrupted_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "ramp"
    data.mkdir()
    _ramp(data, [-200.0, 200.0], shots=2)
    (data / "ramp.json").write_text('{"format": 1, "kind": "ramp", "complete": false}')
    model = write_oracle_model(tmp_path / "oracle.onnx", valid_range_nm=(-500.0, 500.0))
    assert _cli(str(data), "--model", str(model), "--out", str(tmp_path / "e.csv")) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and "ramp.json" in err[0] and "interrupted" in err[0]
    assert len(_read(tmp_path / "e.csv")) == 4  # the files present are estimated
    # a ramp.json of another tool is just another file: no warning
    (data / "ramp.json").write_text('{"tool": "other", "complete": false}')
    assert _cli(str(data), "--model", str(model), "--out", str(tmp_path / "e.csv")) == 0
    assert "warning" not in capsys.readouterr().err


def test_cli_average_cubes_beats_single_frames(tmp_path: Path) -> None:
    data = tmp_path / "ramp"
    data.mkdir()
    steps = list(np.arange(-300.0, 301.0, 50.0))
    _ramp(data, steps, shots=16, noise_adu=60.0)
    model = write_oracle_model(tmp_path / "oracle.onnx")
    per_frame, averaged = tmp_path / "f.csv", tmp_path / "a.csv"
    args = ["--model", str(model)]
    assert _cli(str(data), *args, "--out", str(per_frame)) == 0
    assert _cli(str(data), *args, "--average-cubes", "--out", str(averaged)) == 0
    rows = _read(averaged)
    assert len(rows) == len(steps) and {r["index"] for r in rows} == {"mean"}
    err_avg = [float(r["estimate_nm"]) - float(r["focus_nm"]) for r in rows]
    err_one = [float(r["estimate_nm"]) - float(r["focus_nm"]) for r in _read(per_frame)]
    # averaging 16 shots beats a single shot by about 4x in RMS error
    assert np.std(err_avg) < 0.5 * np.std(err_one)
    np.testing.assert_allclose([float(r["focus_nm"]) for r in rows], steps)


def test_cli_single_file_uses_its_directory_background(tmp_path: Path) -> None:
    # A fixed-pattern +300 ADU on the coding pixel, in the background and the object
    # frames alike: only the master background removes it (the border median of the
    # no-background fallback leaves it, and reads 150 nm too much).
    stream = OracleStream(np.random.default_rng(5), noise_adu=0.0)
    pattern = np.zeros(stream.frame_shape, np.uint16)
    c = stream.frame_shape[0] // 2
    pattern[c, c + CODE_DX] = 300
    hdr = dict(exptime_s=0.01, band=BAND, pixscale_arcsec=PIXSCALE_ARCSEC)
    write_frame_file(
        tmp_path / "bg.fits",
        np.stack([stream.background() + pattern for _ in range(5)]),
        FileHeader(imagetyp="BACKGROUND", **hdr),  # type: ignore[arg-type]
    )
    write_frame_file(
        tmp_path / "step_000.fits",
        np.stack([stream.next_exposure(250.0)[0] + pattern for _ in range(3)]),
        FileHeader(imagetyp="OBJECT", focus_nm=250.0, **hdr),  # type: ignore[arg-type]
    )
    model = write_oracle_model(tmp_path / "oracle.onnx")
    out = tmp_path / "one.csv"
    argv = [str(tmp_path / "step_000.fits"), "--model", str(model), "--out", str(out)]
    assert _cli(*argv) == 0
    rows = _read(out)
    assert [float(r["estimate_nm"]) for r in rows] == pytest.approx([250.0] * 3, abs=1.0)


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = write_oracle_model(tmp_path / "oracle.onnx")
    out = tmp_path / "x.csv"
    rc = _cli(str(tmp_path / "nope"), "--model", str(model), "--out", str(out))
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("focusloop: error: PATH:") and "\n" not in err
    rc = _cli(str(tmp_path), "--model", "missing.onnx", "--out", str(out))
    assert rc == 2 and "--model" in capsys.readouterr().err
    rc = _cli(str(tmp_path), "--model", str(model), "--out", str(out))
    assert rc == 2 and "no FITS" in capsys.readouterr().err
    assert not out.exists()


def test_resample_reads_another_camera_as_the_daemon_does(
    tiny_model: TinyModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An H file for the tiny K model: rebinned windows, focus times lambda_H / lambda_K."""
    import onnxruntime as ort

    from service.offline import OnnxEstimator, estimate_files
    from service.sampling import BAND_CENTRE_M, resampling_to_model
    from service.window import preprocess

    pixscale = 0.025 * BAND_CENTRE_M["H"] / BAND_CENTRE_M["K"]  # zoom 2
    frames = np.stack([star_frame(f, shape=(40, 40), sigma_px=2.5) for f in (4000.0, 9000.0)])
    hdr = dict(exptime_s=0.01, band="H", pixscale_arcsec=pixscale)
    path = tmp_path / "h.fits"
    write_frame_file(path, frames, FileHeader(imagetyp="OBJECT", **hdr))  # type: ignore[arg-type]
    session = ort.InferenceSession(str(tiny_model.path), providers=["CPUExecutionProvider"])
    est = OnnxEstimator(session, tiny_model.meta)
    rows = estimate_files([path], est, resample=True)
    res = resampling_to_model(tiny_model.meta, frame_band="H", frame_pixscale_arcsec=pixscale)
    want = [
        tiny_model.predict_nm(float(preprocess(f, window_px=16, resampling=res).sum()))
        * res.focus_scale
        for f in frames
    ]
    # 9000 ADU reads 90 nm in the model's units, inside its +-600 nm range: no clip
    assert [r.raw_estimate_nm for r in rows] == pytest.approx(want, rel=1e-5)
    assert [r.estimate_nm for r in rows] == pytest.approx(want, rel=1e-5)
    plain = estimate_files([path], est)
    assert plain[0].raw_estimate_nm != pytest.approx(want[0], rel=1e-3)
    # a camera too far from the model's sampling: one line naming the zoom, no CSV
    (tmp_path / "far").mkdir()
    write_frame_file(
        tmp_path / "far" / "x.fits",
        frames,
        FileHeader(imagetyp="OBJECT", exptime_s=0.01, band="H", pixscale_arcsec=0.5),
    )
    out = tmp_path / "x.csv"
    argv = [str(tmp_path / "far"), "--model", str(tiny_model.path), "--resample", "--out", str(out)]
    rc = _cli(*argv)
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
    far = tmp_path / "far" / "x.fits"
    assert rc == 2 and err.startswith(f"focusloop: error: PATH: {far}: frame (H, 0.5")
    assert "zoom of 0.0759" in err
    assert not out.exists()


def _oracle_estimator(tmp_path: Path) -> OnnxEstimator:
    import onnxruntime as ort

    path = write_oracle_model(tmp_path / "oracle.onnx")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return OnnxEstimator(session, oracle_metadata())


def _cube(path: Path, focus: list[float], *, table: bool = True) -> Path:
    """Noise-free oracle frames at ``focus`` (nm); the focus per frame in FRAMES."""
    stream = OracleStream(np.random.default_rng(1), noise_adu=0.0)
    cube = np.stack([stream.next_exposure(f)[0] for f in focus])
    hdr = FileHeader(imagetyp="OBJECT", exptime_s=0.01, band=BAND, pixscale_arcsec=PIXSCALE_ARCSEC)
    cols = {"FOCUSNM": np.asarray(focus, dtype=np.float64)} if table else None
    return write_frame_file(path, cube, hdr, cols)


def test_average_cubes_is_per_focus_step_not_per_file(tmp_path: Path) -> None:
    """One cube of 3 steps x 4 shots: 3 rows; a step across two files: 1 row."""
    est = _oracle_estimator(tmp_path)
    one = tmp_path / "one"
    one.mkdir()
    cube = _cube(one / "ramp.fits", [-200.0] * 4 + [0.0] * 4 + [200.0] * 4)
    rows = estimate_files([cube], est, average_cubes=True)
    assert [(r.file, r.index, r.focus_nm) for r in rows] == [
        ("ramp.fits", CUBE_INDEX, -200.0),
        ("ramp.fits", CUBE_INDEX, 0.0),
        ("ramp.fits", CUBE_INDEX, 200.0),
    ]
    assert [r.estimate_nm for r in rows] == pytest.approx([-200.0, 0.0, 200.0], abs=0.5)
    # the recorder cuts cubes by frame count: the 100 nm step starts in a.fits
    two = tmp_path / "two"
    two.mkdir()
    a = _cube(two / "a.fits", [-100.0] * 3 + [100.0] * 2)
    b = _cube(two / "b.fits", [100.0] * 2 + [300.0] * 3)
    rows = estimate_files([a, b], est, average_cubes=True)
    assert [(r.file, r.focus_nm) for r in rows] == [
        ("a.fits", -100.0),
        ("a.fits", 100.0),
        ("b.fits", 300.0),
    ]
    assert [r.estimate_nm for r in rows] == pytest.approx([-100.0, 100.0, 300.0], abs=0.5)
    # frames of unknown focus (real observing data): one average per file, as before
    rows = estimate_files(
        [_cube(two / f"u{i}.fits", [50.0 * i] * 3, table=False) for i in range(2)],
        est,
        average_cubes=True,
    )
    assert [(r.file, r.focus_nm) for r in rows] == [("u0.fits", None), ("u1.fits", None)]
    assert [r.estimate_nm for r in rows] == pytest.approx([0.0, 50.0], abs=0.5)


def test_a_nan_focus_is_unknown_and_a_background_of_another_shape_is_an_error(
    tmp_path: Path,
) -> None:
    from service.fitsfiles import FitsLayoutError

    est = _oracle_estimator(tmp_path)
    path = tmp_path / "n.fits"
    stream = OracleStream(np.random.default_rng(1), noise_adu=0.0)
    hdr = dict(exptime_s=0.01, band=BAND, pixscale_arcsec=PIXSCALE_ARCSEC)
    cube = np.stack([stream.next_exposure(f)[0] for f in (10.0, 20.0)])
    write_frame_file(
        path,
        cube,
        FileHeader(imagetyp="OBJECT", focus_nm=5.0, **hdr),  # type: ignore[arg-type]
        {"FOCUSNM": np.array([np.nan, 20.0])},
    )
    rows = estimate_files([path], est)
    assert [r.focus_nm for r in rows] == [None, 20.0]  # a NaN does not fall back to the header
    write_frame_file(
        tmp_path / "bg.fits",
        np.full((3, 20, 20), 100, np.uint16),
        FileHeader(imagetyp="BACKGROUND", **hdr),  # type: ignore[arg-type]
    )
    with pytest.raises(FitsLayoutError, match=r"n\.fits: frames of .* px, but the backgrounds"):
        estimate_files([path], est)


def test_a_camera_the_daemon_refuses_is_estimated_with_a_warning(
    tiny_model: TinyModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import onnxruntime as ort

    from service.offline import CameraMismatchError, daemon_verdict

    meta = tiny_model.meta  # K, 0.05 arcsec/px, 16 px window
    frames = np.stack([star_frame(4000.0, shape=(24, 24)) for _ in range(3)])
    for name, band, pix in (("h.fits", "H", 0.05), ("coarse.fits", "K", 0.07)):
        hdr = FileHeader(imagetyp="OBJECT", exptime_s=0.01, band=band, pixscale_arcsec=pix)
        write_frame_file(tmp_path / name, frames, hdr)
    session = ort.InferenceSession(str(tiny_model.path), providers=["CPUExecutionProvider"])
    said: list[str] = []
    rows = estimate_files(
        [tmp_path / "h.fits", tmp_path / "coarse.fits"],
        OnnxEstimator(session, meta),
        warn=said.append,
    )
    assert len(rows) == 6  # still estimated, as the paper scores another camera
    assert len(said) == 2  # once per camera, not per frame
    assert "(band)" in said[0] and "(pixscale)" in said[1] and "--resample" in said[0]
    # stderr captured (not a terminal): no bar, so each warning is a whole line of its own
    capsys.readouterr()
    csv = str(tmp_path / "e.csv")
    assert _cli(str(tmp_path), "--model", str(tiny_model.path), "--out", csv) == 0
    err = capsys.readouterr().err
    assert "\r" not in err and "file/s" not in err
    assert [
        ln.removeprefix(f"focusloop: warning: {tmp_path}/")[:10] for ln in err.splitlines()
    ] == [
        "coarse.fit",
        "h.fits: H ",
    ]
    # the daemon's verdict itself: its band and its 10 % pixel-scale tolerance
    same = dict(band="K", shape=(24, 24), resample=False)
    assert daemon_verdict(meta, pixscale_arcsec=0.054, **same) is None  # type: ignore[arg-type]
    assert daemon_verdict(meta, pixscale_arcsec=0.056, **same) == "pixscale"  # type: ignore[arg-type]
    # frames smaller than the window: refused, one line, no CSV
    small = tmp_path / "small"
    small.mkdir()
    write_frame_file(small / "s.fits", frames[:, :12, :12], FileHeader(
        imagetyp="OBJECT", exptime_s=0.01, band="K", pixscale_arcsec=0.05))  # fmt: skip
    with pytest.raises(CameraMismatchError, match="12 x 12 px are smaller"):
        estimate_files([small / "s.fits"], OnnxEstimator(session, meta))
    out = tmp_path / "s.csv"
    assert _cli(str(small), "--model", str(tiny_model.path), "--out", str(out)) == 2
    assert "smaller than the model's window" in capsys.readouterr().err
    assert not out.exists()


def test_hostile_files_are_refused_in_one_line_naming_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Fuzz F3a, F8, F10: NaN pixels, a refused master, an infinite focus; no CSV, no traceback."""
    from astropy.io import fits

    model = write_oracle_model(tmp_path / "oracle.onnx")
    stream = OracleStream(np.random.default_rng(2), noise_adu=0.0)
    hdr = FileHeader(imagetyp="OBJECT", exptime_s=0.01, band=BAND, pixscale_arcsec=PIXSCALE_ARCSEC)
    good = np.stack([stream.next_exposure(f)[0] for f in (0.0, 100.0, 200.0)]).astype(np.float32)
    background = np.stack([stream.background() for _ in range(3)]).astype(np.float32)
    ny, nx = good.shape[1:]
    nan_obj = good.copy()
    nan_obj[2, 3, 3] = np.nan
    nan_bg = background.copy()
    nan_bg[1, 0, 0] = np.inf
    wild_obj = good.copy()
    wild_obj[1, 4, 4] = -5e9  # the daemon rejects it (pixel_range): estimate must not score it
    wide_obj = np.rint(good).astype(np.int64)  # a 64-bit integer file can hold one too
    wide_obj[2, 0, 0] = 2**33
    bg_hdr = FileHeader(
        imagetyp="BACKGROUND", exptime_s=0.01, band=BAND, pixscale_arcsec=PIXSCALE_ARCSEC
    )
    cases = {
        "nan_pixel": (nan_obj, background, None, "{d}/obj.fits: frame 2 has NaN or inf pixels"),
        "nan_background": (good, nan_bg, None, "{d}/bg.fits: frame 1 has NaN or inf pixels"),
        "pixel_range": (
            wild_obj,
            background,
            None,
            "{d}/obj.fits: frame 1 has pixels beyond +-2^32 ADU, which the daemon rejects "
            "(pixel_range)",
        ),
        "pixel_range_int64": (
            wide_obj,
            background,
            None,
            "{d}/obj.fits: frame 2 has pixels beyond +-2^32 ADU, which the daemon rejects "
            "(pixel_range)",
        ),
        "saturated_background": (
            good,
            np.full((3, ny, nx), 70000.0, np.float32),
            None,
            "the master background of {d}/bg.fits cannot be used: its median 70000 ADU "
            "is at or beyond saturation (60000 ADU)",
        ),
        "inf_focus": (
            good,
            background,
            [0.0, np.inf, 200.0],
            "{d}/obj.fits: frame 1 has FOCUSNM inf (not a focus; NaN marks an unknown one)",
        ),
    }
    for name, (obj, bg, focus, want) in cases.items():
        d = tmp_path / name
        d.mkdir()
        write_frame_file(d / "bg.fits", bg, bg_hdr)
        # the writer refuses nothing of this: the FRAMES table goes in by astropy
        hdus = [fits.PrimaryHDU(obj, hdr.to_fits())]
        if focus is not None:
            col = fits.Column(name="FOCUSNM", format="D", array=np.asarray(focus))
            hdus.append(fits.BinTableHDU.from_columns([col], name="FRAMES"))
        fits.HDUList(hdus).writeto(d / "obj.fits")
        out = tmp_path / f"{name}.csv"
        for extra in ([], ["--average-cubes"]):
            rc = _cli(str(d), "--model", str(model), "--out", str(out), *extra)
            err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
            assert rc == 2, (name, err)
            assert err == f"focusloop: error: PATH: {want.format(d=d)}", name
            assert not out.exists()


def test_a_bad_later_file_is_named_and_each_object_file_read_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Black-box FITS audit 2026-12-25, F1, F2: the error named the first object file.

    Building the first file's master background read the whole directory, and
    that file's name went in front of whatever broke later; the backgrounds
    are now found from the headers, and errors name files by their path.
    Every file's pixels are read once: the objects' by the estimates, the
    backgrounds' by the master.
    """
    from astropy.io import fits

    import service.masters as masters
    import service.offline as offline

    estimator = _oracle_estimator(tmp_path)
    d = tmp_path / "ramp"
    d.mkdir()
    _ramp(d, [-100.0, 0.0, 100.0], shots=2)
    reads: list[str] = []
    real_read = offline.read_frame_file

    def counting_read(path: Path) -> object:
        reads.append(Path(path).name)
        return real_read(path)

    # both readers of pixels: the estimates' and the master backgrounds'
    monkeypatch.setattr(offline, "read_frame_file", counting_read)
    monkeypatch.setattr(masters, "read_frame_file", counting_read)
    rows = estimate_files(offline.expand_paths([d]), estimator)
    assert len(rows) == 6
    assert sorted(reads) == ["bg.fits", "step_000.fits", "step_001.fits", "step_002.fits"]
    monkeypatch.undo()
    # the last step's pixels broken: its own path is named, not step_000's
    with fits.open(d / "step_002.fits") as hdul:
        data = hdul[0].data.astype(np.float32)
        data[1, 2, 2] = np.nan
        fits.PrimaryHDU(data, hdul[0].header).writeto(d / "step_002.fits", overwrite=True)
    out = tmp_path / "e.csv"
    model = tmp_path / "oracle.onnx"
    assert _cli(str(d), "--model", str(model), "--out", str(out)) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == f"focusloop: error: PATH: {d / 'step_002.fits'}: frame 1 has NaN or inf pixels"
    assert not out.exists()


def test_backgrounds_of_another_setting_are_subtracted_with_a_warning(tmp_path: Path) -> None:
    """F8: a background of another filter or exposure time was applied without a word."""
    from astropy.io import fits

    estimator = _oracle_estimator(tmp_path)
    d = tmp_path / "ramp"
    d.mkdir()
    _ramp(d, [0.0, 50.0], shots=2)
    said: list[str] = []
    estimate_files(sorted(d.iterdir()), estimator, warn=said.append)
    assert said == []  # the ramp's own background matches its frames
    with fits.open(d / "bg.fits") as hdul:
        header = hdul[0].header.copy()
        header["EXPTIME"] = 1.0
        fits.PrimaryHDU(hdul[0].data, header).writeto(d / "bg.fits", overwrite=True)
    rows = estimate_files(sorted(d.iterdir()), estimator, warn=said.append)
    assert len(rows) == 4  # subtracted all the same, as fits-frames.md says
    assert said == [
        f"{d / 'step_000.fits'}: the backgrounds of {d} have EXPTIME 1 s (the frames: 0.01 s); "
        "they are subtracted all the same"
    ]  # once per directory and camera, not per file


def test_background_mismatch_names_filter_pixscale_and_exposure_of_that_shape() -> None:
    """Mutation round 2026-12-25: only the EXPTIME branch was tested."""
    from service.fitsfiles import FrameFile
    from service.masters import background_mismatch

    def frames(shape: tuple[int, int], **kw: object) -> FrameFile:
        base: dict[str, object] = {"imagetyp": "SKY", "exptime_s": 0.01, "band": "H"}
        header = FileHeader(**{"pixscale_arcsec": 0.05, **base, **kw})  # type: ignore[arg-type]
        return FrameFile(path=Path("bg.fits"), data=np.zeros((1, *shape)), header=header)

    obj = FileHeader(imagetyp="OBJECT", exptime_s=0.01, band="H", pixscale_arcsec=0.05)
    same = frames((8, 8), pixscale_arcsec=0.05 * (1 + 5e-4))  # within the 1e-3 tolerance
    assert background_mismatch([same], (8, 8), obj) is None
    assert background_mismatch([frames((8, 8), band="K")], (8, 8), obj) == (
        "FILTER K (the frames: H)"
    )
    assert background_mismatch([frames((8, 8), pixscale_arcsec=0.051)], (8, 8), obj) == (
        "PIXSCALE 0.051 (the frames: 0.05)"
    )
    # a background of another shape serves other frames: it is not judged for these
    assert background_mismatch([same, frames((6, 6), band="K")], (8, 8), obj) is None


def test_the_background_warning_of_a_bare_file_name_names_its_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A file named without a directory: the warning names the working directory, not '.'."""
    from astropy.io import fits

    estimator = _oracle_estimator(tmp_path)
    d = tmp_path / "ramp"
    d.mkdir()
    _ramp(d, [0.0], shots=2)
    fits.setval(d / "bg.fits", "EXPTIME", value=1.0)
    monkeypatch.chdir(d)
    said: list[str] = []
    estimate_files([Path("bg.fits"), Path("step_000.fits")], estimator, warn=said.append)
    assert said == [
        f"step_000.fits: the backgrounds of {d} have EXPTIME 1 s (the frames: 0.01 s); "
        "they are subtracted all the same"
    ]
