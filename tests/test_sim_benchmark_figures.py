"""The figures ``sim-bench bench`` prints, computed from known timings.

Gaps found by the 2026-12-15 mutation audit of sim_bench (round 2), finding 4 (B1-B5): the cost of
a loop step relative to the 160 px default, closed-loop steps per second (not
seconds per step), the all-cores rate (``workers`` batches per wall time), the
parallel speedup (all cores over one core) and the per-step time of an exposure
(divided by its ``steps_per_exposure``).

Nothing here measures the machine: the timers are fakes. ``run_benchmark`` runs
with an in-process stand-in for its ``Executor`` that charges every batch to a fake
clock, one worker's batches after each other and the workers side by side, so
every figure is known exactly.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

import pytest

from sim_bench import benchmark
from sim_bench.benchmark import BenchConfig, run_benchmark, time_exposure_steps
from sim_bench.execution import ExecutionConfig
from sim_bench.scenarios import scenario

T = TypeVar("T")

# Fake seconds per exposure of a batch on one core (binary fractions: exact sums).
EXPOSURE_S = 0.25
# How much slower each batch runs when the workers share the machine (memory
# bandwidth, turbo): the all-cores rate is then below workers x the one-core rate.
SHARED_SLOWDOWN = 1.25
# Fake seconds per loop step per pupil pixel across, for the scaling rows.
STEP_S_PER_PX = 2.0**-12


class FakeClock:
    """``time.perf_counter`` that only moves when a fake batch or the executor moves it."""

    def __init__(self) -> None:
        self.now = 100.0
        self.slowdown = 1.0

    def perf_counter(self) -> float:
        return self.now


@dataclasses.dataclass(frozen=True)
class FakeConfig:
    """What the override returns: how many exposures a batch has, on which pupil grid."""

    exposures_per_batch: int
    pupil_px: int


def fake_override(config: Any, n_steps: int, pupil_px: int) -> FakeConfig:
    """Ten loop steps per exposure, like the scenarios."""
    return FakeConfig(exposures_per_batch=max(1, n_steps // 10), pupil_px=pupil_px)


def fake_step_timer(config: FakeConfig, n_exposures: int, seed: int) -> list[float]:
    """A loop step costs in proportion to the pupil sampling (80 px: half of 160 px)."""
    return [STEP_S_PER_PX * config.pupil_px] * n_exposures


def make_fake_executor(clock: FakeClock) -> type:
    """An ``Executor`` stand-in: tasks run here, on ``workers`` simulated side by side."""

    class FakeExecutor:
        def __init__(self, config: ExecutionConfig) -> None:
            self.workers = config.workers

        def __enter__(self) -> FakeExecutor:
            return self

        def __exit__(self, *exc: object) -> None:
            return None

        def run(self, tasks: Sequence[tuple[int, Callable[[], T]]]) -> Iterator[tuple[int, T]]:
            # each task goes to the worker free first; the run ends when the last is done
            free_at = [clock.now] * self.workers
            clock.slowdown = SHARED_SLOWDOWN if self.workers > 1 else 1.0
            results = []
            for key, task in tasks:
                worker = min(range(self.workers), key=free_at.__getitem__)
                clock.now = free_at[worker]
                results.append((key, task()))
                free_at[worker] = clock.now
            clock.now = max(free_at)
            yield from results

    return FakeExecutor


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    """A fake clock for ``sim_bench.benchmark`` and an executor that charges to it."""
    fake = FakeClock()
    monkeypatch.setattr(benchmark, "time", types.SimpleNamespace(perf_counter=fake.perf_counter))
    monkeypatch.setattr(benchmark, "Executor", make_fake_executor(fake))
    return fake


def run_fake_bench(clock: FakeClock, **fields: Any) -> dict[str, Any]:
    """``run_benchmark`` on the fakes: batches advance ``clock`` by their exposures' cost."""

    def batch_fn(config: FakeConfig, *, batch_index: int, seed: int) -> Any:
        clock.now += EXPOSURE_S * config.exposures_per_batch * clock.slowdown
        return None

    bench = BenchConfig(**{"steps": 40, "timed_exposures": 2, "repeats": 3, **fields})
    return run_benchmark(
        bench,
        scenario_config=object(),
        override=fake_override,
        batch_fn=batch_fn,
        step_timer=fake_step_timer,
    )


def test_pupil_scaling_is_relative_to_the_160_px_default(clock: FakeClock) -> None:
    """80 px costs half a 160 px step, 320 px twice (B1).

    The relative cost is what tells a user how much a finer pupil grid slows
    generation down; inverted, a finer grid would look cheaper.
    """
    result = run_fake_bench(clock, samplings_px=(80, 160, 320), workers=2)
    rows = result["pupil_scaling"]
    assert [r["n_px"] for r in rows] == [80, 160, 320]
    assert [r["step_s"] for r in rows] == pytest.approx([STEP_S_PER_PX * n for n in (80, 160, 320)])
    assert [r["relative_cost"] for r in rows] == pytest.approx([0.5, 1.0, 2.0])


def test_closed_loop_rate_is_steps_per_second_at_the_default_sampling(clock: FakeClock) -> None:
    """The headline rate is 1 / (seconds per step) of the 160 px row (B2).

    A step of 160 / 4096 s is 25.6 steps per second; reporting the seconds per
    step under a "per second" name would be off by a factor of 655.
    """
    result = run_fake_bench(clock, samplings_px=(80, 160), workers=2)
    step_160 = result["pupil_scaling"][1]["step_s"]
    assert step_160 == pytest.approx(STEP_S_PER_PX * 160)
    assert result["closed_loop_steps_per_s_one_core"] == pytest.approx(1.0 / step_160)
    assert result["closed_loop_steps_per_s_one_core"] == pytest.approx(25.6)


def test_exposure_rates_count_every_workers_batch(clock: FakeClock) -> None:
    """One core: exposures / batch time; all cores: workers x exposures / wall time (B3).

    A batch of 4 exposures takes 1 s alone, 1.25 s while 3 workers run one each side
    by side: 4 exposures/s on one core, 12 / 1.25 = 9.6 on all cores. Leaving out
    the workers factor would report the all-cores rate no faster than one core.
    """
    result = run_fake_bench(clock, samplings_px=(80,), workers=3)
    assert result["batch_exposures"] == 4
    assert result["batch_s_one_core"] == pytest.approx(1.0)
    assert result["exposures_per_s_one_core"] == pytest.approx(
        result["batch_exposures"] / result["batch_s_one_core"]
    )
    assert result["exposures_per_s_one_core"] == pytest.approx(4.0)
    assert result["exposures_per_s_all_cores"] == pytest.approx(3 * 4 / (EXPOSURE_S * 4 * 1.25))
    assert result["exposures_per_s_all_cores"] == pytest.approx(9.6)


def test_parallel_speedup_is_all_cores_over_one_core(clock: FakeClock) -> None:
    """The speedup is the all-cores rate over the one-core rate: 2 / 1.25 = 1.6 here (B4).

    It tells a user what extra workers buy; inverted it reads below 1, as if
    parallel generation were slower.
    """
    result = run_fake_bench(clock, samplings_px=(80,), workers=2)
    assert result["parallel_speedup"] == pytest.approx(
        result["exposures_per_s_all_cores"] / result["exposures_per_s_one_core"]
    )
    assert result["parallel_speedup"] == pytest.approx(2 / SHARED_SLOWDOWN)
    assert result["workers"] == 2


def test_exposure_step_time_is_per_loop_step(monkeypatch: pytest.MonkeyPatch) -> None:
    """``time_exposure_steps`` divides an exposure's time by its loop steps (B5).

    The fake clock advances 1 s per reading, so every exposure takes 1 s: with 10
    loop steps per exposure that is 0.1 s per step. Undivided, the step cost (and
    the steps-per-second figure built on it) would be 10x off.
    """
    ticks = iter(float(i) for i in range(1_000_000))
    monkeypatch.setattr(benchmark, "time", types.SimpleNamespace(perf_counter=lambda: next(ticks)))
    base = scenario("S4")
    update = {"residual": "none", "pupil_px": 32, "discard_steps": 0, "steps_per_batch": 30}
    config = type(base).model_validate({**base.model_dump(), **update})
    k = config.camera.steps_per_exposure
    assert k == 10
    out = time_exposure_steps(config, 3, seed=5)
    assert out == pytest.approx([1.0 / k] * 3)
