"""Writing simulated data sets to disk, resumably and in parallel.

A *data set* is a directory in the layout of ``fits-frames.md``: one OBJECT
cube per simulation batch (``batch_00000.fits``, ...), with the per-frame
truth (``FOCUSNM``, ``ASTIGNM``, ``SODIUMKM``, ``BATCH``, ``SEED``, ``STEP``,
``TIME``) in its ``FRAMES`` table, one ``background.fits`` (the backgrounds of batch 0;
the camera background is the same for every batch), and a ``dataset.json``
manifest.

The pieces live next door: seeds and batch sizes in :mod:`sim_bench.planning`,
the output directory (manifest, resume, refusal, ``--overwrite``, stray
``.tmp`` files) in :mod:`sim_bench.outdir`, where batches run in
:mod:`sim_bench.execution`, command-line overrides in
:mod:`sim_bench.arguments`, and ramps in :mod:`sim_bench.ramp_writer`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Generic, Protocol, TypeVar

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from service.fitsfiles import FileHeader
from service.fitswrite import write_frame_file
from service.manifests import DATASET_KIND, DATASET_MANIFEST, MANIFEST_FORMAT
from sim_bench.execution import ExecutionConfig, Executor, progress_bar
from sim_bench.outdir import (
    FileContent,
    is_complete,
    mark_complete,
    prepare_output_dir,
    software_version,
    source_digest,
    warn_on_stderr,
)
from sim_bench.planning import DatasetError, batch_sizes, derive_seed

if TYPE_CHECKING:
    from sim_bench.scenarios import ScenarioConfig

DATASET_BACKGROUND: Final = "background.fits"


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


BatchFunction = Callable[..., BatchLike]
"""``simulate_batch(config, *, batch_index, seed)``; injectable for tests."""


def batch_file_name(index: int) -> str:
    """``batch_00042.fits``: zero-padded so that sorted name order is batch order."""
    return f"batch_{index:05d}.fits"


def _owned_by_dataset(name: str) -> bool:
    return name == DATASET_BACKGROUND or (
        name.startswith("batch_") and name.endswith(".fits") and name[6:-5].isdigit()
    )


# The plan's configuration: ScenarioConfig, or a test's stand-in (the writer only
# dumps it and forwards it to the batch function).
ScenarioT = TypeVar("ScenarioT", bound=BaseModel)


class DatasetPlan(BaseModel, Generic[ScenarioT]):
    """What a data set holds; it determines every pixel of the output.

    Generic in its configuration: :func:`dataset_plan` gives a
    ``DatasetPlan[ScenarioConfig]``.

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

    model_config = ConfigDict(
        frozen=True, extra="forbid", arbitrary_types_allowed=True, allow_inf_nan=False
    )

    scenario: ScenarioT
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

    def batch_config(self, n: int) -> ScenarioT:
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
            "kind": DATASET_KIND,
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
    warn: Callable[[str], object] = warn_on_stderr,
) -> Path:
    """Simulate and write the data set ``plan`` into ``out_dir``; resumes a killed run.

    Returns the manifest's path. Raises :class:`DatasetError` for an unusable
    directory or a directory holding a different data set. ``warn``: see
    :func:`~sim_bench.outdir.prepare_output_dir`.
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
            warn=warn,
        )

        def done(i: int) -> bool:
            ok = is_complete(out_dir / batch_file_name(i), sizes[i], with_table=True)
            return ok and (i != 0 or is_complete(out_dir / DATASET_BACKGROUND))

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
                        out_dir / DATASET_BACKGROUND,
                        bg.data,
                        bg.header,
                        overwrite=True,
                        durable=True,
                    )
                write_frame_file(
                    out_dir / batch_file_name(i),
                    obj.data,
                    obj.header,
                    obj.table,
                    overwrite=True,
                    durable=True,
                )
                bar.update(1)
    mark_complete(out_dir, DATASET_MANIFEST, manifest)
    return out_dir / DATASET_MANIFEST


def dataset_plan(
    config: ScenarioConfig, *, n_exposures: int | None, seed: int
) -> DatasetPlan[ScenarioConfig]:
    """The plan of a data set of ``n_exposures`` (default: the scenario's) exposures."""
    n = config.n_exposures if n_exposures is None else n_exposures
    if n < 1:
        raise DatasetError(f"--exposures must be >= 1, got {n}")
    if seed < 0:
        raise DatasetError(f"--seed must be >= 0, got {seed}")
    return DatasetPlan(
        scenario=config, seed=seed, n_exposures=n, exposures_per_batch=config.exposures_per_batch
    )
