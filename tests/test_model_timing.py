"""The latency budget check of ``model-export export --time``."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import write_tiny_model

from model_export.timing import BUDGET_S, Timing, over_budget, time_onnx


def _timings(lone_s: float) -> list[Timing]:
    return [
        Timing(batch=1, threads=1, median_s=lone_s, p99_s=2 * lone_s),
        Timing(batch=32, threads=1, median_s=10 * lone_s, p99_s=20 * lone_s),
        Timing(batch=1, threads=2, median_s=0.5 * lone_s, p99_s=lone_s),
    ]


def test_a_model_within_the_budget_gets_no_warning() -> None:
    assert over_budget(_timings(0.9 * BUDGET_S)) is None
    assert over_budget(_timings(BUDGET_S)) is None


def test_a_slow_model_is_named_with_its_figure_and_the_budget() -> None:
    # judged on batch 1 / one thread only: the batched and two-thread rows are faster
    msg = over_budget(_timings(0.597e-3))
    assert msg is not None
    assert "0.597 ms" in msg and "0.25 ms" in msg and "1000 frames/s" in msg
    assert over_budget(_timings(0.3e-3), budget_s=0.4e-3) is None


def test_without_a_lone_window_timing_nothing_is_judged() -> None:
    assert over_budget([Timing(batch=8, threads=1, median_s=1.0, p99_s=1.0)]) is None


def test_time_onnx_times_every_batch_and_thread_count(tiny_onnx: Path) -> None:
    got = time_onnx(tiny_onnx, batches=(1, 4), threads=(1,), runs=5)
    assert [(t.batch, t.threads) for t in got] == [(1, 1), (4, 1)]
    assert all(0 < t.median_s <= t.p99_s for t in got)


@pytest.fixture()
def tiny_onnx(tmp_path: Path) -> Path:
    return write_tiny_model(tmp_path / "tiny.onnx").path
