"""The command lines' defaults are the config models' (style review of sim_bench, finding 8).

The flags default to None and the models keep their own defaults; the help
reads them from the models when it is printed (so that a plain parse imports
neither zmq nor the simulator), and these tests check what it prints.
"""

from __future__ import annotations

import argparse
import re
from typing import Any

import pytest
from pydantic import BaseModel

from service.clitools import build_parser
from sim_bench.cli import COMMANDS
from sim_bench.demo import main as demo_main
from sim_bench.demo_config import DemoConfig
from sim_bench.drift import DriftConfig
from sim_bench.live import LiveConfig
from sim_bench.observer import ObserverGrid
from sim_bench.replay import ReplayConfig


def _subparser(name: str) -> argparse.ArgumentParser:
    parser = build_parser("sim-bench", "", COMMANDS)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def _help_default(parser: argparse.ArgumentParser, flag: str) -> str:
    action = next(a for a in parser._actions if flag in a.option_strings)
    assert action.default is None, f"{flag} must default to None (the model's default)"
    shown = parser._get_formatter()._expand_help(action)  # the help as printed
    m = re.search(r"default ([^;),:]+)", shown)
    assert m, f"{flag}'s help gives no default"
    return m.group(1).strip()


def _model_default(model: type[BaseModel], field: str) -> Any:
    value = model.model_fields[field].default
    return getattr(value, "value", value)  # an enum's value, as the flag spells it


def _same(text: str, value: Any) -> bool:
    return f"{value:g}" == text if isinstance(value, float) else str(value) == text


@pytest.mark.parametrize(
    ("command", "flag", "model", "field"),
    [
        ("serve", "--rate", LiveConfig, "rate_hz"),
        ("serve", "--time-compression", LiveConfig, "time_compression"),
        ("serve", "--background-frames", LiveConfig, "background_frames"),
        ("serve", "--startup-delay-s", LiveConfig, "startup_delay_s"),
        ("serve", "--drift", DriftConfig, "kind"),
        ("serve", "--drift-start-km", DriftConfig, "start_km"),
        ("serve", "--drift-rate-km-per-hour", DriftConfig, "rate_km_per_hour"),
        ("serve", "--drift-sigma-km-per-sqrt-hour", DriftConfig, "sigma_km_per_sqrt_hour"),
        ("replay", "--rate", ReplayConfig, "rate_hz"),
        ("replay", "--startup-delay-s", ReplayConfig, "startup_delay_s"),
        ("bound", "--coarse-step-nm", ObserverGrid, "coarse_step_nm"),
        ("bound", "--fine-step-nm", ObserverGrid, "fine_step_nm"),
    ],
)
def test_help_gives_the_models_default(
    command: str, flag: str, model: type[BaseModel], field: str
) -> None:
    text = _help_default(_subparser(command), flag)
    assert _same(text, _model_default(model, field)), (flag, text)


def test_serve_without_flags_gives_the_models_configs() -> None:
    from sim_bench.commands.serve import _configs

    args = _subparser("serve").parse_args([])
    live, drift = _configs(args)
    assert live == LiveConfig()
    assert drift == DriftConfig()


@pytest.mark.parametrize(
    ("field", "text"),
    [
        ("duration_s", "run time, s (default 90)"),
        ("open_s", "(default 20)"),
        ("rate_hz", "bench frame rate, Hz (default 5)"),
        ("gain", "integrator gain (default 0.5)"),
        ("drift_start_km", "(85-95, default 89.4)"),
        ("drift_rate_km_per_hour", "ramp (-0.4 km/h)"),
        ("seed", "bench seed (default 1)"),
    ],
)
def test_demo_help_is_filled_from_demo_config(
    field: str, text: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        demo_main(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert text in out
    assert field in DemoConfig.model_fields
