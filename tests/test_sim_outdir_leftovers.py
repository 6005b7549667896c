"""Output directories holding frame files of unknown provenance (no manifest) are refused.

Tests added after the 2026-12-15 mutation audit of sim_bench (round 1; finding 9, id O5):
a directory with
``batch_*.fits`` but no ``dataset.json``, or ramp step files but no ``ramp.json``, must not be
resumed. Its files would count as complete and be mixed into the new run; only ``--overwrite``
may replace them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_sim_dataset import (
    IN_PROCESS,
    FakeRamp,
    FakeScenario,
    fake_background,
    fake_batch,
    fake_step,
)

from service.fitsfiles import FileHeader
from service.fitsread import read_frame_file
from service.fitswrite import write_frame_file
from sim_bench.dataset import DATASET_MANIFEST, DatasetPlan, generate_dataset
from sim_bench.planning import DatasetError
from sim_bench.ramp_writer import RAMP_BACKGROUND, RAMP_MANIFEST, RampPlan, generate_ramp

HEADER = FileHeader(imagetyp="OBJECT", exptime_s=0.01, band="K", pixscale_arcsec=0.05)


def dataset_plan(seed: int = 7) -> DatasetPlan:
    return DatasetPlan(scenario=FakeScenario(), seed=seed, n_exposures=8, exposures_per_batch=4)


def ramp_plan(seed: int = 3) -> RampPlan:
    focus = (-10.0, 0.0, 10.0)
    return RampPlan(ramp=FakeRamp(), seed=seed, focus_nm=focus, shots_per_step=2, header=HEADER)


def write_dataset(out: Path, plan: DatasetPlan, **kw: Any) -> None:
    generate_dataset(plan, out, execution=IN_PROCESS, batch_fn=fake_batch, progress=False, **kw)


def write_ramp(out: Path, plan: RampPlan, **kw: Any) -> None:
    generate_ramp(
        plan,
        out,
        execution=IN_PROCESS,
        step_fn=fake_step,
        background_fn=fake_background,
        progress=False,
        **kw,
    )


def snapshot(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir())}


def test_dataset_dir_with_batches_but_no_manifest_is_refused(tmp_path: Path) -> None:
    """Batch files left without dataset.json (an older run, another seed) are never resumed.

    They are complete files, so a resume would keep them and mix them into the new
    data set with labels of unknown provenance.
    """
    write_dataset(tmp_path, dataset_plan(seed=1))
    (tmp_path / DATASET_MANIFEST).unlink()
    before = snapshot(tmp_path)
    assert "batch_00000.fits" in before
    with pytest.raises(DatasetError, match=r"frame files but no dataset\.json.*--overwrite"):
        write_dataset(tmp_path, dataset_plan(seed=2))
    assert snapshot(tmp_path) == before  # nothing written, nothing deleted
    # --overwrite replaces them with the new data set
    write_dataset(tmp_path, dataset_plan(seed=2), overwrite=True)
    assert (tmp_path / DATASET_MANIFEST).is_file()
    assert snapshot(tmp_path)["batch_00000.fits"] != before["batch_00000.fits"]


def test_dataset_dir_with_one_stray_batch_file_is_refused(tmp_path: Path) -> None:
    """A single batch_00000.fits (any valid frame file) with no manifest is refused too."""
    data = np.zeros((4, 6, 6), dtype=np.uint16)
    write_frame_file(tmp_path / "batch_00000.fits", data, HEADER, {"FOCUSNM": np.zeros(4)})
    with pytest.raises(DatasetError, match=r"no dataset\.json"):
        write_dataset(tmp_path, dataset_plan())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["batch_00000.fits"]


def test_ramp_dir_with_step_files_but_no_manifest_is_refused(tmp_path: Path) -> None:
    """Ramp step files left without ramp.json are refused: they would join the new ramp."""
    write_ramp(tmp_path, ramp_plan(seed=1))
    (tmp_path / RAMP_MANIFEST).unlink()
    before = snapshot(tmp_path)
    assert "step_000_m10nm.fits" in before and RAMP_BACKGROUND in before
    with pytest.raises(DatasetError, match=r"frame files but no ramp\.json.*--overwrite"):
        write_ramp(tmp_path, ramp_plan(seed=2))
    assert snapshot(tmp_path) == before
    write_ramp(tmp_path, ramp_plan(seed=2), overwrite=True)
    assert (tmp_path / RAMP_MANIFEST).is_file()
    new = read_frame_file(tmp_path / "step_000_m10nm.fits")
    assert new.header.extra["SEED"] == ramp_plan(seed=2).step_seed(0)


def test_ramp_dir_with_one_stray_step_file_is_refused(tmp_path: Path) -> None:
    """A lone ``step_000_p0nm.fits`` with no ramp.json is refused."""
    data = np.zeros((2, 6, 6), dtype=np.uint16)
    write_frame_file(tmp_path / "step_000_p0nm.fits", data, HEADER, {"FOCUSNM": np.zeros(2)})
    with pytest.raises(DatasetError, match=r"no ramp\.json"):
        write_ramp(tmp_path, ramp_plan())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step_000_p0nm.fits"]
