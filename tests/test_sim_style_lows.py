"""Smaller contracts from the 2026-12 style review of sim_bench (findings 10-24).

- 11: one fixed-rate :class:`~sim_bench.pacing.Ticker` paces replay and the live bench.
- 12: the figures are drawn on a Figure of their own: no global matplotlib backend.
- 13: the demo's daemon configuration is validated by ``service.config``'s models.
- 19: the timing helpers take their clock.
- 24: a resume after a source edit is reported through an injected ``warn``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim_bench.benchmark import time_render, time_stream
from sim_bench.commands.serve import DEFAULT_BENCH_CONTROL_ENDPOINT as SERVE_DEFAULT
from sim_bench.dataset import DatasetPlan, generate_dataset
from sim_bench.demo_config import Endpoints, daemon_toml
from sim_bench.execution import ExecutionConfig
from sim_bench.live import LiveConfig
from sim_bench.observer import SIGN_TEST_ABOVE_NM, summarise
from sim_bench.pacing import Clock, Ticker
from sim_bench.scenarios import scenario


class FakeClock(Clock):
    """Monotonic time that moves only when slept on or told to."""

    def __init__(self) -> None:
        self.now_s = 0.0
        self.slept: list[float] = []

    def monotonic(self) -> float:
        return self.now_s

    def sleep(self, seconds: float, stop: threading.Event) -> bool:
        self.slept.append(seconds)
        self.now_s += max(seconds, 0.0)
        return stop.is_set()


def test_ticker_sleeps_to_each_tick_and_restarts_when_behind() -> None:
    clock = FakeClock()
    ticker = Ticker(clock, period_s=0.1, start_s=clock.monotonic())
    stop = threading.Event()
    clock.now_s += 0.03  # work of the first frame
    assert not ticker.wait(stop)
    assert clock.slept == [pytest.approx(0.07)] and ticker.behind_at_s is None
    clock.now_s += 0.5  # far behind: no sleep, the schedule restarts from now
    assert not ticker.wait(stop)
    assert len(clock.slept) == 1 and ticker.behind_at_s == pytest.approx(0.6)
    assert not ticker.wait(stop)  # on time again, one period after the restart
    assert clock.slept[-1] == pytest.approx(0.1) and ticker.behind_at_s is None
    stop.set()
    assert ticker.wait(stop)
    with pytest.raises(ValueError, match="period_s"):
        Ticker(clock, period_s=0.0, start_s=0.0)


def test_the_bench_control_endpoint_default_is_defined_once() -> None:
    assert LiveConfig().control_endpoint == SERVE_DEFAULT == "tcp://127.0.0.1:5558"


def test_figures_leave_the_global_matplotlib_backend_alone(tmp_path: Path) -> None:
    """A notebook user's interactive backend survives ``plot_bound`` and the demo figure."""
    code = f"""
import matplotlib
matplotlib.use("svg")
import numpy as np
from pathlib import Path
from sim_bench.bound_figure import plot_bound
from sim_bench.demo_scores import closed_loop_figure
from sim_bench.truthlog import TruthRows
report = {{
    "exposures": {{"truth_nm": [1.0, -2.0], "mean_nm": [1.5, -1.0], "p_negative": [0.1, 0.8]}},
    "summary": {{"rmse_ci95_nm": [1.0, 2.0], "rmse_nm": 1.5, "n_exposures": 2}},
    "kind": "k", "scenario": "S1", "seed": 0,
}}
plot_bound(report, Path({str(tmp_path / "b.png")!r}))
t = np.linspace(0.0, 10.0, 20)
half = t / 2
rows = TruthRows(t=t, sodium_focus_nm=t, offset_nm=half, residual_focus_nm=half, seq=np.arange(20))
closed_loop_figure(rows, t_close=3.0, path=Path({str(tmp_path / "c.png")!r}), title="x")
print(matplotlib.get_backend())
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "svg"
    assert (tmp_path / "b.png").stat().st_size > 0 and (tmp_path / "c.png").stat().st_size > 0


def _toml(**kw: Any) -> str:
    ep = Endpoints("tcp://127.0.0.1:6001", "tcp://127.0.0.1:6002", "tcp://127.0.0.1:6003", "-")
    args: dict[str, Any] = {
        "endpoints": ep,
        "state_path": Path("/tmp/s.json"),
        "model": None,
        "gain": 0.4,
        "frames_per_update": 7,
        "step_limit_nm": 80.0,
        "offset_limit_nm": 900.0,
        "accept_bands": ("H", "K"),
        "pixscale_rtol": 0.12,
    }
    return daemon_toml(**{**args, **kw})


def test_the_daemon_configuration_is_checked_by_the_daemons_models() -> None:
    text = _toml()
    assert "[loop]" in text and 'initial_state = "open"' in text
    assert "rcvhwm" not in text  # only the keys the demo sets: the daemon's defaults stand
    with pytest.raises(ValueError, match=r"^daemon configuration \[loop\] offset_limit_nm: "):
        _toml(offset_limit_nm=1e9)
    with pytest.raises(ValueError, match=r"^daemon configuration \[model\] accept_bands: "):
        _toml(accept_bands=("J",))


def test_timers_take_their_clock() -> None:
    ticks = iter(float(i) for i in range(100))
    cam = scenario("S1").camera
    out = time_render(cam, n_exposures=2, pupil_px=32, clock=lambda: next(ticks))
    k = cam.steps_per_exposure
    assert out == {"psf_s": pytest.approx(1.0 / (2 * k)), "render_s": pytest.approx(1.0 / (2 * k))}
    small = scenario("S1").model_copy(update={"residual": "none", "pupil_px": 32})
    ticks = iter(float(i) for i in range(0, 100, 3))
    assert time_stream(small, n_exposures=3, clock=lambda: next(ticks)) == pytest.approx(1.0)


def test_the_sign_key_is_built_from_its_threshold() -> None:
    t = np.array([-900.0, 800.0, 100.0])
    s = summarise(t, t, t, rng=np.random.default_rng(0))
    assert s[f"sign_error_fraction_beyond_{SIGN_TEST_ABOVE_NM:g}_nm"] == 0.0
    assert "sign_error_fraction_beyond_700_nm" in s  # the JSON key is unchanged


def test_a_resume_after_a_source_edit_is_told_to_warn(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_sim_dataset import FakeScenario, fake_batch

    plan = DatasetPlan(scenario=FakeScenario(), seed=1, n_exposures=4, exposures_per_batch=4)
    run = ExecutionConfig(workers=1, in_process=True)
    generate_dataset(plan, tmp_path, execution=run, batch_fn=fake_batch, progress=False)
    path = tmp_path / "dataset.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "source_sha256": "0" * 64}))
    told: list[str] = []
    capsys.readouterr()
    generate_dataset(
        plan, tmp_path, execution=run, batch_fn=fake_batch, progress=False, warn=told.append
    )
    assert len(told) == 1 and "source changed" in told[0]
    assert capsys.readouterr().err == ""  # told, not printed
