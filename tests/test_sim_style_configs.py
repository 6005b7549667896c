"""Config contracts from the 2026-12 style review of sim_bench (findings 1, 2 and 6).

- 1: every sim_bench config refuses NaN and infinity, naming the field, and
  ``CameraConfig.diversity_nm`` is bounded (a NaN diversity wrote NaN frames).
- 2: the ranges the command line refuses (sodium 70-110 km, diversity
  0 < lo <= hi <= 1000 nm, magnitude >= 0) are the models' own, and the
  command line's errors still name the flag.
- 6: a ramp step's ``DIVERSNM`` is the diversity its step function rendered
  with, not a second draw.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel, ValidationError

from service.fitsfiles import FileHeader
from sim_bench.aoloop import AOLoopConfig
from sim_bench.arguments import resolve_camera, resolve_scenario
from sim_bench.atmosphere import AtmosphereConfig
from sim_bench.benchmark import BenchConfig
from sim_bench.demo_config import DemoConfig
from sim_bench.drift import DriftConfig
from sim_bench.execution import ExecutionConfig
from sim_bench.live import LiveConfig
from sim_bench.observer import ObserverGrid
from sim_bench.planning import DatasetError
from sim_bench.ramp import RampStep, ramp_preset, ramp_step_diversity_nm
from sim_bench.ramp_writer import simulate_step_file
from sim_bench.replay import ReplayConfig
from sim_bench.scenarios import (
    MAX_DIVERSITY_NM,
    SODIUM_RANGE_LIMITS_M,
    CameraConfig,
    ScenarioConfig,
    scenario,
)

S1 = scenario("S1")

# (model, a float field, the other fields it needs)
FLOAT_FIELDS: list[tuple[type[BaseModel], str, dict[str, Any]]] = [
    (CameraConfig, "diversity_nm", S1.camera.model_dump()),
    (CameraConfig, "read_noise_e", S1.camera.model_dump()),
    (CameraConfig, "exptime_s", S1.camera.model_dump()),
    (ScenarioConfig, "sodium_range_m", S1.model_dump()),
    (ScenarioConfig, "diversity_range_nm", S1.model_dump()),
    (AtmosphereConfig, "r0_m", {}),
    (AtmosphereConfig, "L0_m", {}),
    (AtmosphereConfig, "fractions", {}),
    (AOLoopConfig, "loop_rate_hz", {}),
    (AOLoopConfig, "lgs_spot_fwhm_arcsec", {}),
    (LiveConfig, "rate_hz", {}),
    (LiveConfig, "duration_s", {}),
    (ReplayConfig, "rate_hz", {}),
    (DriftConfig, "step_s", {}),
    (DemoConfig, "step_limit_nm", {}),
    (DemoConfig, "drift_rate_km_per_hour", {}),
    (ObserverGrid, "fine_step_nm", {}),
    (ExecutionConfig, "connect_timeout_s", {"workers": 1}),
]
TUPLE_FIELDS = {"sodium_range_m", "diversity_range_nm", "fractions"}


def _bad(field: str, value: float, base: dict[str, Any]) -> Any:
    if field == "fractions":
        return (value, *AtmosphereConfig().fractions[1:])
    if field in TUPLE_FIELDS:
        return (value, value)
    return value


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize(("model", "field", "base"), FLOAT_FIELDS)
def test_every_config_refuses_nan_and_infinity_naming_the_field(
    model: type[BaseModel], field: str, base: dict[str, Any], value: float
) -> None:
    with pytest.raises(ValidationError) as info:
        model.model_validate({**base, field: _bad(field, value, base)})
    err = info.value.errors()[0]
    assert err["loc"][0] == field
    assert "finite" in err["msg"]


def test_ramp_and_bench_configs_refuse_nan_too() -> None:
    t1 = ramp_preset("T1")
    with pytest.raises(ValidationError, match="focus_offset_nm"):
        type(t1).model_validate({**t1.model_dump(), "focus_offset_nm": float("nan")})
    with pytest.raises(ValidationError, match="samplings_px"):
        BenchConfig.model_validate({"samplings_px": (float("nan"),), "workers": 1})


def test_a_nan_diversity_is_refused_before_any_frame_is_rendered() -> None:
    """The bug: ``diversity_nm=nan`` was accepted and gave all-NaN noiseless frames."""
    cam = S1.camera.model_dump()
    with pytest.raises(ValidationError, match="diversity_nm"):
        CameraConfig.model_validate({**cam, "diversity_nm": float("nan")})


@pytest.mark.parametrize("diversity_nm", [-1.0, MAX_DIVERSITY_NM + 1.0])
def test_the_cameras_diversity_is_bounded(diversity_nm: float) -> None:
    with pytest.raises(ValidationError, match="diversity_nm"):
        CameraConfig.model_validate({**S1.camera.model_dump(), "diversity_nm": diversity_nm})
    # no diversity at all (the optics alone) stays allowed
    CameraConfig.model_validate({**S1.camera.model_dump(), "diversity_nm": 0.0})


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("sodium_range_m", (1.0, 2.0)),  # a "layer" at 1-2 m: km and m mixed up
        ("sodium_range_m", (88e3, 920e3)),
        ("sodium_range_m", (92e3, 88e3)),
        ("diversity_range_nm", (1.0, 1e9)),
        ("diversity_range_nm", (230.0, 130.0)),
        ("diversity_range_nm", (0.0, 130.0)),
    ],
)
def test_the_scenario_holds_the_ranges_the_command_line_refuses(
    field: str, value: tuple[float, float]
) -> None:
    with pytest.raises(ValidationError) as info:
        ScenarioConfig.model_validate({**S1.model_dump(), field: value})
    assert info.value.errors()[0]["loc"] == (field,)


def test_the_limits_are_the_ones_the_command_line_applies() -> None:
    lo_m, hi_m = SODIUM_RANGE_LIMITS_M
    inside = resolve_scenario("S1", sodium_range_km=(lo_m / 1e3, hi_m / 1e3))
    assert inside.sodium_range_m == (lo_m, hi_m)
    with pytest.raises(DatasetError, match=r"^--sodium-range-km: .*110 km"):
        resolve_scenario("S1", sodium_range_km=(lo_m / 1e3, hi_m / 1e3 + 0.5))
    with pytest.raises(DatasetError, match=f"^--diversity-range-nm: .*{MAX_DIVERSITY_NM:g}"):
        resolve_scenario("S1", diversity_range_nm=(100.0, MAX_DIVERSITY_NM + 1.0))
    assert resolve_scenario("S1", diversity_range_nm=(100.0, MAX_DIVERSITY_NM))


@pytest.mark.parametrize("magnitude", [-1.0, float("nan"), float("inf"), 31.0])
def test_the_magnitude_range_is_the_cameras(magnitude: float) -> None:
    with pytest.raises(ValidationError, match="magnitude"):
        CameraConfig.model_validate({**S1.camera.model_dump(), "magnitude": magnitude})
    with pytest.raises(DatasetError, match=r"^--magnitude: must be a finite number >= 0"):
        resolve_camera(S1.camera, magnitude=magnitude, sampling=None)


def test_a_ramp_steps_diversnm_is_what_its_step_function_rendered_with() -> None:
    """An injected step function's own diversity is recorded; no second draw."""
    ramp = ramp_preset("T1").model_copy(update={"diversity_range_nm": (150.0, 250.0)})
    header = FileHeader(imagetyp="OBJECT", exptime_s=0.01, band="K", pixscale_arcsec=0.05)

    def step(config: Any, *, step_index: int, seed: int) -> RampStep:
        return RampStep(np.zeros((2, 3, 3), dtype=np.uint16), 10.0, 123.0)

    def pair(config: Any, *, step_index: int, seed: int) -> tuple[Any, float]:
        return np.zeros((2, 3, 3), dtype=np.uint16), 10.0

    content = simulate_step_file(step, ramp, 0, 4, header)
    assert content.table is not None
    assert list(content.table["DIVERSNM"]) == [123.0, 123.0]
    # a plain pair (simulate_ramp_step's) renders the ramp's own draw: that is recorded
    # (the diff review: such a ramp had lost its DIVERSNM column)
    content = simulate_step_file(pair, ramp, 0, 4, header)
    assert content.table is not None
    drawn = ramp_step_diversity_nm(ramp, step_index=0, seed=4)
    assert 150.0 <= drawn <= 250.0 and list(content.table["DIVERSNM"]) == [drawn, drawn]
    fixed = simulate_step_file(pair, ramp_preset("T1"), 0, 4, header)
    assert fixed.table is not None and "DIVERSNM" not in fixed.table  # the camera's own
