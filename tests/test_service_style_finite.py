"""Finite floats only in the bench, client and loop configs (style audit, finding 13)."""

from __future__ import annotations

import math

import pytest
from conftest import TinyModel
from pydantic import ValidationError

from service.benchmark import BenchConfig
from service.client import ControlClientConfig
from service.clitools import run_cli
from service.loop import LoopParams


@pytest.mark.parametrize("flag", ["--duration-s", "--ort-time-s", "--rate"])
def test_bench_with_an_infinite_float_is_a_one_line_error(
    flag: str, tiny_model: TinyModel, capsys: pytest.CaptureFixture[str]
) -> None:
    """``focusloop bench --duration-s inf`` was an OverflowError traceback."""
    argv = ["bench", flag, "inf", "--model", str(tiny_model.path)]
    rc = run_cli("focusloop", "", ["service.commands.bench"], argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith(f"focusloop: error: {flag}: ")


@pytest.mark.parametrize("value", [math.inf, math.nan])
def test_configs_refuse_non_finite_floats(value: float) -> None:
    with pytest.raises(ValidationError):
        BenchConfig(duration_s=value)
    with pytest.raises(ValidationError):
        ControlClientConfig(timeout_s=value)
    good = dict(
        gain=0.3, frames_per_update=10, step_limit_nm=50.0, offset_limit_nm=5000.0,
        min_valid_fraction=0.5, stale_after_s=2.0, clip_sigma=3.0, clip_iters=3,
    )  # fmt: skip
    LoopParams.model_validate(good)
    with pytest.raises(ValidationError):
        LoopParams.model_validate({**good, "step_limit_nm": value})
