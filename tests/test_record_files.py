"""Recording frames into FITS: rotation, kinds, the FRAMES table, and replay of a recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.fitsread import split_directory
from service.outgoing import directory_frames
from service.protocol import FrameHeader, FrameKind
from service.record import RecordConfig, Recorder


def _header(seq: int, kind: FrameKind, focus: float | None, **kw: object) -> FrameHeader:
    base: dict[str, object] = dict(
        seq=seq,
        t=1.8e9 + seq * 0.1,
        exptime_s=0.01,
        shape=(6, 7),
        dtype="<u2",
        kind=kind,
        band="H",
        pixscale_arcsec=0.05,
        focus_nm=focus,
        source="test",
    )
    base.update(kw)
    return FrameHeader(**base)  # type: ignore[arg-type]


def _pixels(seq: int, dtype: str = "<u2") -> np.ndarray:
    return (np.arange(42).reshape(6, 7) + 100 * seq).astype(dtype)


def test_rotation_kinds_table_and_roundtrip(tmp_path: Path) -> None:
    rec = Recorder(RecordConfig(out_dir=tmp_path, frames_per_file=4, prefix="r"))
    kinds = [FrameKind.BACKGROUND] * 3 + [FrameKind.OBJECT] * 10
    for seq, kind in enumerate(kinds):
        focus = None if kind is FrameKind.BACKGROUND else 10.0 * seq
        rec.add(_header(seq, kind, focus), _pixels(seq))
    assert len(rec.files) == 2  # two full object cubes; backgrounds still open
    rec.flush()
    names = [p.name for p in rec.files]
    assert names == [
        "r_000001_object.fits",
        "r_000002_object.fits",
        "r_000003_object.fits",
        "r_000004_background.fits",
    ]
    bgs, objs = split_directory(tmp_path)
    assert [f.n_frames for f in bgs] == [3]
    assert [f.n_frames for f in objs] == [4, 4, 2]
    assert bgs[0].header.imagetyp == "BACKGROUND" and "FOCUSNM" not in bgs[0].table
    first = objs[0]
    assert first.data.dtype == np.uint16
    np.testing.assert_array_equal(first.table["SEQ"], [3, 4, 5, 6])
    np.testing.assert_allclose(first.table["TIME"], 1.8e9 + np.array([3, 4, 5, 6]) * 0.1)
    np.testing.assert_allclose(first.table["FOCUSNM"], [30, 40, 50, 60])
    assert first.header.band == "H" and first.header.pixscale_arcsec == 0.05
    assert first.header.date_obs is not None and first.header.date_obs.startswith("2027-01-15")
    # the recording replays with the same pixels and truth
    frames = directory_frames(tmp_path)
    assert [f.kind for f in frames] == kinds
    np.testing.assert_array_equal(frames[5].pixels, _pixels(5))
    assert frames[5].focus_nm == 50.0


def test_format_change_starts_a_new_file_and_gaps_are_counted(tmp_path: Path) -> None:
    rec = Recorder(RecordConfig(out_dir=tmp_path, frames_per_file=100))
    rec.add(_header(0, FrameKind.OBJECT, 1.0), _pixels(0))
    rec.add(_header(1, FrameKind.OBJECT, None), _pixels(1))
    rec.add(_header(5, FrameKind.OBJECT, 2.0, dtype="<f4"), _pixels(5, "<f4"))
    rec.flush()
    assert rec.lost == 3
    _, objs = split_directory(tmp_path)
    assert [f.n_frames for f in objs] == [2, 1]
    assert "FOCUSNM" not in objs[0].table  # one frame of the cube did not know its focus
    assert (objs[1].data.dtype.kind, objs[1].data.dtype.itemsize) == ("f", 4)


def test_max_frames(tmp_path: Path) -> None:
    rec = Recorder(RecordConfig(out_dir=tmp_path, frames_per_file=10, max_frames=3))
    for seq in range(5):
        rec.add(_header(seq, FrameKind.OBJECT, 0.0), _pixels(seq))
    assert rec.done and rec.frames == 3
    rec.flush()
    _, objs = split_directory(tmp_path)
    assert objs[0].n_frames == 3


def test_bad_config(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        Recorder(RecordConfig(out_dir=tmp_path / "file"))
    with pytest.raises(ValueError, match="frames_per_file"):
        RecordConfig(out_dir=tmp_path, frames_per_file=0)


def test_a_recorded_ramp_averages_per_focus_step(tmp_path: Path) -> None:
    """sim-bench replay -> focusloop record -> evaluate --ramp: 100-frame cubes cut steps."""
    from model_export.data import load_dataset
    from service.window import master_background, preprocess

    rng = np.random.default_rng(4)
    yy, xx = np.mgrid[:36, :36]
    star = 3000.0 * np.exp(-((yy - 18) ** 2 + (xx - 18) ** 2) / 5.0)
    rec = Recorder(RecordConfig(out_dir=tmp_path, frames_per_file=100, prefix="ramp"))
    steps = [-200.0, -100.0, 0.0, 100.0, 200.0]
    shape = {"shape": (36, 36), "band": "H"}
    seq = 0
    backgrounds = []
    for _ in range(10):
        bg = rng.poisson(100.0, (36, 36)).astype("<u2")
        backgrounds.append(bg)
        rec.add(_header(seq, FrameKind.BACKGROUND, None, **shape), bg)
        seq += 1
    shots: list[list[np.ndarray]] = []
    for focus in steps:
        shots.append([])
        for _ in range(30):
            img = (100.0 + star * (1.0 + focus / 1000.0) + rng.normal(0, 3, (36, 36))).astype("<u2")
            shots[-1].append(img)
            rec.add(_header(seq, FrameKind.OBJECT, focus, **shape), img)
            seq += 1
    rec.flush()
    _, objs = split_directory(tmp_path)
    assert [f.n_frames for f in objs] == [100, 50]  # the 0 nm step spans both files
    ds = load_dataset(tmp_path, window_px=32, average_cubes=True)
    np.testing.assert_array_equal(ds.focus_nm, steps)
    master = master_background(np.stack(backgrounds))
    for k, frames in enumerate(shots):
        mean = np.stack(frames).astype(np.float32).mean(axis=0)
        want = preprocess(mean, window_px=32, background=master)
        np.testing.assert_allclose(ds.windows[k, 0], want, rtol=1e-6, atol=1e-3)
