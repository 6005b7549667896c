"""A demo rerun starts clean, and the bound report keeps the data set's exposure order.

Gaps found by the 2026-12-15 mutation audit of sim_bench (round 1): finding 12 (DM2, a fresh demo
run directory must drop the previous run's daemon state and truth log) and finding
13 (B1, ``observe_plan`` must put the exposures in batch order whatever order the
batches complete in).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import sim_bench.bound as bound_mod
from service.config import load_config
from sim_bench.bound import observe_plan
from sim_bench.dataset import DatasetPlan
from sim_bench.demo import _fresh_run_dir
from sim_bench.demo_config import DemoConfig, Endpoints
from sim_bench.execution import ExecutionConfig
from sim_bench.observer import ObservedBatch, ObserverGrid
from sim_bench.scenarios import ScenarioConfig, scenario


def test_fresh_run_dir_drops_the_last_runs_state_and_truth(tmp_path: Path) -> None:
    """A second demo in the same ``--out`` starts from a zero offset and its own truth log.

    A kept ``daemon-state.json`` is restored by the daemon (the loop would start
    at the last run's offset); a kept ``truth.csv`` would be scored as this run's.
    """
    out = tmp_path / "demo"
    out.mkdir()
    stale = {
        "daemon-state.json": '{"offset_nm": 321.0}',
        "truth.csv": "t_s,focus_nm\n1.0,50.0\n",
        "daemon.log": "old\n",
        "bench.log": "old\n",
    }
    for name, text in stale.items():
        (out / name).write_text(text)
    (out / "keep.txt").write_text("not the demo's")
    config_path, truth_path = _fresh_run_dir(DemoConfig(out_dir=out), Endpoints.free())
    for name in stale:
        assert not (out / name).exists(), f"{name} kept from the last run"
    assert (out / "keep.txt").exists()  # only the demo's own files go
    assert config_path == out / "daemon.toml" and config_path.is_file()
    assert truth_path == out / "truth.csv"
    # the daemon's state file is the one just removed
    assert load_config(config_path).state.path == (out / "daemon-state.json").resolve()


class _ReverseExecutor:
    """An ``Executor`` stand-in whose tasks complete in reverse submission order."""

    def __init__(self, config: ExecutionConfig) -> None:
        self.config = config

    def __enter__(self) -> _ReverseExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def run(self, tasks: Sequence[tuple[int, Callable[[], Any]]]) -> Iterator[tuple[int, Any]]:
        for key, task in reversed(tasks):
            yield key, task()


def _fake_observe_batch(
    config: ScenarioConfig,
    *,
    batch_index: int,
    seed: int,
    n_keep: int,
    grid: ObserverGrid,
    residual_known: bool = True,
) -> ObservedBatch:
    """Exposure ``j`` of batch ``i`` has truth ``100 i + j`` nm (its place is readable)."""
    truth = 100.0 * batch_index + np.arange(n_keep, dtype=np.float64)
    return ObservedBatch(
        truth_nm=truth,
        mean_nm=truth + 1.0,
        map_nm=truth + 2.0,
        p_negative=np.full(n_keep, 0.001 * (batch_index + 1)),
    )


def test_bound_exposures_are_in_batch_order_whatever_the_completion_order(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With several workers batches finish in any order; the report is in data-set order.

    The bound is set beside a model's score exposure by exposure, so its
    ``exposures`` must line up with the frames ``generate`` writes.
    """
    monkeypatch.setattr(bound_mod, "Executor", _ReverseExecutor)
    monkeypatch.setattr(bound_mod, "observe_batch", _fake_observe_batch)
    plan = DatasetPlan(scenario=scenario("S8"), seed=5, n_exposures=5, exposures_per_batch=2)
    assert plan.sizes == [2, 2, 1]
    report = observe_plan(
        plan,
        grid=ObserverGrid(coarse_step_nm=50.0, fine_step_nm=10.0),
        execution=ExecutionConfig(workers=2),
        progress=False,
    )
    exp = report["exposures"]
    truth = [0.0, 1.0, 100.0, 101.0, 200.0]
    assert exp["truth_nm"] == truth
    assert exp["mean_nm"] == [t + 1.0 for t in truth]
    assert exp["map_nm"] == [t + 2.0 for t in truth]
    assert exp["p_negative"] == [0.001, 0.001, 0.002, 0.002, 0.003]
    assert report["summary"]["n_exposures"] == 5
