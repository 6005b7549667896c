"""The live bench's camera overrides: the diversity draw of a stream, the demo's flags."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from sim_bench.arguments import resolve_scenario, scenario_from_args
from sim_bench.demo import main
from sim_bench.demo_config import DemoConfig, Endpoints, bench_argv
from sim_bench.scenarios import ScenarioConfig
from sim_bench.stream import ExposureStream


def _fast(config: ScenarioConfig) -> ScenarioConfig:
    # a perfect loop: no AO calibration, the optics alone
    return config.model_copy(update={"residual": "none"})


def test_a_live_bench_draws_its_diversity_once_from_the_range() -> None:
    cfg = _fast(resolve_scenario("S4", diversity_range_nm=(150.0, 250.0)))
    a, b = ExposureStream(config=cfg, seed=3), ExposureStream(config=cfg, seed=3)
    assert 150.0 <= a.diversity_nm <= 250.0 and a.diversity_nm == b.diversity_nm
    assert ExposureStream(config=cfg, seed=4).diversity_nm != a.diversity_nm
    assert ExposureStream(config=_fast(resolve_scenario("S4")), seed=3).diversity_nm == 200.0


def test_a_fixed_diversity_stream_is_that_cameras_stream() -> None:
    fixed = _fast(resolve_scenario("S4", diversity_range_nm=(150.0, 150.0)))
    s4 = _fast(resolve_scenario("S4"))
    camera = s4.camera.model_copy(update={"diversity_nm": 150.0})
    plain = s4.model_copy(update={"camera": camera})
    a, b = ExposureStream(config=fixed, seed=5), ExposureStream(config=plain, seed=5)
    assert a.diversity_nm == 150.0
    for focus_nm in (0.0, 400.0):
        (fa, ta), (fb, tb) = a.next_exposure(focus_nm), b.next_exposure(focus_nm)
        np.testing.assert_array_equal(fa, fb)  # the loop's and detector's streams unchanged
        assert ta == tb and ta["astig_nm"] == pytest.approx(150.0)


def test_demo_passes_the_camera_overrides_to_the_bench(tmp_path: Path) -> None:
    from sim_bench.commands import serve

    parser = argparse.ArgumentParser()
    serve.register(parser.add_subparsers())
    cfg = DemoConfig(magnitude=14.0, sampling="1/2", diversity_range_nm=(150.0, 250.0))
    args = parser.parse_args(bench_argv(cfg, Endpoints.free(), tmp_path / "t.csv")[3:])
    expected = resolve_scenario(
        "S4", magnitude=14.0, sampling=0.5, diversity_range_nm=(150.0, 250.0)
    )
    assert scenario_from_args(args) == expected
    # none given: the scenario's own camera, and no override flag
    args = parser.parse_args(bench_argv(DemoConfig(), Endpoints.free(), tmp_path / "t.csv")[3:])
    assert scenario_from_args(args) == resolve_scenario("S4")


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--sampling", "0"], "--sampling"),
        (["--magnitude", "-1"], "--magnitude"),
        (["--diversity-range-nm", "250", "150"], "--diversity-range-nm"),
        (["--scenario", "S9"], "--scenario"),
    ],
)
def test_demo_refuses_a_bad_override_before_starting_anything(
    argv: list[str], flag: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*argv, "--out", str(tmp_path / "demo")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("demo: error: ") and flag in line
    assert list(tmp_path.iterdir()) == []
