"""Writing an on-bench focus ramp to disk, resumably and in parallel.

A *ramp* is a directory of ``00_background.fits`` then one OBJECT cube per
focus step (``step_000_m300nm.fits``, ...), and a ``ramp.json`` manifest.
The directory is handled as :mod:`sim_bench.outdir` describes (atomic files,
resume, refusal of a different ramp); step ``i`` is seeded from
``(seed, 1, i)`` alone, so the files do not depend on the workers.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Generic, TypeVar

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from service.fitsfiles import FileHeader
from service.fitswrite import write_frame_file
from service.manifests import MANIFEST_FORMAT, RAMP_KIND, RAMP_MANIFEST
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
from sim_bench.planning import DatasetError, derive_seed

if TYPE_CHECKING:
    from sim_bench.ramp import RampConfig, RampStep

RAMP_BACKGROUND: Final = "00_background.fits"


RampStepFunction = Callable[..., "tuple[npt.NDArray[Any], float] | RampStep"]
"""``ramp_step(config, *, step_index, seed) -> RampStep``, or a ``(shots, focus_nm)`` pair.

A :class:`~sim_bench.ramp.RampStep` with a ``diversity_nm`` gets the step's
``DIVERSNM`` column from it; a plain pair, none.
"""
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


# The plan's configuration: RampConfig, or a test's stand-in (the writer only dumps
# it and forwards it to the step and background functions).
RampT = TypeVar("RampT", bound=BaseModel)


class RampPlan(BaseModel, Generic[RampT]):
    """What a ramp holds (:func:`ramp_plan` gives a ``RampPlan[RampConfig]``).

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

    model_config = ConfigDict(
        frozen=True, extra="forbid", arbitrary_types_allowed=True, allow_inf_nan=False
    )

    ramp: RampT
    seed: int = Field(ge=0)
    focus_nm: tuple[float, ...] = Field(min_length=1)
    shots_per_step: int = Field(ge=1)
    header: FileHeader

    def file_name(self, index: int) -> str:
        """The file of step ``index`` (:func:`step_file_name`)."""
        return step_file_name(index, self.focus_nm[index], len(self.focus_nm))

    def step_seed(self, index: int) -> int:
        """The seed of step ``index``: ``derive_seed(seed, 1, index)``."""
        return derive_seed(self.seed, 1, index)

    @property
    def background_seed(self) -> int:
        """The seed of the ramp's background: ``derive_seed(seed, 0)``."""
        return derive_seed(self.seed, 0)

    def manifest(self) -> dict[str, Any]:
        """The ``ramp.json`` content (also what a restart is compared with)."""
        ramp = self.ramp.model_dump(mode="json")
        if "diversity_range_nm" in ramp and ramp["diversity_range_nm"] is None:
            # the camera's own diversity: recorded as before the field existed, so
            # that a ramp written then still resumes (and reruns as complete)
            del ramp["diversity_range_nm"]
        return {
            "format": MANIFEST_FORMAT,
            "kind": RAMP_KIND,
            "software_version": software_version(),
            "source_sha256": source_digest(),
            "ramp": ramp,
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
    """Simulate the shots of one ramp step as an OBJECT cube (runs in a worker).

    A ramp whose steps draw their diversity (``RampConfig.diversity_range_nm``)
    records the step's draw in the ``DIVERSNM`` column, nm RMS: the value
    ``step_fn`` reports it rendered with (:class:`~sim_bench.ramp.RampStep`).
    A step function that returns a plain (shots, focus) pair, such as
    :func:`~sim_bench.ramp.simulate_ramp_step`, gets the draw of a
    :class:`~sim_bench.ramp.RampConfig` (:func:`~sim_bench.ramp.ramp_step_diversity_nm`).
    """
    from sim_bench.ramp import RampConfig, RampStep, ramp_step_diversity_nm

    result = step_fn(config, step_index=step_index, seed=seed)
    diversity_nm: float | None = None
    if isinstance(result, RampStep):
        diversity_nm = result.diversity_nm
    elif isinstance(config, RampConfig) and config.diversity_range_nm is not None:
        diversity_nm = ramp_step_diversity_nm(config, step_index=step_index, seed=seed)
    shots, focus_nm = result[0], result[1]
    cube = np.asarray(shots)
    if cube.ndim == 2:
        cube = cube[np.newaxis]
    n = cube.shape[0]
    table = {
        "FOCUSNM": np.full(n, float(focus_nm)),
        "STEP": np.full(n, step_index),
        "SHOT": np.arange(n),
    }
    if diversity_nm is not None:
        table["DIVERSNM"] = np.full(n, diversity_nm)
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
    from sim_bench.ramp import ramp_step, simulate_ramp_background

    return ramp_step, simulate_ramp_background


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
    warn: Callable[[str], object] = warn_on_stderr,
) -> Path:
    """Simulate and write the ramp ``plan`` into ``out_dir``; resumes a killed run.

    Returns the manifest's path. Raises :class:`DatasetError` for an unusable
    directory or a directory holding a different ramp. ``warn``: see
    :func:`~sim_bench.outdir.prepare_output_dir`.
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
            warn=warn,
        )
        tasks: list[tuple[int, Callable[[], FileContent]]] = []
        if not is_complete(out_dir / RAMP_BACKGROUND):
            bg_task = functools.partial(
                simulate_background_file,
                background_fn,
                plan.ramp,
                plan.background_seed,
                plan.header,
            )
            tasks.append((_BACKGROUND_KEY, bg_task))
        for i in range(n_steps):
            if not is_complete(out_dir / plan.file_name(i), plan.shots_per_step, with_table=True):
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
                    out_dir / fname,
                    content.data,
                    content.header,
                    content.table,
                    overwrite=True,
                    durable=True,
                )
                bar.update(1)
    mark_complete(out_dir, RAMP_MANIFEST, manifest)
    return out_dir / RAMP_MANIFEST


def ramp_plan(config: RampConfig, *, seed: int) -> RampPlan[RampConfig]:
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
