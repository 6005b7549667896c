"""How fast the simulator runs: closed-loop steps and exposures per second.

Every timing runs in spawned worker processes with one BLAS thread each
(:class:`sim_bench.execution.Executor`), so "one core" means one core and "all
cores" means one batch per core, as ``sim-bench generate`` runs them.

What is timed (never file I/O):

- the cost of a loop step with PSF formation and the detector, the body of
  :func:`sim_bench.exposure.simulate_batch`'s exposure loop (residual source
  -> renderer -> detector) timed exposure by exposure after the set-up and
  the discarded steps, at each pupil sampling (80, 160, 320 px);
- exposures per second: whole :func:`simulate_batch` calls, set-up included,
  which is the rate a data set is generated at, on one core and with one
  batch per core;
- optionally the AO loop alone (:func:`sim_bench.aoloop.time_loop`).

Each figure is the median of ``repeats`` runs (a step's cost within a run is
the median over its exposures), after a warm-up run (imports and caches).
"""

from __future__ import annotations

import functools
import os
import statistics
import time
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Final

from pydantic import BaseModel, ConfigDict, Field

from sim_bench.dataset import BatchFunction
from sim_bench.execution import ExecutionConfig, Executor, usable_cores

if TYPE_CHECKING:
    from sim_bench.scenarios import CameraConfig, ScenarioConfig

# (config, n_kept_steps, pupil_px) -> the config whose batch keeps that many
# loop steps after the discarded ones, on that pupil grid.
ConfigOverride = Callable[[Any, int, int], Any]
# (config, n_exposures, seed) -> seconds per loop step of each exposure.
StepTimer = Callable[[Any, int, int], list[float]]
TimeLoop = Callable[[int, int], float]
# Kept loop steps of the warm-up batch: one exposure.
SHORT_STEPS = 10


class BenchConfig(BaseModel):
    """What ``sim-bench bench`` measures.

    Attributes
    ----------
    scenario
        Scenario whose camera and photometry are simulated.
    steps
        Kept loop steps of the timed full batch (1000: 100 exposures).
    timed_exposures
        Exposures timed one by one per run at each pupil sampling.
    repeats
        Runs per figure; the median is reported.
    samplings_px
        Pupil samplings (pixels across the pupil) for the scaling figure.
    pupil_px
        Pupil sampling of the full-batch figures (the scenario's: 160).
    workers
        Processes for the all-cores figure.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    scenario: str = "S4"
    steps: int = Field(default=1000, ge=10)
    timed_exposures: int = Field(default=10, ge=1)
    repeats: int = Field(default=3, ge=1)
    samplings_px: tuple[int, ...] = Field(default=(80, 160, 320), min_length=1)
    pupil_px: int = Field(default=160, ge=16)
    workers: int = Field(default_factory=usable_cores, ge=1)


QUICK: Final[Mapping[str, Any]] = MappingProxyType(
    {"steps": 20, "timed_exposures": 3, "repeats": 1}
)
"""Overrides for ``--quick`` (read-only): seconds, not minutes; the figures are only indicative."""


def time_batch(batch_fn: BatchFunction, config: Any, seed: int) -> float:
    """Wall time of one ``batch_fn`` call, s (runs in a worker)."""
    t0 = time.perf_counter()
    batch_fn(config, batch_index=0, seed=seed)
    return time.perf_counter() - t0


def time_exposure_steps(config: ScenarioConfig, n_exposures: int, seed: int) -> list[float]:
    """Seconds per loop step of ``n_exposures`` successive exposures (runs in a worker).

    The same calls as :func:`sim_bench.exposure.simulate_batch` makes per
    exposure: the next ``steps_per_exposure`` closed-loop residuals, the
    PSFs summed on the detector grid, the detector read-out. The set-up and
    the discarded steps are not timed.
    """
    import numpy as np

    from sim_bench.exposure import (
        ExposureRenderer,
        detector_frames,
        residual_source,
        shared_pupil,
    )

    rng = np.random.default_rng(seed)
    pupil = shared_pupil(config.pupil_px)
    renderer = ExposureRenderer(camera=config.camera, pupil=pupil)
    source = residual_source(config, pupil=pupil, rng=rng)
    source.next_steps(config.discard_steps)
    k = config.camera.steps_per_exposure
    out = []
    for _ in range(n_exposures):
        t0 = time.perf_counter()
        electrons = renderer.electrons(source.next_steps(k), 0.0)
        detector_frames(config.camera, electrons[np.newaxis], rng)
        out.append((time.perf_counter() - t0) / k)
    return out


def time_render(
    camera: CameraConfig,
    *,
    n_exposures: int = 100,
    pupil_px: int = 160,
    seed: int = 0,
    clock: Callable[[], float] = time.process_time,
) -> dict[str, float]:
    """Measured time per loop step of the optics, s (``clock``: CPU time by default).

    Returns ``psf_s`` (:meth:`MFTPropagator.psf_sum` alone) and ``render_s``
    (:meth:`ExposureRenderer.electrons`: focus substitution + PSF) over
    ``n_exposures`` exposures of random 50 nm RMS residuals, after one
    warm-up. CPU (process) time, so that other jobs on a shared machine
    inflate it less than wall time; set ``OPENBLAS_NUM_THREADS=1`` before
    Python starts to measure one core.
    """
    import numpy as np

    from sim_bench.exposure import ExposureRenderer, shared_pupil

    if n_exposures < 1:
        raise ValueError(f"n_exposures must be >= 1, got {n_exposures}")
    renderer = ExposureRenderer(camera=camera, pupil=shared_pupil(pupil_px))
    k = camera.steps_per_exposure
    res = np.random.default_rng(seed).normal(0.0, 50e-9, (k, pupil_px, pupil_px))
    res = res.astype(np.float32)
    renderer.electrons(res, 0.0)
    start = clock()
    for _ in range(n_exposures):
        renderer.propagator.psf_sum(res)
    psf_s = (clock() - start) / (n_exposures * k)
    start = clock()
    for _ in range(n_exposures):
        renderer.electrons(res, 100.0)
    render_s = (clock() - start) / (n_exposures * k)
    return {"psf_s": psf_s, "render_s": render_s}


def time_stream(
    config: ScenarioConfig,
    *,
    n_exposures: int = 100,
    seed: int = 0,
    clock: Callable[[], float] = time.process_time,
) -> float:
    """Measured time, s, per :meth:`ExposureStream.next_exposure` (loop + PSF + detector).

    ``clock``: CPU time by default. Construction and one warm-up exposure are
    not timed. Set ``OPENBLAS_NUM_THREADS=1`` before Python starts to measure
    one core.
    """
    from sim_bench.stream import ExposureStream

    if n_exposures < 1:
        raise ValueError(f"n_exposures must be >= 1, got {n_exposures}")
    stream = ExposureStream(config=config, seed=seed)
    stream.next_exposure(0.0)
    start = clock()
    for _ in range(n_exposures):
        stream.next_exposure(100.0)
    return (clock() - start) / n_exposures


def _median_s(ex: Executor, task: Callable[[], float], repeats: int) -> float:
    return statistics.median(t for _, t in ex.run([(i, task) for i in range(repeats)]))


def _time_scaling(
    one: Executor,
    bench: BenchConfig,
    *,
    scenario_config: Any,
    override: ConfigOverride,
    step_timer: StepTimer,
    time_loop: TimeLoop | None,
    progress: Callable[[str], None],
) -> list[dict[str, Any]]:
    """The cost of a loop step at each of ``bench.samplings_px``, on the one-core executor."""
    scaling: list[dict[str, Any]] = []
    for n_px in bench.samplings_px:
        progress(f"one core, {n_px} px pupil: {bench.timed_exposures} exposures per run")
        cfg = override(scenario_config, bench.steps, n_px)
        timer = functools.partial(step_timer, cfg, bench.timed_exposures, 3)
        runs = [
            statistics.median(t) for _, t in one.run([(i, timer) for i in range(bench.repeats)])
        ]
        row: dict[str, Any] = {"n_px": n_px, "step_s": statistics.median(runs)}
        if time_loop is not None:
            loop = functools.partial(time_loop, n_px, 10 * bench.timed_exposures)
            row["loop_only_step_s"] = _median_s(one, loop, bench.repeats)
        scaling.append(row)
    return scaling


def _time_all_cores(
    bench: BenchConfig,
    *,
    full: Callable[[], float],
    warm: Callable[[], float],
    progress: Callable[[str], None],
) -> float:
    """Median wall time, s, of one whole batch on each of ``bench.workers`` at once."""
    with Executor(ExecutionConfig(workers=bench.workers)) as many:
        progress(f"{bench.workers} workers: one whole batch each")
        list(many.run([(i, warm) for i in range(bench.workers)]))
        walls = []
        for _ in range(bench.repeats):
            t0 = time.perf_counter()
            list(many.run([(i, full) for i in range(bench.workers)]))
            walls.append(time.perf_counter() - t0)
    return statistics.median(walls)


def run_benchmark(
    bench: BenchConfig,
    *,
    scenario_config: Any,
    override: ConfigOverride,
    batch_fn: BatchFunction,
    step_timer: StepTimer = time_exposure_steps,
    time_loop: TimeLoop | None = None,
    progress: Callable[[str], None] = lambda _msg: None,
    quick: bool = False,
) -> dict[str, Any]:
    """Measure and return the figures as a JSON-ready dict.

    Parameters
    ----------
    bench
        What to measure.
    scenario_config
        The scenario's configuration.
    override
        ``override(config, n_steps, pupil_px)``: the configuration to time.
    batch_fn
        The batch function timed (picklable: it runs in worker processes).
    step_timer
        ``step_timer(config, n_exposures, seed)``: seconds per loop step of
        successive exposures, set-up excluded.
    time_loop
        ``time_loop(n_px, n_steps)``: seconds per step of the AO loop alone;
        None leaves those figures out.
    progress
        Called with a short message before each measurement.
    quick
        Whether ``bench`` is a ``--quick`` one (:data:`QUICK`): recorded as the
        report's ``quick``, since its figures are only indicative.
    """
    # Load from other processes skews every figure on a shared machine: record it.
    load_before = os.getloadavg()[0]
    full_cfg = override(scenario_config, bench.steps, bench.pupil_px)
    n_exp = int(full_cfg.exposures_per_batch)
    full = functools.partial(time_batch, batch_fn, full_cfg, 1)
    short_cfg = override(scenario_config, SHORT_STEPS, bench.pupil_px)
    warm = functools.partial(time_batch, batch_fn, short_cfg, 1)
    with Executor(ExecutionConfig(workers=1)) as one:
        progress("one core: warm-up")
        list(one.run([(0, warm)]))
        scaling = _time_scaling(
            one,
            bench,
            scenario_config=scenario_config,
            override=override,
            step_timer=step_timer,
            time_loop=time_loop,
            progress=progress,
        )
        progress(f"one core: whole batches of {bench.steps} loop steps")
        t_full = _median_s(one, full, bench.repeats)
    wall = _time_all_cores(bench, full=full, warm=warm, progress=progress)
    ref = next((r["step_s"] for r in scaling if r["n_px"] == bench.pupil_px), None)
    for r in scaling:
        r["relative_cost"] = r["step_s"] / ref if ref else None
    one_core = n_exp / t_full
    all_cores = bench.workers * n_exp / wall
    return {
        "scenario": bench.scenario,
        "cores": os.cpu_count(),
        "usable_cores": usable_cores(),
        "load_average_1min_before": load_before,
        "load_average_1min_after": os.getloadavg()[0],
        "workers": bench.workers,
        "blas_threads_per_worker": 1,
        "repeats": bench.repeats,
        "statistic": "median",
        "pupil_px": bench.pupil_px,
        "closed_loop_steps_per_s_one_core": 1.0 / ref if ref else None,
        "batch_kept_steps": bench.steps,
        "batch_exposures": n_exp,
        "batch_s_one_core": t_full,
        "exposures_per_s_one_core": one_core,
        "exposures_per_s_all_cores": all_cores,
        "parallel_speedup": all_cores / one_core,
        "pupil_scaling": scaling,
        "quick": quick,
    }
