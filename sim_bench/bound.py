"""The ideal observer over a whole data set plan: the per-frame RMSE bound of a scenario.

Runs :func:`sim_bench.observer.observe_batch` on every batch of a
:class:`~sim_bench.dataset.DatasetPlan` (in worker processes, as
``generate`` does), so that the exposures are those ``sim-bench generate``
writes for the same scenario, ``--exposures`` and ``--seed``, and the bound
can be set beside a model's score on that very data set, exposure by
exposure.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import numpy as np

from sim_bench.dataset import DatasetPlan
from sim_bench.execution import ExecutionConfig, Executor, progress_bar
from sim_bench.observer import ObservedBatch, ObserverGrid, observe_batch, summarise
from sim_bench.scenarios import ScenarioConfig
from sim_bench.units import M_PER_KM


def observe_plan(
    plan: DatasetPlan[ScenarioConfig],
    *,
    grid: ObserverGrid,
    execution: ExecutionConfig,
    residual_known: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """The bound's report for ``plan``: figures, settings and every exposure's posterior.

    Returns a JSON-ready dict: ``summary`` (:func:`sim_bench.observer.summarise`,
    nm RMS), the scenario, seed and grids, the wall time (s), and
    ``exposures`` with ``truth_nm``, ``mean_nm``, ``map_nm`` and
    ``p_negative`` in data-set order. ``residual_known``: see
    :func:`sim_bench.observer.observe_batch`.
    """
    sizes = plan.sizes
    tasks = [
        (
            i,
            functools.partial(
                observe_batch,
                plan.batch_config(n),
                batch_index=i,
                seed=plan.batch_seed(i),
                n_keep=n,
                grid=grid,
                residual_known=residual_known,
            ),
        )
        for i, n in enumerate(sizes)
    ]
    results: dict[int, ObservedBatch] = {}
    start = time.monotonic()
    name = f"{plan.scenario.name} bound"
    with Executor(execution) as ex, progress_bar(len(sizes), 0, name, "batch", progress) as bar:
        for i, batch in ex.run(tasks):
            results[i] = batch
            bar.update(1)
    ordered = [results[i] for i in range(len(sizes))]
    columns = {
        key: np.concatenate([getattr(b, key) for b in ordered])
        for key in ("truth_nm", "mean_nm", "map_nm", "p_negative")
    }
    summary = summarise(
        columns["truth_nm"],
        columns["mean_nm"],
        columns["map_nm"],
        rng=np.random.default_rng(plan.seed),
    )
    scenario = plan.scenario
    return {
        # told the residual, the observer bounds every estimator; untold, it is one
        "kind": "ideal-observer bound" if residual_known else "model observer, residual unknown",
        "scenario": scenario.name,
        "seed": plan.seed,
        # the overrides that make it another data set than the scenario's own
        "magnitude": scenario.camera.magnitude,
        "sampling_nyquist": scenario.camera.sampling_nyquist,
        "sodium_range_km": [h_m / M_PER_KM for h_m in scenario.sodium_range_m],  # m -> km
        "diversity_range_nm": scenario.diversity_range_nm,
        "grid": grid.model_dump(),
        "summary": summary,
        "wall_s": round(time.monotonic() - start, 1),
        # 1e-6: small wrong-sign probabilities are what a reader looks for
        "exposures": {key: [round(float(v), 6) for v in col] for key, col in columns.items()},
    }
