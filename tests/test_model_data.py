"""Loading a FITS data set and splitting it by simulation batch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model_export.data import DataError, SplitConfig, in_batches, load_dataset, split_batches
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


def test_average_cubes_gives_one_window_per_file(tiny_dir: Path) -> None:
    from service.fitsfiles import split_directory
    from service.window import master_background, preprocess

    ds = load_dataset(tiny_dir, window_px=32, average_cubes=True)
    assert ds.windows.shape == (5, 1, 32, 32)
    # each file's window is the background-removed mean of its frames, its label the
    # mean of theirs (the paper's on-bench ramp scoring)
    bgs, objs = split_directory(tiny_dir)
    bg = master_background(np.concatenate([b.data for b in bgs]))
    for k, f in enumerate(objs):
        mean = f.data.astype(np.float32).mean(axis=0)
        np.testing.assert_allclose(ds.windows[k, 0], preprocess(mean, window_px=32, background=bg))
        assert ds.focus_nm[k] == pytest.approx(float(np.mean(f.table["FOCUSNM"])))
        assert ds.batch[k] == int(f.table["BATCH"][0])


@pytest.mark.parametrize("manifest", ["dataset.json", "ramp.json"])
def test_an_interrupted_run_is_not_scored(tiny_dir: Path, tmp_path: Path, manifest: str) -> None:
    # every file of an interrupted run is whole, so only the manifest can tell
    import json
    import shutil

    d = tmp_path / "partial"
    shutil.copytree(tiny_dir, d)
    (d / manifest).write_text(json.dumps({"seed": 3, "complete": False}))
    with pytest.raises(DataError, match=f"{manifest} says the run .* was interrupted"):
        load_dataset(d, window_px=32)
    (d / manifest).write_text(json.dumps({"seed": 3, "complete": True}))
    assert len(load_dataset(d, window_px=32)) == 20


def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    with pytest.raises(DataError, match="no OBJECT"):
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
