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
    ds = load_dataset(tiny_dir, window_px=32, average_cubes=True)
    assert ds.windows.shape == (5, 1, 32, 32)


def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    with pytest.raises(DataError, match="no OBJECT"):
        load_dataset(tmp_path)
