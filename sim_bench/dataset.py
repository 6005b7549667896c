"""Writing simulated data sets and focus ramps to disk, resumably and in parallel.

A *data set* is a directory in the layout of ``fits-frames.md``: one OBJECT
cube per simulation batch (``batch_00000.fits``, ...), with the per-frame
truth (``FOCUSNM``, ``ASTIGNM``, ``SODIUMKM``, ``BATCH``, ``SEED``, ``TIME``)
in its ``FRAMES`` table, one ``background.fits`` (the backgrounds of batch 0;
the camera background is the same for every batch), and a ``dataset.json``
manifest. A *ramp* is the on-bench focus ramp: ``00_background.fits`` then
one OBJECT cube per focus step (``step_000_m300nm.fits``, ...), and
``ramp.json``.

Why this shape:

- Each file is written atomically (:func:`service.fitsfiles.write_frame_file`),
  so a file that exists is complete. A killed run leaves only complete files
  and perhaps hidden ``.tmp`` files, which the next run deletes; a restart
  with the same arguments skips the files that exist.
- The manifest is written before the first batch. A restart whose manifest
  differs (other scenario, seed, size or software version) is refused unless
  ``overwrite``, so two runs never mix into one data set.
- The seed of batch ``i`` is derived from ``(seed, i)`` alone, so the output
  is bit-identical whatever the number of workers or the order they finish in.
- Batches run in spawned processes (each with one BLAS thread) or on a Dask
  cluster; results come back to this process, which alone writes files.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Protocol, TypeVar

import numpy as np
import numpy.typing as npt
from astropy.io import fits
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.fitsfiles import FileHeader, is_fits_name, write_frame_file

if TYPE_CHECKING:
    from sim_bench.ramp import RampConfig
    from sim_bench.scenarios import CameraConfig, ScenarioConfig

T = TypeVar("T")

DATASET_MANIFEST: Final = "dataset.json"
RAMP_MANIFEST: Final = "ramp.json"
DATASET_BACKGROUND: Final = "background.fits"
RAMP_BACKGROUND: Final = "00_background.fits"
MANIFEST_FORMAT: Final = 1
# Variables read by OpenBLAS, MKL and OpenMP when they load: a worker that
# starts with them set uses one thread, so N workers use N cores, not N^2.
BLAS_THREAD_VARS: Final = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)
# Keys of a manifest that are not compared at a restart: progress, and the
# source digest (an edit is warned about, not refused; see prepare_output_dir).
_VOLATILE_KEYS: Final = frozenset({"complete", "source_sha256"})


class DatasetError(ValueError):
    """Bad arguments or an unusable output directory; the message is one line."""


class BatchLike(Protocol):
    """What :func:`sim_bench.exposure.simulate_batch` returns."""

    @property
    def frames(self) -> npt.NDArray[Any]: ...
    @property
    def backgrounds(self) -> npt.NDArray[Any]: ...
    @property
    def table(self) -> Mapping[str, npt.NDArray[Any]]: ...
    @property
    def header(self) -> FileHeader: ...


@dataclasses.dataclass(frozen=True)
class FileContent:
    """One file to write: pixels, keywords and the optional ``FRAMES`` table."""

    data: npt.NDArray[Any]
    header: FileHeader
    table: Mapping[str, npt.NDArray[Any]] | None = None


# --------------------------------------------------------------------------- seeds


def derive_seed(seed: int, *path: int) -> int:
    """A 32-bit seed for the task at ``path`` of a run seeded with ``seed``.

    ``numpy.random.SeedSequence`` spawn keys give statistically independent
    streams for different paths, and the value depends on nothing else (not
    on worker count or completion order), which makes runs reproducible.
    """
    if seed < 0 or any(p < 0 for p in path):
        raise DatasetError(f"seed and task indices must be >= 0, got {seed}, {path}")
    state = np.random.SeedSequence(entropy=seed, spawn_key=tuple(path)).generate_state(1)
    return int(state[0])


def batch_sizes(n_exposures: int, exposures_per_batch: int) -> list[int]:
    """Exposures in each batch: full batches, then a shorter last one if needed."""
    if n_exposures < 1:
        raise DatasetError(f"--exposures must be >= 1, got {n_exposures}")
    if exposures_per_batch < 1:
        raise DatasetError(f"exposures per batch must be >= 1, got {exposures_per_batch}")
    full, rest = divmod(n_exposures, exposures_per_batch)
    return [exposures_per_batch] * full + ([rest] if rest else [])


# ----------------------------------------------------------------------- execution


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class ExecutionConfig(BaseModel):
    """Where tasks run.

    Attributes
    ----------
    workers
        Local worker processes (spawned, one BLAS thread each).
    scheduler
        Address of a Dask distributed scheduler (``tcp://host:port``); when
        set, tasks run on that cluster and ``workers`` is ignored.
    in_process
        Run tasks one after the other in this process (tests, debugging).
    connect_timeout_s
        How long to try to reach the scheduler, s.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    workers: int = Field(default_factory=usable_cores, ge=1)
    scheduler: str | None = None
    in_process: bool = False
    connect_timeout_s: float = Field(default=10.0, gt=0)


@contextmanager
def single_thread_blas_env() -> Iterator[None]:
    """Set the BLAS thread variables to 1 while child processes are spawned.

    Spawned children inherit the environment, and BLAS reads it when numpy
    is first imported there, before any initializer could run.
    """
    saved = {k: os.environ.get(k) for k in BLAS_THREAD_VARS}
    os.environ.update(dict.fromkeys(BLAS_THREAD_VARS, "1"))
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _call(task: Callable[[], T]) -> T:
    return task()


class Executor:
    """Runs picklable zero-argument tasks and yields ``(key, result)`` as they finish.

    Open it (``with Executor(cfg) as ex``) before touching the output
    directory: connecting to a Dask scheduler can fail, and then nothing
    should have been written.
    """

    def __init__(self, config: ExecutionConfig) -> None:
        self.config = config
        self._client: Any = None
        self._pool: Any = None

    def __enter__(self) -> Executor:
        if self.config.scheduler is not None:
            self._client = _dask_client(self.config.scheduler, self.config.connect_timeout_s)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None

    def run(self, tasks: Sequence[tuple[int, Callable[[], T]]]) -> Iterator[tuple[int, T]]:
        """Run ``tasks``; results are yielded in completion order."""
        if not tasks:
            return
        if self._client is not None:
            yield from self._run_dask(tasks)
        elif self.config.in_process:
            for key, task in tasks:
                yield key, task()
        else:
            yield from self._run_pool(tasks)

    def _run_pool(self, tasks: Sequence[tuple[int, Callable[[], T]]]) -> Iterator[tuple[int, T]]:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with single_thread_blas_env():
            if self._pool is None:
                # 'spawn': a fresh interpreter per worker, safe with threads and
                # BLAS state in this process (fork is not). The pool lives as
                # long as the Executor, so workers stay warm between runs.
                ctx = multiprocessing.get_context("spawn")
                self._pool = ProcessPoolExecutor(max_workers=self.config.workers, mp_context=ctx)
            # With 'spawn' the pool starts all its workers at the first submit.
            futures = {self._pool.submit(_call, task): key for key, task in tasks}
        try:
            for fut in as_completed(futures):
                yield futures.pop(fut), fut.result()
        finally:
            for fut in futures:
                fut.cancel()

    def _run_dask(self, tasks: Sequence[tuple[int, Callable[[], T]]]) -> Iterator[tuple[int, T]]:
        from distributed import as_completed

        futures = {self._client.submit(_call, task, pure=False): key for key, task in tasks}
        try:
            for fut in as_completed(list(futures)):
                result = fut.result()
                key = futures.pop(fut)
                fut.release()
                yield key, result
        finally:
            for fut in futures:
                fut.cancel()


def _dask_client(address: str, timeout_s: float) -> Any:
    """Connect to the Dask scheduler at ``address`` (optional extra ``cluster``)."""
    try:
        from distributed import Client
    except ImportError:
        raise DatasetError(
            "--scheduler needs Dask distributed: pip install 'focusloop[cluster]'"
        ) from None
    try:
        return Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise DatasetError(f"--scheduler {address}: cannot connect ({exc})") from None


# ------------------------------------------------------------------ output directory


def software_version() -> str:
    """The installed focusloop version (recorded in manifests)."""
    try:
        return metadata.version("focusloop")
    except metadata.PackageNotFoundError:
        return "unknown"


def source_digest() -> str:
    """SHA-256 over the simulator's Python sources (``sim_bench``, commands excluded).

    Recorded in manifests so that resuming after an edit of the physics,
    which the package version does not reveal, can be warned about.
    """
    import hashlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        rel = p.relative_to(root).as_posix()
        if not rel.startswith("commands/"):
            h.update(rel.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def write_json_atomic(path: Path, obj: Mapping[str, Any]) -> None:
    """Write ``obj`` as JSON via a temporary file and a rename (never half-written)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    try:
        # mkstemp makes the file 0600; a manifest should be as readable as any file.
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "w") as fh:
            json.dump(obj, fh, indent=2, sort_keys=True)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def check_output_dir(out_dir: Path) -> None:
    """Refuse an output path that is not a directory or cannot be written to."""
    if out_dir.exists() and not out_dir.is_dir():
        raise DatasetError(f"--out {out_dir} is not a directory")
    probe = out_dir
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise DatasetError(f"--out {out_dir}: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise DatasetError(f"--out {out_dir} is not writable")


def _first_difference(old: Mapping[str, Any], new: Mapping[str, Any]) -> str:
    # The manifest's own key order puts the arguments before what derives from them.
    for key in [*new, *(k for k in old if k not in new)]:
        if old.get(key) != new.get(key):
            return key
    return ""


def prepare_output_dir(
    out_dir: Path,
    manifest: Mapping[str, Any],
    *,
    manifest_name: str,
    owned: Callable[[str], bool],
    overwrite: bool,
) -> None:
    """Make ``out_dir`` ready for a run described by ``manifest``.

    Deletes stray temporary files of a killed run. An existing manifest must
    equal ``manifest`` (then the run resumes) unless ``overwrite``, which
    deletes the files the run owns (``owned(name)``). FITS files the run does
    not own would join the data set, so they are refused.
    """
    check_output_dir(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(f"--out {out_dir}: cannot create ({exc.strerror})") from None
    for p in out_dir.glob(".*.tmp"):
        p.unlink(missing_ok=True)
    path = out_dir / manifest_name
    if path.exists() and not overwrite:
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            raise DatasetError(f"--out {out_dir}: {manifest_name} is unreadable") from None
        ours = {k: v for k, v in manifest.items() if k not in _VOLATILE_KEYS}
        theirs = {k: v for k, v in old.items() if k not in _VOLATILE_KEYS}
        if ours != theirs:
            key = _first_difference(theirs, ours)
            raise DatasetError(
                f"--out {out_dir} holds a run made with different arguments "
                f"({key} differs from {manifest_name}); use --overwrite to replace it"
            )
        if old.get("source_sha256") != manifest.get("source_sha256"):
            print(
                f"warning: the simulator's source changed since {out_dir} was started; "
                "resumed files may differ from the existing ones (--overwrite restarts)",
                file=sys.stderr,
            )
    names = sorted(p.name for p in out_dir.iterdir() if p.is_file())
    foreign = [n for n in names if is_fits_name(Path(n)) and not owned(n)]
    if foreign:
        # They would be read as part of the data set; never delete them for the user.
        raise DatasetError(f"--out {out_dir} holds other FITS files ({foreign[0]}, ...)")
    if overwrite:
        for name in names:
            if owned(name) or name == manifest_name:
                (out_dir / name).unlink()
    elif not path.exists() and any(owned(n) for n in names):
        raise DatasetError(
            f"--out {out_dir} holds frame files but no {manifest_name}; use --overwrite"
        )
    write_json_atomic(path, {**manifest, "complete": False})


def is_complete(path: Path, n_frames: int) -> bool:
    """Whether ``path`` is a finished file of ``n_frames`` frames.

    Writes are atomic, so existence nearly suffices; the frame count also
    catches a file left by a different plan.
    """
    if not path.is_file():
        return False
    try:
        h = fits.getheader(path)
    except (OSError, ValueError):
        return False
    return int(h.get("NAXIS3", 1) if h.get("NAXIS") == 3 else 1) == n_frames


def mark_complete(out_dir: Path, manifest_name: str, manifest: Mapping[str, Any]) -> None:
    """Record in the manifest that every file of the run exists."""
    write_json_atomic(out_dir / manifest_name, {**manifest, "complete": True})


def progress_bar(total: int, initial: int, desc: str, unit: str, enabled: bool) -> Any:
    """A tqdm bar on stderr (so stdout stays clean for JSON output)."""
    from tqdm import tqdm

    return tqdm(
        total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr, disable=not enabled
    )


# ------------------------------------------------------------------------ data sets

BatchFunction = Callable[..., BatchLike]
"""``simulate_batch(config, *, batch_index, seed)``; injectable for tests."""


def batch_file_name(index: int) -> str:
    """``batch_00042.fits``: zero-padded so that sorted name order is batch order."""
    return f"batch_{index:05d}.fits"


def _owned_by_dataset(name: str) -> bool:
    return name == DATASET_BACKGROUND or (
        name.startswith("batch_") and name.endswith(".fits") and name[6:-5].isdigit()
    )


class DatasetPlan(BaseModel):
    """What a data set holds; it determines every pixel of the output.

    Attributes
    ----------
    scenario
        The scenario's configuration (``sim_bench.scenarios.ScenarioConfig``).
    seed
        Seed of the data set; batch ``i`` uses ``derive_seed(seed, i)``.
    n_exposures
        Exposures in the data set.
    exposures_per_batch
        Exposures one simulation batch yields (the last batch may be cut short).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    scenario: BaseModel
    seed: int = Field(ge=0)
    n_exposures: int = Field(ge=1)
    exposures_per_batch: int = Field(ge=1)

    @property
    def sizes(self) -> list[int]:
        """Exposures in each batch."""
        return batch_sizes(self.n_exposures, self.exposures_per_batch)

    def batch_seed(self, index: int) -> int:
        """Seed passed to the simulation of batch ``index``."""
        return derive_seed(self.seed, index)

    def batch_config(self, n: int) -> BaseModel:
        """The configuration that simulates a batch of ``n`` exposures.

        A short last batch runs only the loop steps its exposures need (a
        five-exposure data set costs 80 loop steps, not 1030); the result is
        cut to ``n`` exposures anyway, for batch functions without that field.
        """
        fields = type(self.scenario).model_fields
        if n >= self.exposures_per_batch or not {"steps_per_batch", "discard_steps"} <= set(fields):
            return self.scenario
        dump = self.scenario.model_dump()
        kept = dump["steps_per_batch"] - dump["discard_steps"]
        dump["steps_per_batch"] = dump["discard_steps"] + kept // self.exposures_per_batch * n
        return type(self.scenario).model_validate(dump)

    def manifest(self) -> dict[str, Any]:
        """The ``dataset.json`` content (also what a restart is compared with)."""
        return {
            "format": MANIFEST_FORMAT,
            "kind": "dataset",
            "software_version": software_version(),
            "source_sha256": source_digest(),
            "scenario": self.scenario.model_dump(mode="json"),
            "seed": self.seed,
            "n_exposures": self.n_exposures,
            "exposures_per_batch": self.exposures_per_batch,
            "background_file": DATASET_BACKGROUND,
            "batches": [
                {"index": i, "file": batch_file_name(i), "seed": self.batch_seed(i), "n": n}
                for i, n in enumerate(self.sizes)
            ],
        }


def simulate_batch_files(
    batch_fn: BatchFunction,
    config: BaseModel,
    batch_index: int,
    seed: int,
    n_keep: int,
    with_background: bool,
) -> tuple[FileContent, FileContent | None]:
    """Simulate one batch and shape it into its files (runs in a worker).

    The batch is cut to its first ``n_keep`` exposures, so a short last batch
    holds the same frames as the start of a full one.
    """
    result = batch_fn(config, batch_index=batch_index, seed=seed)
    frames = np.asarray(result.frames)
    if frames.ndim != 3 or frames.shape[0] < n_keep:
        raise RuntimeError(f"batch {batch_index}: got frames {frames.shape}, need {n_keep}")
    table = {k: np.asarray(v)[:n_keep] for k, v in result.table.items()}
    extra = {**result.header.extra, "BATCH": batch_index, "SEED": seed}
    obj = FileContent(frames[:n_keep], dataclasses.replace(result.header, extra=extra), table)
    bg = None
    if with_background:
        bg_header = dataclasses.replace(
            result.header, imagetyp="BACKGROUND", focus_nm=None, extra=extra
        )
        bg = FileContent(np.asarray(result.backgrounds), bg_header)
    return obj, bg


def _default_batch_fn() -> BatchFunction:
    from sim_bench.exposure import simulate_batch

    return simulate_batch


def generate_dataset(
    plan: DatasetPlan,
    out_dir: Path,
    *,
    execution: ExecutionConfig,
    overwrite: bool = False,
    batch_fn: BatchFunction | None = None,
    progress: bool = True,
) -> Path:
    """Simulate and write the data set ``plan`` into ``out_dir``; resumes a killed run.

    Returns the manifest's path. Raises :class:`DatasetError` for an unusable
    directory or a directory holding a different data set.
    """
    fn = batch_fn if batch_fn is not None else _default_batch_fn()
    manifest = plan.manifest()
    sizes = plan.sizes
    with Executor(execution) as ex:
        prepare_output_dir(
            out_dir,
            manifest,
            manifest_name=DATASET_MANIFEST,
            owned=_owned_by_dataset,
            overwrite=overwrite,
        )

        def done(i: int) -> bool:
            ok = is_complete(out_dir / batch_file_name(i), sizes[i])
            return ok and (i != 0 or (out_dir / DATASET_BACKGROUND).is_file())

        todo = [i for i in range(len(sizes)) if not done(i)]
        tasks = [
            (
                i,
                functools.partial(
                    simulate_batch_files,
                    fn,
                    plan.batch_config(sizes[i]),
                    i,
                    plan.batch_seed(i),
                    sizes[i],
                    i == 0,
                ),
            )
            for i in todo
        ]
        name = str(getattr(plan.scenario, "name", "data set"))
        with progress_bar(len(sizes), len(sizes) - len(todo), name, "batch", progress) as bar:
            for i, (obj, bg) in ex.run(tasks):
                if bg is not None:
                    # Before the batch file: a batch 0 file implies its background.
                    write_frame_file(
                        out_dir / DATASET_BACKGROUND, bg.data, bg.header, overwrite=True
                    )
                write_frame_file(
                    out_dir / batch_file_name(i), obj.data, obj.header, obj.table, overwrite=True
                )
                bar.update(1)
    mark_complete(out_dir, DATASET_MANIFEST, manifest)
    return out_dir / DATASET_MANIFEST


# ---------------------------------------------------------------------------- ramps

RampStepFunction = Callable[..., tuple[npt.NDArray[Any], float]]
"""``simulate_ramp_step(config, *, step_index, seed) -> (shots, focus_nm)``."""
RampBackgroundFunction = Callable[..., npt.NDArray[Any]]
"""``simulate_ramp_background(config, *, seed) -> frames``."""


def step_file_name(index: int, focus_nm: float, n_steps: int) -> str:
    """``step_000_m300nm.fits``: step order is sorted-name order; m/p is the focus sign."""
    width = max(3, len(str(n_steps - 1)))
    sign = "m" if focus_nm < 0 else "p"
    value = f"{abs(focus_nm):g}".replace(".", "d")
    return f"step_{index:0{width}d}_{sign}{value}nm.fits"


def _owned_by_ramp(name: str) -> bool:
    return name == RAMP_BACKGROUND or (name.startswith("step_") and name.endswith("nm.fits"))


class RampPlan(BaseModel):
    """What a ramp holds.

    Attributes
    ----------
    ramp
        The ramp's configuration (``sim_bench.ramp.RampConfig``).
    seed
        Seed of the ramp; step ``i`` uses ``derive_seed(seed, 1, i)``, the
        background ``derive_seed(seed, 0)``.
    focus_nm
        Focus of each step, nm RMS (Noll Z4), in ramp order.
    shots_per_step
        Frames of each step's cube (recognises complete files at a restart).
    header
        Keywords shared by every file (band, exposure, pixel scale, ...).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    ramp: BaseModel
    seed: int = Field(ge=0)
    focus_nm: tuple[float, ...] = Field(min_length=1)
    shots_per_step: int = Field(ge=1)
    header: FileHeader

    def file_name(self, index: int) -> str:
        return step_file_name(index, self.focus_nm[index], len(self.focus_nm))

    def step_seed(self, index: int) -> int:
        return derive_seed(self.seed, 1, index)

    @property
    def background_seed(self) -> int:
        return derive_seed(self.seed, 0)

    def manifest(self) -> dict[str, Any]:
        """The ``ramp.json`` content (also what a restart is compared with)."""
        return {
            "format": MANIFEST_FORMAT,
            "kind": "ramp",
            "software_version": software_version(),
            "source_sha256": source_digest(),
            "ramp": self.ramp.model_dump(mode="json"),
            "seed": self.seed,
            "shots_per_step": self.shots_per_step,
            "background_file": RAMP_BACKGROUND,
            "steps": [
                {"index": i, "file": self.file_name(i), "focus_nm": f, "seed": self.step_seed(i)}
                for i, f in enumerate(self.focus_nm)
            ],
        }


def simulate_step_file(
    step_fn: RampStepFunction, config: BaseModel, step_index: int, seed: int, header: FileHeader
) -> FileContent:
    """Simulate the shots of one ramp step as an OBJECT cube (runs in a worker)."""
    shots, focus_nm = step_fn(config, step_index=step_index, seed=seed)
    cube = np.asarray(shots)
    if cube.ndim == 2:
        cube = cube[np.newaxis]
    n = cube.shape[0]
    table = {
        "FOCUSNM": np.full(n, float(focus_nm)),
        "STEP": np.full(n, step_index),
        "SHOT": np.arange(n),
    }
    extra = {**header.extra, "STEP": step_index, "SEED": seed}
    h = dataclasses.replace(header, imagetyp="OBJECT", focus_nm=float(focus_nm), extra=extra)
    return FileContent(cube, h, table)


def simulate_background_file(
    bg_fn: RampBackgroundFunction, config: BaseModel, seed: int, header: FileHeader
) -> FileContent:
    """Simulate the ramp's background cube (runs in a worker)."""
    cube = np.asarray(bg_fn(config, seed=seed))
    extra = {**header.extra, "SEED": seed}
    h = dataclasses.replace(header, imagetyp="BACKGROUND", focus_nm=None, extra=extra)
    return FileContent(cube, h)


def _default_ramp_fns() -> tuple[RampStepFunction, RampBackgroundFunction]:
    from sim_bench.ramp import simulate_ramp_background, simulate_ramp_step

    return simulate_ramp_step, simulate_ramp_background


_BACKGROUND_KEY: Final = -1


def generate_ramp(
    plan: RampPlan,
    out_dir: Path,
    *,
    execution: ExecutionConfig,
    overwrite: bool = False,
    step_fn: RampStepFunction | None = None,
    background_fn: RampBackgroundFunction | None = None,
    progress: bool = True,
) -> Path:
    """Simulate and write the ramp ``plan`` into ``out_dir``; resumes a killed run.

    Returns the manifest's path. Raises :class:`DatasetError` for an unusable
    directory or a directory holding a different ramp.
    """
    if step_fn is None or background_fn is None:
        default_step, default_bg = _default_ramp_fns()
        step_fn = step_fn or default_step
        background_fn = background_fn or default_bg
    manifest = plan.manifest()
    n_steps = len(plan.focus_nm)
    with Executor(execution) as ex:
        prepare_output_dir(
            out_dir,
            manifest,
            manifest_name=RAMP_MANIFEST,
            owned=_owned_by_ramp,
            overwrite=overwrite,
        )
        tasks: list[tuple[int, Callable[[], FileContent]]] = []
        if not (out_dir / RAMP_BACKGROUND).is_file():
            bg_task = functools.partial(
                simulate_background_file,
                background_fn,
                plan.ramp,
                plan.background_seed,
                plan.header,
            )
            tasks.append((_BACKGROUND_KEY, bg_task))
        for i in range(n_steps):
            if not is_complete(out_dir / plan.file_name(i), plan.shots_per_step):
                task = functools.partial(
                    simulate_step_file, step_fn, plan.ramp, i, plan.step_seed(i), plan.header
                )
                tasks.append((i, task))
        total = n_steps + 1
        name = str(getattr(plan.ramp, "name", "ramp"))
        with progress_bar(total, total - len(tasks), name, "file", progress) as bar:
            for key, content in ex.run(tasks):
                fname = RAMP_BACKGROUND if key == _BACKGROUND_KEY else plan.file_name(key)
                write_frame_file(
                    out_dir / fname, content.data, content.header, content.table, overwrite=True
                )
                bar.update(1)
    mark_complete(out_dir, RAMP_MANIFEST, manifest)
    return out_dir / RAMP_MANIFEST


# ------------------------------------------------------------- command-line arguments

# Largest simulated window side, px: beyond it a frame no longer fits the
# Fourier grid of any pupil sampling we run (and its FFT takes minutes).
MAX_FRAME_PX: Final = 1024
# Smallest: the star's core and a ring of pixels around it for the background.
MIN_FRAME_PX: Final = 5


def _validation_message(exc: ValidationError, flags: Mapping[str, str]) -> str:
    err = exc.errors()[0]
    field = str(err["loc"][0]) if err["loc"] else ""
    flag = flags.get(field, field or "configuration")
    return f"{flag}: {err['msg']}"


def resolve_camera(
    camera: CameraConfig, *, magnitude: float | None, sampling: float | None
) -> CameraConfig:
    """``camera`` with the command line's overrides, validated (DatasetError names the flag)."""
    update: dict[str, Any] = {}
    if magnitude is not None:
        # A star brighter than 0 mag saturates TRICK in one exposure and is no
        # guide star for this loop; negative values are typing errors.
        if not (np.isfinite(magnitude) and magnitude >= 0):
            raise DatasetError(f"--magnitude must be a finite number >= 0, got {magnitude}")
        update["magnitude"] = magnitude
    if sampling is not None:
        if not (np.isfinite(sampling) and sampling > 0):
            raise DatasetError(f"--sampling must be > 0, got {sampling}")
        update.update(sampling_nyquist=sampling, pixscale_arcsec=None)
    flags = {"magnitude": "--magnitude", "sampling_nyquist": "--sampling"}
    try:
        out = type(camera).model_validate({**camera.model_dump(), **update})
    except ValidationError as exc:
        raise DatasetError(_validation_message(exc, flags)) from None
    ny, nx = out.frame_shape
    if max(ny, nx) > MAX_FRAME_PX:
        raise DatasetError(
            f"--sampling {sampling}: the 1.5 arcsec window would be {nx} px wide "
            f"(at most {MAX_FRAME_PX})"
        )
    if min(ny, nx) < MIN_FRAME_PX:
        raise DatasetError(
            f"--sampling {sampling}: {out.pixel_arcsec:.3g} arcsec pixels leave a "
            f"{nx} px window (at least {MIN_FRAME_PX})"
        )
    return out


def resolve_scenario(
    name: str, *, magnitude: float | None = None, sampling: float | None = None
) -> ScenarioConfig:
    """The scenario ``name`` with the command line's overrides (DatasetError names the flag)."""
    from sim_bench.scenarios import SCENARIOS, scenario

    if name not in SCENARIOS:
        raise DatasetError(f"--scenario {name!r} is unknown; known: {', '.join(SCENARIOS)}")
    config = scenario(name)
    camera = resolve_camera(config.camera, magnitude=magnitude, sampling=sampling)
    try:
        return type(config).model_validate({**config.model_dump(), "camera": camera.model_dump()})
    except ValidationError as exc:
        raise DatasetError(_validation_message(exc, {})) from None


def dataset_plan(config: ScenarioConfig, *, n_exposures: int | None, seed: int) -> DatasetPlan:
    """The plan of a data set of ``n_exposures`` (default: the scenario's) exposures."""
    n = config.n_exposures if n_exposures is None else n_exposures
    if n < 1:
        raise DatasetError(f"--exposures must be >= 1, got {n}")
    if seed < 0:
        raise DatasetError(f"--seed must be >= 0, got {seed}")
    return DatasetPlan(
        scenario=config, seed=seed, n_exposures=n, exposures_per_batch=config.exposures_per_batch
    )


def execution_config(*, workers: int | None, scheduler: str | None) -> ExecutionConfig:
    """Where to run, from ``--workers`` (default: all cores) and ``--scheduler``."""
    if workers is not None and workers < 1:
        raise DatasetError(f"--workers must be >= 1, got {workers}")
    if workers is None:
        return ExecutionConfig(scheduler=scheduler)
    return ExecutionConfig(workers=workers, scheduler=scheduler)


def resolve_ramp(
    name: str, *, step_nm: float | None = None, magnitude: float | None = None
) -> RampConfig:
    """The ramp preset ``name`` with the command line's overrides (DatasetError names the flag)."""
    from sim_bench.ramp import ramp_preset

    try:
        config = ramp_preset(name)
    except ValueError as exc:
        raise DatasetError(f"--preset: {exc}") from None
    camera = resolve_camera(config.camera, magnitude=magnitude, sampling=None)
    update: dict[str, Any] = {"camera": camera.model_dump()}
    if step_nm is not None:
        if not (np.isfinite(step_nm) and step_nm > 0):
            raise DatasetError(f"--step-nm must be > 0, got {step_nm}")
        update["step_nm"] = step_nm
    try:
        return type(config).model_validate({**config.model_dump(), **update})
    except ValidationError as exc:
        raise DatasetError(_validation_message(exc, {"step_nm": "--step-nm"})) from None


def ramp_plan(config: RampConfig, *, seed: int) -> RampPlan:
    """The plan of the ramp ``config``, its files sharing ``object_header``'s keywords."""
    from sim_bench.exposure import object_header
    from sim_bench.ramp import ramp_focus_values_nm

    if seed < 0:
        raise DatasetError(f"--seed must be >= 0, got {seed}")
    focus = tuple(float(f) for f in ramp_focus_values_nm(config))
    return RampPlan(
        ramp=config,
        seed=seed,
        focus_nm=focus,
        shots_per_step=config.shots_per_step,
        header=object_header(config.camera, RAMP=config.name),
    )
