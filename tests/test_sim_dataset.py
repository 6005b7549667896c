"""Data-set writing: layout, determinism across workers, resume after a kill, refusal."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from pydantic import BaseModel, ConfigDict

from service.fitsfiles import FileHeader
from service.fitsread import list_frame_files, read_frame_file, split_directory
from sim_bench.dataset import DATASET_MANIFEST, DatasetPlan, generate_dataset
from sim_bench.execution import ExecutionConfig, Executor
from sim_bench.planning import DatasetError, batch_sizes, derive_seed
from sim_bench.ramp_writer import (
    RAMP_BACKGROUND,
    RAMP_MANIFEST,
    RampPlan,
    generate_ramp,
    step_file_name,
)

TESTS_DIR = Path(__file__).resolve().parent
IN_PROCESS = ExecutionConfig(workers=1, in_process=True)


class FakeScenario(BaseModel):
    """Stands in for ScenarioConfig: the machinery only dumps and forwards it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = "FAKE"
    frame_px: int = 8
    exposures_per_batch: int = 4
    sleep_s: float = 0.0


@dataclasses.dataclass(frozen=True)
class FakeBatch:
    frames: npt.NDArray[Any]
    backgrounds: npt.NDArray[Any]
    table: Mapping[str, npt.NDArray[Any]]
    header: FileHeader


def fake_batch(config: FakeScenario, *, batch_index: int, seed: int) -> FakeBatch:
    """A deterministic function of (config, seed), like simulate_batch."""
    time.sleep(config.sleep_s)
    rng = np.random.default_rng(seed)
    n, px = config.exposures_per_batch, config.frame_px
    frames = rng.poisson(100.0, size=(n, px, px)).astype(np.uint16)
    backgrounds = rng.poisson(5.0, size=(3, px, px)).astype(np.uint16)
    table = {
        "FOCUSNM": rng.uniform(-1000, 1000, n),
        "ASTIGNM": np.full(n, 200.0),
        "SODIUMKM": rng.uniform(88, 92, n),
        "BATCH": np.full(n, batch_index),
        "SEED": np.full(n, seed),
        "TIME": np.arange(n) * 0.01,
    }
    header = FileHeader(imagetyp="OBJECT", exptime_s=0.01, band="H", pixscale_arcsec=0.05)
    return FakeBatch(frames, backgrounds, table, header)


def blas_threads_env() -> str | None:
    return os.environ.get("OPENBLAS_NUM_THREADS")


def plan(n_exposures: int = 10, seed: int = 7, **kw: Any) -> DatasetPlan:
    return DatasetPlan(
        scenario=FakeScenario(**kw), seed=seed, n_exposures=n_exposures, exposures_per_batch=4
    )


def contents(directory: Path) -> dict[str, tuple[bytes, dict[str, bytes]]]:
    """Pixels and table columns of every FITS file, as raw bytes (bit-identity)."""
    out = {}
    for p in list_frame_files(directory):
        f = read_frame_file(p)
        out[p.name] = (f.data.tobytes(), {k: v.tobytes() for k, v in f.table.items()})
    return out


def test_seeds_depend_only_on_seed_and_index() -> None:
    # Pinned values (derive_seed as of the first data sets; NumPy keeps SeedSequence
    # stable): every batch's pixels follow from them, so a change here would silently
    # change what the same --seed generates, on any machine or worker count.
    assert derive_seed(7, 3) == 3842200183
    assert derive_seed(0, 0) == 3757552657
    seeds = {derive_seed(7, i) for i in range(100)} | {derive_seed(8, i) for i in range(100)}
    assert len(seeds) == 200
    with pytest.raises(DatasetError):
        derive_seed(-1, 0)


def test_batch_sizes_cover_the_request() -> None:
    assert batch_sizes(10, 4) == [4, 4, 2]
    assert batch_sizes(8, 4) == [4, 4]
    with pytest.raises(DatasetError, match="--exposures"):
        batch_sizes(0, 4)


def test_layout_manifest_and_truth(tmp_path: Path) -> None:
    generate_dataset(plan(10), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch)
    names = sorted(p.name for p in tmp_path.iterdir())
    batches = ["batch_00000.fits", "batch_00001.fits", "batch_00002.fits"]
    assert names == ["background.fits", *batches, "dataset.json"]
    bgs, objs = split_directory(tmp_path)
    assert len(bgs) == 1 and bgs[0].header.imagetyp == "BACKGROUND"
    assert [o.n_frames for o in objs] == [4, 4, 2]
    for i, o in enumerate(objs):
        assert set(o.table) >= {"FOCUSNM", "ASTIGNM", "SODIUMKM", "BATCH", "SEED", "TIME"}
        assert (o.table["BATCH"] == i).all()
        assert (o.table["SEED"] == derive_seed(7, i)).all()
    # The short last batch is the start of the full batch it was cut from.
    full = fake_batch(FakeScenario(), batch_index=2, seed=derive_seed(7, 2))
    np.testing.assert_array_equal(objs[2].data, full.frames[:2])
    np.testing.assert_array_equal(objs[2].table["FOCUSNM"], full.table["FOCUSNM"][:2])
    man = json.loads((tmp_path / DATASET_MANIFEST).read_text())
    assert man["complete"] is True and man["seed"] == 7 and man["n_exposures"] == 10
    assert [b["n"] for b in man["batches"]] == [4, 4, 2]
    assert man["scenario"]["name"] == "FAKE"


def test_process_pool_output_equals_in_process(tmp_path: Path) -> None:
    a, b = tmp_path / "serial", tmp_path / "pool"
    generate_dataset(plan(10), a, execution=IN_PROCESS, batch_fn=fake_batch)
    pool = ExecutionConfig(workers=2)
    generate_dataset(plan(10), b, execution=pool, batch_fn=fake_batch, progress=False)
    assert contents(a) == contents(b)
    with Executor(pool) as ex:
        envs = dict(ex.run([(i, blas_threads_env) for i in range(2)]))
    assert envs == {0: "1", 1: "1"}


def test_same_seed_gives_byte_identical_files(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    generate_dataset(plan(10), a, execution=IN_PROCESS, batch_fn=fake_batch)
    time.sleep(1.1)  # anything stamped with the write time would now differ
    generate_dataset(plan(10), b, execution=IN_PROCESS, batch_fn=fake_batch)
    files = list_frame_files(a)
    assert [p.name for p in files] == [p.name for p in list_frame_files(b)]
    for p in files:
        assert p.read_bytes() == (b / p.name).read_bytes(), p.name


def test_dask_local_cluster_equals_in_process(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    a, b = tmp_path / "serial", tmp_path / "dask"
    generate_dataset(plan(6), a, execution=IN_PROCESS, batch_fn=fake_batch)
    with distributed.LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=False,
        dashboard_address=None,
        protocol="tcp://",
        host="127.0.0.1",
        scheduler_port=0,
    ) as cluster:
        execution = ExecutionConfig(scheduler=cluster.scheduler_address)
        generate_dataset(plan(6), b, execution=execution, batch_fn=fake_batch, progress=False)
    assert contents(a) == contents(b)


def test_unreachable_scheduler_writes_nothing(tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    out = tmp_path / "never"
    execution = ExecutionConfig(scheduler="tcp://127.0.0.1:1", connect_timeout_s=1.0)
    with pytest.raises(DatasetError, match="--scheduler"):
        generate_dataset(plan(4), out, execution=execution, batch_fn=fake_batch)
    assert not out.exists()


_KILLED_RUN = """
import sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from test_sim_dataset import IN_PROCESS, fake_batch, plan
from sim_bench.dataset import generate_dataset
generate_dataset(plan(20, sleep_s=0.4), Path({out!r}), execution=IN_PROCESS, batch_fn=fake_batch)
"""


def test_resume_after_sigkill_is_bit_identical(tmp_path: Path) -> None:
    ref, out = tmp_path / "ref", tmp_path / "killed"
    generate_dataset(plan(20), ref, execution=IN_PROCESS, batch_fn=fake_batch)
    code = _KILLED_RUN.format(tests=str(TESTS_DIR), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not (out / "batch_00001.fits").exists():
            assert proc.poll() is None, "generation ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    partial = sorted(p.name for p in out.glob("batch_*.fits"))
    assert 2 <= len(partial) < 5
    assert json.loads((out / DATASET_MANIFEST).read_text())["complete"] is False
    (out / ".batch_00004.fits.abc.tmp").write_bytes(b"half a file")  # as a kill mid-write leaves
    generate_dataset(plan(20, sleep_s=0.4), out, execution=IN_PROCESS, batch_fn=fake_batch)
    assert not list(out.glob(".*.tmp"))
    assert contents(out) == contents(ref)


def test_different_arguments_are_refused_unless_overwrite(tmp_path: Path) -> None:
    generate_dataset(plan(8, seed=1), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch)
    before = contents(tmp_path)
    with pytest.raises(DatasetError, match=r"seed differs.*--overwrite"):
        generate_dataset(plan(8, seed=2), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch)
    with pytest.raises(DatasetError, match="n_exposures differs"):
        generate_dataset(plan(9, seed=1), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch)
    assert contents(tmp_path) == before
    generate_dataset(
        plan(4, seed=2), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch, overwrite=True
    )
    assert [f.n_frames for f in split_directory(tmp_path)[1]] == [4]
    assert json.loads((tmp_path / DATASET_MANIFEST).read_text())["seed"] == 2


def test_unusable_directories_are_refused(tmp_path: Path) -> None:
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for bad in (a_file, a_file / "sub"):
        with pytest.raises(DatasetError, match="not a directory"):
            generate_dataset(plan(4), bad, execution=IN_PROCESS, batch_fn=fake_batch)
    with pytest.raises(DatasetError, match="--out"):
        generate_dataset(
            plan(4), Path("/proc/focusloop-test"), execution=IN_PROCESS, batch_fn=fake_batch
        )
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "night1.fits").write_bytes(b"")
    with pytest.raises(DatasetError, match="other FITS files"):
        generate_dataset(plan(4), foreign, execution=IN_PROCESS, batch_fn=fake_batch)
    assert sorted(p.name for p in foreign.iterdir()) == ["night1.fits"]


def test_resume_skips_complete_batches(tmp_path: Path) -> None:
    generate_dataset(plan(8), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch)
    mtimes = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.fits")}
    (tmp_path / "batch_00001.fits").unlink()
    calls: list[int] = []

    def counting(config: FakeScenario, *, batch_index: int, seed: int) -> FakeBatch:
        calls.append(batch_index)
        return fake_batch(config, batch_index=batch_index, seed=seed)

    generate_dataset(plan(8), tmp_path, execution=IN_PROCESS, batch_fn=counting)
    assert calls == [1]
    assert (tmp_path / "batch_00000.fits").stat().st_mtime_ns == mtimes["batch_00000.fits"]


class FakeRamp(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = "FAKE-RAMP"
    shots: int = 3


def fake_step(config: FakeRamp, *, step_index: int, seed: int) -> tuple[npt.NDArray[Any], float]:
    rng = np.random.default_rng(seed)
    return rng.poisson(50.0, size=(config.shots, 6, 6)).astype(np.uint16), -20.0 + 10.0 * step_index


def fake_background(config: FakeRamp, *, seed: int) -> npt.NDArray[Any]:
    return np.random.default_rng(seed).poisson(5.0, size=(4, 6, 6)).astype(np.uint16)


def ramp_plan(seed: int = 3) -> RampPlan:
    header = FileHeader(imagetyp="OBJECT", exptime_s=0.01, band="K", pixscale_arcsec=0.05)
    focus = tuple(-20.0 + 10.0 * i for i in range(5))
    return RampPlan(ramp=FakeRamp(), seed=seed, focus_nm=focus, shots_per_step=3, header=header)


def write_ramp(out: Path, plan: RampPlan, **kw: Any) -> None:
    generate_ramp(
        plan, out, execution=IN_PROCESS, step_fn=fake_step, background_fn=fake_background, **kw
    )


def test_step_names_sort_in_ramp_order() -> None:
    focus = np.arange(-300.0, 301.0, 10.0)
    names = [step_file_name(i, f, len(focus)) for i, f in enumerate(focus)]
    assert names[0] == "step_000_m300nm.fits" and names[30] == "step_030_p0nm.fits"
    assert sorted(names) == names and len(set(names)) == len(names)
    assert sorted([*names, RAMP_BACKGROUND])[0] == RAMP_BACKGROUND
    assert step_file_name(3, 2.5, 10) == "step_003_p2d5nm.fits"


def test_ramp_layout_resume_and_refusal(tmp_path: Path) -> None:
    write_ramp(tmp_path, ramp_plan())
    bgs, objs = split_directory(tmp_path)
    assert [b.path.name for b in bgs] == [RAMP_BACKGROUND]
    assert [o.header.focus_nm for o in objs] == list(ramp_plan().focus_nm)
    for i, o in enumerate(objs):
        assert o.n_frames == 3
        assert (o.table["STEP"] == i).all()
        assert (o.table["FOCUSNM"] == o.header.focus_nm).all()
    man = json.loads((tmp_path / RAMP_MANIFEST).read_text())
    assert man["complete"] is True
    assert [s["focus_nm"] for s in man["steps"]] == list(ramp_plan().focus_nm)
    before = contents(tmp_path)
    (tmp_path / objs[2].path.name).unlink()
    (tmp_path / RAMP_BACKGROUND).unlink()
    write_ramp(tmp_path, ramp_plan())
    assert contents(tmp_path) == before
    with pytest.raises(DatasetError, match="seed differs"):
        write_ramp(tmp_path, ramp_plan(seed=4))
    write_ramp(tmp_path, ramp_plan(seed=4), overwrite=True)
    assert contents(tmp_path) != before


def test_resume_after_a_source_edit_warns(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    generate_dataset(plan(4), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch, progress=False)
    path = tmp_path / DATASET_MANIFEST
    man = json.loads(path.read_text())
    path.write_text(json.dumps({**man, "source_sha256": "0" * 64}))
    capsys.readouterr()
    generate_dataset(plan(4), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch, progress=False)
    assert "source changed" in capsys.readouterr().err
    generate_dataset(plan(4), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch, progress=False)
    assert "source changed" not in capsys.readouterr().err


def test_a_truncated_file_is_not_complete_and_is_written_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A crash of the machine can leave a renamed file short: resume must redo it."""
    import service.atomic
    from sim_bench.outdir import is_complete

    synced: list[int] = []
    real_fsync = os.fsync

    def counting_fsync(fd: int) -> None:
        synced.append(fd)
        real_fsync(fd)

    monkeypatch.setattr(service.atomic.os, "fsync", counting_fsync)
    generate_dataset(plan(8), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch, progress=False)
    # durable writes: each of the 3 files (and the directory) fsynced, and the manifests
    assert len(synced) >= 2 * 3
    monkeypatch.undo()
    before = contents(tmp_path)
    batch = tmp_path / "batch_00001.fits"
    assert is_complete(batch, 4) and not is_complete(batch, 5)
    whole = batch.read_bytes()
    batch.write_bytes(whole[: len(whole) - 3000])  # a complete header, a short file
    assert not is_complete(batch, 4)
    batch.write_bytes(whole + b"\0" * 2880)  # longer than its headers say: not ours either
    assert not is_complete(batch, 4)
    from astropy.io import fits

    with fits.open(io.BytesIO(whole)) as hdul:  # cut exactly after the pixels: no FRAMES
        info = hdul[0].fileinfo()
    assert info is not None
    batch.write_bytes(whole[: int(info["datLoc"]) + int(info["datSpan"])])
    assert is_complete(batch, 4) and not is_complete(batch, 4, with_table=True)
    background = tmp_path / "background.fits"
    background.write_bytes(background.read_bytes()[:2880])
    assert not is_complete(background)
    generate_dataset(plan(8), tmp_path, execution=IN_PROCESS, batch_fn=fake_batch, progress=False)
    assert contents(tmp_path) == before
    assert is_complete(batch, 4) and is_complete(background)
