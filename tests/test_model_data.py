"""Loading a FITS data set and splitting it by simulation batch."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from model_export.data import (
    DataError,
    Split,
    SplitConfig,
    in_batches,
    load_dataset,
    split_batches,
)
from model_export.data_manifest import manifest_bench, manifest_diversity_mode, manifest_seed
from model_export.synthetic import SyntheticConfig, write_dataset


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tiny")
    cfg = SyntheticConfig(frame_px=36, photons=2e4, read_noise_e=5.0)
    return write_dataset(out, cfg, n_batches=5, per_batch=4, seed=3)


def test_split_is_by_batch_disjoint_and_deterministic() -> None:
    ids = np.repeat(np.arange(50), 7)
    cfg = SplitConfig(seed=11)
    a, b = split_batches(ids, cfg), split_batches(ids, cfg)
    assert a == b
    sets = [set(a.train), set(a.val), set(a.test)]
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
    assert set.union(*sets) == set(range(50))
    assert len(a.test) == 10  # 20 % of the batches
    assert len(a.val) == 4  # 10 % of the remaining 40
    assert split_batches(ids, SplitConfig(seed=12)) != a


def test_split_needs_three_batches() -> None:
    with pytest.raises(DataError, match="at least 3"):
        split_batches([0, 0, 1], SplitConfig())


def test_load_dataset_windows_and_truth(tiny_dir: Path) -> None:
    ds = load_dataset(tiny_dir, window_px=32)
    assert ds.windows.shape == (20, 1, 32, 32)
    assert ds.windows.dtype == np.float32
    assert set(np.unique(ds.batch)) == set(range(5))
    assert np.all(np.abs(ds.focus_nm) <= 1100)
    assert ds.read_noise_adu == pytest.approx(5.0)
    # the master background removed the 10 ADU sky: the border is ~0 on average
    border = np.concatenate([ds.windows[:, 0, 0], ds.windows[:, 0, -1]])
    assert abs(float(border.mean())) < 1.5
    # the star is centred: the brightest pixel is near the window centre
    peak = np.unravel_index(np.argmax(ds.windows[0, 0]), (32, 32))
    assert abs(peak[0] - 16) <= 3 and abs(peak[1] - 16) <= 3
    sub = ds.subset(in_batches(ds, (1, 3)))
    assert len(sub) == 8 and set(np.unique(sub.batch)) == {1, 3}


def test_a_subset_keeps_every_field_of_the_set(tiny_dir: Path) -> None:
    """The style audit found subset dropping background_mismatch: evaluate lost its warning."""
    ds = dataclasses.replace(
        load_dataset(tiny_dir, window_px=32),
        background_mismatch="FILTER Kp, objects K",
        focus_scale=1.25,
        scenario="S4",
    )
    sub = ds.subset(in_batches(ds, (2,)))
    for field in dataclasses.fields(ds):
        kept, whole = getattr(sub, field.name), getattr(ds, field.name)
        if isinstance(whole, np.ndarray):
            np.testing.assert_array_equal(kept, whole[ds.batch == 2])
        else:
            assert kept == whole, field.name


def test_average_cubes_of_a_data_set_is_per_focus_step(tiny_dir: Path) -> None:
    # every exposure of a data set has its own focus, so each is a step of its own
    ds = load_dataset(tiny_dir, window_px=32, average_cubes=True)
    plain = load_dataset(tiny_dir, window_px=32)
    assert ds.windows.shape == (20, 1, 32, 32)
    np.testing.assert_allclose(ds.windows, plain.windows)
    np.testing.assert_array_equal(ds.focus_nm, plain.focus_nm)
    np.testing.assert_array_equal(ds.batch, plain.batch)


def test_average_cubes_of_a_ramp_is_one_window_per_file(tmp_path: Path) -> None:
    from model_export.synthetic import write_ramp
    from service.fitsread import split_directory
    from service.window import master_background, preprocess

    steps = [-300.0, 0.0, 300.0]
    d = write_ramp(tmp_path / "ramp", SyntheticConfig(frame_px=36), steps_nm=steps, shots=4, seed=2)
    ds = load_dataset(d, window_px=32, average_cubes=True)
    assert ds.windows.shape == (3, 1, 32, 32)
    # each step's window is the background-removed mean of its file's frames, its
    # label the mean of theirs (the paper's on-bench ramp scoring)
    bgs, objs = split_directory(d)
    bg = master_background(np.concatenate([b.data for b in bgs]))
    for k, f in enumerate(objs):
        mean = f.data.astype(np.float32).mean(axis=0)
        np.testing.assert_array_equal(
            ds.windows[k, 0], preprocess(mean, window_px=32, background=bg)
        )
        assert ds.focus_nm[k] == float(np.mean(f.table["FOCUSNM"]))
    np.testing.assert_allclose(ds.focus_nm, steps)


def _star(n: int, shape: tuple[int, int] = (36, 36), seed: int = 0) -> np.ndarray:
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    cy, cx = shape[0] // 2, shape[1] // 2
    img = 100.0 + 2000.0 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 6.0)
    noise = np.random.default_rng(seed).normal(0.0, 5.0, (n, *shape))
    return (img + noise).astype(np.float32)


def _write(path: Path, frames: np.ndarray, kind: str = "OBJECT", /, **table: object) -> None:
    from service.fitsfiles import FileHeader
    from service.fitswrite import write_frame_file

    header = FileHeader(imagetyp=kind, exptime_s=0.01, band="H", pixscale_arcsec=0.05)
    write_frame_file(path, frames, header, {k: np.asarray(v) for k, v in table.items()} or None)


def test_average_cubes_finds_the_steps_of_one_cube(tmp_path: Path) -> None:
    """fits-frames.md: per-frame focus in FRAMES, so one cube can hold a whole ramp."""
    from service.window import master_background, preprocess

    frames = _star(12)
    _write(tmp_path / "bg.fits", np.full((5, 36, 36), 100.0, np.float32), "SKY")
    _write(tmp_path / "ramp.fits", frames, FOCUSNM=np.repeat([-100.0, 0.0, 100.0], 4))
    ds = load_dataset(tmp_path, window_px=32, average_cubes=True)
    np.testing.assert_array_equal(ds.focus_nm, [-100.0, 0.0, 100.0])
    bg = master_background(np.full((5, 36, 36), 100.0, np.float32))
    for k in range(3):
        mean = frames[4 * k : 4 * k + 4].mean(axis=0)
        np.testing.assert_array_equal(
            ds.windows[k, 0], preprocess(mean, window_px=32, background=bg)
        )
    assert len(load_dataset(tmp_path, window_px=32)) == 12


def test_average_cubes_joins_a_step_that_spans_two_files(tmp_path: Path) -> None:
    from service.window import preprocess

    a, b = _star(6, seed=1), _star(6, seed=2)
    _write(tmp_path / "a.fits", a, FOCUSNM=[-50.0] * 4 + [50.0] * 2, BATCH=[7] * 6)
    _write(tmp_path / "b.fits", b, FOCUSNM=[50.0] * 2 + [150.0] * 4, BATCH=[8] * 6)
    ds = load_dataset(tmp_path, window_px=32, average_cubes=True)
    np.testing.assert_array_equal(ds.focus_nm, [-50.0, 50.0, 150.0])
    np.testing.assert_array_equal(ds.batch, [7, 7, 8])  # the batch of each step's first frame
    both = np.concatenate([a[4:], b[:2]]).mean(axis=0)
    np.testing.assert_array_equal(ds.windows[1, 0], preprocess(both, window_px=32))


def test_backgrounds_of_two_shapes_each_serve_their_frames(tmp_path: Path) -> None:
    from service.window import master_background, preprocess

    small, big = _star(2, (36, 36)), _star(2, (40, 40), seed=3)
    bg_small, bg_big = np.full((3, 36, 36), 90.0, np.float32), np.full((3, 40, 40), 110.0)
    _write(tmp_path / "bg_a.fits", bg_small, "BACKGROUND")
    _write(tmp_path / "bg_b.fits", bg_big.astype(np.float32), "DARK")
    _write(tmp_path / "obj_a.fits", small, FOCUSNM=[10.0, 20.0])
    _write(tmp_path / "obj_b.fits", big, FOCUSNM=[30.0, 40.0])
    ds = load_dataset(tmp_path, window_px=32)
    want = preprocess(big[1], window_px=32, background=master_background(bg_big))
    np.testing.assert_array_equal(ds.windows[3, 0], want)
    want = preprocess(small[0], window_px=32, background=master_background(bg_small))
    np.testing.assert_array_equal(ds.windows[0, 0], want)
    # an object shape that no background has: one line naming the file and both shapes
    _write(tmp_path / "obj_c.fits", _star(1, (44, 44)), FOCUSNM=[50.0])
    with pytest.raises(DataError, match=r"obj_c\.fits: frames of 44 x 44 px.* 36 x 36, 40 x 40"):
        load_dataset(tmp_path, window_px=32)


def test_a_nan_label_is_refused(tmp_path: Path) -> None:
    _write(tmp_path / "a.fits", _star(3), FOCUSNM=[1.0, np.nan, 2.0])
    with pytest.raises(DataError, match=r"a\.fits: frame 1 has FOCUSNM nan"):
        load_dataset(tmp_path, window_px=32)
    (tmp_path / "a.fits").unlink()
    _write(tmp_path / "b.fits", _star(2), FOCUSNM=[1.0, 2.0], ASTIGNM=["x", "y"])
    with pytest.raises(DataError, match=r"b\.fits: FRAMES column ASTIGNM is not one number"):
        load_dataset(tmp_path, window_px=32)


def test_train_names_the_data_flag_for_backgrounds_of_another_shape(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from model_export.cli import main

    _write(tmp_path / "bg.fits", np.full((3, 40, 40), 100.0, np.float32), "BACKGROUND")
    for b in range(3):
        _write(tmp_path / f"o{b}.fits", _star(2, seed=b), FOCUSNM=[1.0, 2.0], BATCH=[b, b])
    argv = ["train", "--data", str(tmp_path), "--epochs", "1", "--out", str(tmp_path / "run")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(
        f"model-export: error: --data: {tmp_path / 'o0.fits'}: frames of"
    )


@pytest.mark.parametrize("manifest", ["dataset.json", "ramp.json"])
def test_an_interrupted_run_is_not_scored(tiny_dir: Path, tmp_path: Path, manifest: str) -> None:
    # every file of an interrupted run is whole, so only the manifest can tell
    import json
    import shutil

    d = tmp_path / "partial"
    shutil.copytree(tiny_dir, d)
    ours = {"format": 1, "kind": manifest.removesuffix(".json"), "seed": 3}
    (d / manifest).write_text(json.dumps({**ours, "complete": False}))
    with pytest.raises(DataError, match=f"{manifest} says the run .* was interrupted"):
        load_dataset(d, window_px=32)
    (d / manifest).write_text(json.dumps({**ours, "complete": True}))
    assert len(load_dataset(d, window_px=32)) == 20
    # a file of that name another tool wrote is one of the files the layout ignores
    (d / manifest).write_text(json.dumps({"tool": "other", "complete": False}))
    assert len(load_dataset(d, window_px=32)) == 20


def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    (tmp_path / "notes.txt").write_text("not FITS")
    # black-box FITS audit 2026-12-25, F7: say whether there were FITS files at all
    with pytest.raises(DataError, match=r"no OBJECT frames \(no FITS files\)$"):
        load_dataset(tmp_path)
    _write(tmp_path / "bg.fits", np.full((2, 36, 36), 100.0, np.float32), "SKY")
    with pytest.raises(DataError, match=r"no OBJECT frames \(only backgrounds\)$"):
        load_dataset(tmp_path)


def test_rebinned_nyquist_psf_is_the_third_nyquist_psf() -> None:
    """Physics of the resampling: 3 x 3 binning of a Nyquist PSF is the 1/3-Nyquist PSF."""
    from model_export.synthetic import LAMBDA_OVER_2D_ARCSEC_H, psf
    from service.sampling import rebin_windows, resampling_for

    res = resampling_for(
        model_band="H",
        model_pixscale_arcsec=3 * LAMBDA_OVER_2D_ARCSEC_H,
        frame_band="H",
        frame_pixscale_arcsec=LAMBDA_OVER_2D_ARCSEC_H,
        window_px=32,
    )
    assert res.zoom == pytest.approx(3.0) and res.source_px == 98
    for focus_nm in (-700.0, 0.0, 450.0):
        fine = psf(focus_nm, frame_px=99, bin_factor=1, extra_nm=(15.0, -10.0, 5.0))
        coarse = psf(focus_nm, frame_px=33, bin_factor=3, extra_nm=(15.0, -10.0, 5.0))
        # both centred on the optical axis: fine pixel 49, coarse pixel 16
        got = rebin_windows(fine[np.newaxis, :98, :98].astype(np.float32), res)[0]
        np.testing.assert_allclose(got, coarse[:32, :32], rtol=1e-4, atol=1e-7)


def test_load_dataset_resampled_to_a_model(tmp_path: Path) -> None:
    from model_export.synthetic import LAMBDA_OVER_2D_ARCSEC_H
    from service.model_meta import ModelMetadata

    d = write_dataset(
        tmp_path / "nyq",
        SyntheticConfig(frame_px=99, bin_factor=1),
        n_batches=2,
        per_batch=2,
        seed=1,
    )
    meta = ModelMetadata(
        name="m",
        band="H",
        pixscale_arcsec=3 * LAMBDA_OVER_2D_ARCSEC_H,
        input_shape=(32, 32),
        scenario="S4",
        valid_range_nm=(-1000.0, 1000.0),
    )
    ds = load_dataset(d, resample_to=meta)
    assert ds.windows.shape == (4, 1, 32, 32) and ds.focus_scale == 1.0
    plain = load_dataset(d, window_px=96)
    # 3 x 3 binning keeps the flux of its 96 px span (centred on the star pixel,
    # one pixel off the even 96 px window's span: the far wings differ)
    np.testing.assert_allclose(
        ds.windows.sum(axis=(1, 2, 3)), plain.windows.sum(axis=(1, 2, 3)), rtol=1e-3
    )
    far = meta.model_copy(update={"pixscale_arcsec": 0.5})
    with pytest.raises(DataError, match="zoom of"):
        load_dataset(d, resample_to=far)


def test_frames_smaller_than_the_window_are_refused(tmp_path: Path) -> None:
    # the window cut would pad them with zeros, and the daemon rejects such frames
    d = write_dataset(tmp_path / "small", SyntheticConfig(frame_px=20), n_batches=2, per_batch=2,
                      seed=1)  # fmt: skip
    with pytest.raises(DataError, match=r"20 x 20 px are smaller than the model's 24 px window"):
        load_dataset(d, window_px=24)
    assert load_dataset(d, window_px=20).windows.shape[-1] == 20


def test_split_keeps_the_batches_an_earlier_stage_split() -> None:
    ids = np.arange(20)
    cfg = SplitConfig(seed=3)
    fixed = {0: "test", 1: "test", 2: "val", 3: "train", 4: "train"}
    s = split_batches(ids, cfg, fixed)
    assert {0, 1} <= set(s.test) and 2 in s.val and {3, 4} <= set(s.train)
    # the free batches fill each split up to its fraction of all 20
    assert (len(s.test), len(s.val), len(s.train)) == (4, 2, 14)
    assert set(s.train) | set(s.val) | set(s.test) == set(range(20))
    # without fixed batches, the split of before: pinned as the code before
    # `fixed` existed (git e4d23d9) drew it; the shipped model's recipe and
    # `make model`'s bit-for-bit reproduction rest on it
    before = Split(
        train=(0, 1, 2, 4, 5, 6, 7, 9, 10, 11, 14, 15, 17, 19), val=(3, 13), test=(8, 12, 16, 18)
    )
    assert split_batches(ids, cfg) == before and split_batches(ids, cfg, {}) == before
    # an earlier stage that took every batch for training leaves no test split
    with pytest.raises(DataError, match="no simulation batch left for the test split"):
        split_batches([0, 1, 2], cfg, {0: "train", 1: "train", 2: "train"})


def test_hostile_files_are_one_line_errors_naming_the_file(tmp_path: Path) -> None:
    """Fuzz F3a, F8, F10: NaN pixels, an unusable master, an infinite focus, a NaN batch."""
    from service.fitsfiles import FitsLayoutError

    def case(name: str) -> Path:
        d = tmp_path / name
        d.mkdir()
        return d

    d = case("nan_pixel")
    frames = _star(3)
    frames[1, 0, 5] = np.nan
    _write(d / "a.fits", frames, FOCUSNM=[1.0, 2.0, 3.0])
    with pytest.raises(FitsLayoutError, match=rf"^{re.escape(str(d))}/a\.fits: frame 1 has NaN or"):
        load_dataset(d, window_px=32)
    for name, level, problem in (
        ("saturated", 70000.0, "its median 70000 ADU is at or beyond saturation (60000 ADU)"),
        ("huge", 3e38, "a pixel of 3e+38 ADU is beyond any detector's range"),
        ("beyond_range", -5e9, "a pixel of 5e+09 ADU is beyond any detector's range"),
    ):
        d = case(name)
        _write(d / "bg.fits", np.full((3, 36, 36), level, np.float32), "BACKGROUND")
        _write(d / "a.fits", _star(2), FOCUSNM=[1.0, 2.0])
        want = f"the master background of {d / 'bg.fits'} cannot be used: {problem}"
        with pytest.raises(DataError, match="^" + re.escape(want)):
            load_dataset(d, window_px=32)
    d = case("inf_focus")
    _write(d / "a.fits", _star(2), FOCUSNM=[1.0, -np.inf])
    with pytest.raises(
        FitsLayoutError, match=rf"^{re.escape(str(d))}/a\.fits: frame 1 has FOCUSNM"
    ):
        load_dataset(d, window_px=32)
    for column, bad in (("BATCH", np.nan), ("BATCH", 1.5), ("SEED", np.inf)):
        d = case(f"{column}_{bad}")
        _write(d / "a.fits", _star(2), FOCUSNM=[1.0, 2.0], **{column: [3.0, bad]})
        with pytest.raises(
            DataError, match=rf"^{re.escape(str(d))}/a\.fits: frame 1 has {column} {bad}, not an"
        ):
            load_dataset(d, window_px=32)


def test_bench_differences_name_what_shifts_a_valid_range() -> None:
    """Retraining audit 2026-12-25: a ramp of the default star measured an H = 14 model's range."""
    from model_export.data_manifest import bench_differences

    data = {"band": "H", "magnitude": 14.0, "diversity_nm": 200.0, "diversity_mode": 6}
    data_drawn = {**data, "diversity_range_nm": [150.0, 250.0]}
    assert bench_differences(data_drawn, dict(data_drawn)) == []
    assert bench_differences(data, None) == [] and bench_differences(None, data) == []
    ramp = {**data, "magnitude": 13.0, "diversity_mode": 5}
    assert bench_differences(data_drawn, ramp) == [
        "magnitude 13.0 (data: magnitude 14.0)",
        "diversity mode Z5 (data: diversity mode Z6)",
        "diversity 200..200 nm (data: 150..250 nm)",
    ]


def test_another_tools_manifest_says_nothing_of_seed_bench_or_diversity(tmp_path: Path) -> None:
    """fits-frames.md ignores other files: only our writers' manifests are read (style audit)."""
    foreign = {"tool": "other", "seed": 9, "scenario": {"camera": {"diversity_mode": 7}}}
    (tmp_path / "dataset.json").write_text(json.dumps(foreign))
    assert manifest_seed(tmp_path) is None
    assert manifest_diversity_mode(tmp_path) is None
    assert manifest_bench(tmp_path) is None
    ours = {**foreign, "format": 1, "kind": "dataset"}
    (tmp_path / "dataset.json").write_text(json.dumps(ours))
    assert manifest_seed(tmp_path) == 9 and manifest_diversity_mode(tmp_path) == 7
    assert manifest_bench(tmp_path) == {"diversity_mode": 7, "seed": 9}
