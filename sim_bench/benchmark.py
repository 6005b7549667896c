"""How fast the simulator runs: closed-loop steps and exposures per second.

Every timing runs in spawned worker processes with one BLAS thread each
(:class:`sim_bench.dataset.Executor`), so "one core" means one core and "all
cores" means one batch per core, as ``sim-bench generate`` runs them.

What is timed is the real batch path, :func:`sim_bench.exposure.simulate_batch`
(closed-loop steps, PSF formation and the detector model; no file I/O):

- the cost of a loop step: from two batches that differ only in their number
  of kept loop steps, so the one-off batch set-up (pupil, atmosphere,
  reconstructor) cancels; at each pupil sampling for the scaling figure;
- exposures per second: whole batches, set-up included, which is the rate a
  data set is generated at, on one core and with one batch per core;
- optionally the AO loop alone (:func:`sim_bench.aoloop.time_loop`).

Each figure is the median of ``repeats`` runs, after a warm-up run (imports
and caches).
"""

from __future__ import annotations

import functools
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from sim_bench.dataset import BatchFunction, ExecutionConfig, Executor

# (config, n_kept_steps, pupil_px) -> the config whose batch keeps that many
# loop steps after the discarded ones, on that pupil grid.
ConfigOverride = Callable[[Any, int, int], Any]
TimeLoop = Callable[[int, int], float]
# Kept steps of the shortest batch: one exposure (10 loop steps).
SHORT_STEPS = 10


class BenchConfig(BaseModel):
    """What ``sim-bench bench`` measures.

    Attributes
    ----------
    scenario
        Scenario whose camera and photometry are simulated.
    steps
        Kept loop steps of the timed full batch (1000: 100 exposures).
    scaling_steps
        Extra loop steps of the batches timed at each pupil sampling.
    repeats
        Runs per figure; the median is reported.
    samplings_px
        Pupil samplings (pixels across the pupil) for the scaling figure.
    pupil_px
        Pupil sampling of the full-batch figures (the scenario's: 160).
    workers
        Processes for the all-cores figure.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    scenario: str = "S4"
    steps: int = Field(default=1000, ge=2 * SHORT_STEPS)
    scaling_steps: int = Field(default=100, ge=SHORT_STEPS)
    repeats: int = Field(default=3, ge=1)
    samplings_px: tuple[int, ...] = Field(default=(80, 160, 320), min_length=1)
    pupil_px: int = Field(default=160, ge=16)
    workers: int = Field(default_factory=lambda: os.cpu_count() or 1, ge=1)


QUICK: dict[str, Any] = {"steps": 20, "scaling_steps": 10, "repeats": 1}
"""Overrides for ``--quick``: seconds, not minutes; the figures are only indicative."""


def time_batch(batch_fn: BatchFunction, config: Any, seed: int) -> float:
    """Wall time of one ``batch_fn`` call, s (runs in a worker)."""
    t0 = time.perf_counter()
    batch_fn(config, batch_index=0, seed=seed)
    return time.perf_counter() - t0


def _median_s(ex: Executor, task: Callable[[], float], repeats: int) -> float:
    return statistics.median(t for _, t in ex.run([(i, task) for i in range(repeats)]))


def run_benchmark(
    bench: BenchConfig,
    *,
    scenario_config: Any,
    override: ConfigOverride,
    batch_fn: BatchFunction,
    time_loop: TimeLoop | None = None,
    progress: Callable[[str], None] = lambda _msg: None,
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
    time_loop
        ``time_loop(n_px, n_steps)``: seconds per step of the AO loop alone;
        None leaves those figures out.
    progress
        Called with a short message before each measurement.
    """

    def task(n_steps: int, pupil_px: int) -> Callable[[], float]:
        cfg = override(scenario_config, n_steps, pupil_px)
        return functools.partial(time_batch, batch_fn, cfg, 1)

    n_exp = int(override(scenario_config, bench.steps, bench.pupil_px).exposures_per_batch)
    full = task(bench.steps, bench.pupil_px)
    scaling: list[dict[str, Any]] = []
    with Executor(ExecutionConfig(workers=1)) as one:
        for n_px in bench.samplings_px:
            progress(f"one core, {n_px} px pupil: batches of {SHORT_STEPS} and more loop steps")
            short = task(SHORT_STEPS, n_px)
            longer = task(SHORT_STEPS + bench.scaling_steps, n_px)
            list(one.run([(0, short)]))  # warm-up
            dt = _median_s(one, longer, bench.repeats) - _median_s(one, short, bench.repeats)
            row: dict[str, Any] = {"n_px": n_px, "step_s": dt / bench.scaling_steps}
            if time_loop is not None:
                loop = functools.partial(time_loop, n_px, bench.scaling_steps)
                row["loop_only_step_s"] = _median_s(one, loop, bench.repeats)
            scaling.append(row)
        progress(f"one core: full batch of {bench.steps} loop steps")
        t_short = _median_s(one, task(SHORT_STEPS, bench.pupil_px), bench.repeats)
        t_full = _median_s(one, full, bench.repeats)
    with Executor(ExecutionConfig(workers=bench.workers)) as many:
        progress(f"{bench.workers} workers: one full batch each")
        warm = task(SHORT_STEPS, bench.pupil_px)
        list(many.run([(i, warm) for i in range(bench.workers)]))
        walls = []
        for _ in range(bench.repeats):
            t0 = time.perf_counter()
            list(many.run([(i, full) for i in range(bench.workers)]))
            walls.append(time.perf_counter() - t0)
        wall = statistics.median(walls)
    ref = next((r["step_s"] for r in scaling if r["n_px"] == bench.pupil_px), None)
    for r in scaling:
        r["relative_cost"] = r["step_s"] / ref if ref else None
    marginal_s = t_full - t_short
    one_core = n_exp / t_full
    all_cores = bench.workers * n_exp / wall
    return {
        "scenario": bench.scenario,
        "cores": os.cpu_count(),
        "workers": bench.workers,
        "blas_threads_per_worker": 1,
        "repeats": bench.repeats,
        "statistic": "median",
        "pupil_px": bench.pupil_px,
        "batch_kept_steps": bench.steps,
        "batch_exposures": n_exp,
        "batch_s_one_core": t_full,
        "closed_loop_steps_per_s_one_core": (
            (bench.steps - SHORT_STEPS) / marginal_s if marginal_s > 0 else None
        ),
        "exposures_per_s_one_core": one_core,
        "exposures_per_s_all_cores": all_cores,
        "parallel_speedup": all_cores / one_core,
        "pupil_scaling": scaling,
    }
