"""What a demo runs: its settings and the daemon's and the bench's configuration and command lines.

:class:`DemoConfig` holds the settings of one run (``python -m sim_bench.demo``'s
flags); :class:`Endpoints` the loopback endpoints the children talk on. From
them :func:`daemon_toml` builds the daemon's TOML configuration (checked as the
daemon would check it), :func:`daemon_argv` and :func:`bench_argv` the
children's command lines. Nothing here starts a process.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from service.config import (
    EndpointsConfig,
    InitialState,
    LoopConfig,
    MetricsConfig,
    ModelConfig,
    StateConfig,
    render_toml,
)
from service.loopback import free_endpoints


class DemoConfig(BaseModel):
    """Settings of one demo run (times in s, altitudes in km, focus in nm RMS)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    duration_s: float = Field(default=90.0, gt=0.0, description="Total run time, s")
    open_s: float = Field(default=20.0, ge=0.0, description="Open-loop period before closing")
    settle_s: float = Field(default=15.0, ge=0.0, description="Ignored after closing when scoring")
    out_dir: Path = Field(default=Path("runs/demo"), description="Run directory")
    figure: Path | None = Field(default=None, description="Figure path (default out_dir/...)")
    scenario: str = Field(default="S4", description="Bench scenario")
    magnitude: float | None = Field(default=None, description="Star magnitude override")
    sampling: str | None = Field(default=None, description="Sampling override, e.g. '1/2'")
    diversity_range_nm: tuple[float, float] | None = Field(
        default=None, description="Diversity drawn once from LO..HI, nm RMS (override)"
    )
    model: Path | None = Field(default=None, description="ONNX model (default: the shipped one)")
    rate_hz: float = Field(default=5.0, gt=0.0, le=1000.0, description="Bench frame rate")
    frames_per_update: int = Field(default=10, ge=1, description="Daemon frames per update")
    gain: float = Field(default=0.5, gt=0.0, le=1.0, description="Integrator gain")
    step_limit_nm: float = Field(default=100.0, gt=0.0, description="Largest step per update")
    offset_limit_nm: float = Field(default=1100.0, gt=0.0, description="Largest offset")
    drift: str = Field(default="ramp", pattern="^(constant|ramp|random-walk)$")
    drift_start_km: float = Field(default=89.4, ge=85.0, le=95.0, description="Sodium at start")
    drift_rate_km_per_hour: float = Field(default=-0.4, description="Ramp rate, km/h")
    drift_sigma_km_per_sqrt_hour: float = Field(default=0.5, ge=0.0, description="Walk, km/sqrt h")
    time_compression: float = Field(default=60.0, gt=0.0, description="Drift clock / wall clock")
    background_frames: int = Field(default=20, ge=1, le=10_000, description="Master from N frames")
    accept_bands: tuple[str, ...] = Field(default=("H", "K", "Ks"), description="Bands accepted")
    pixscale_rtol: float = Field(default=0.10, ge=0.0, lt=1.0, description="Pixel-scale tolerance")
    seed: int = Field(default=1, ge=0, description="Bench random seed")
    watch: bool | None = Field(default=None, description="Run the live view (None: if a tty)")

    @model_validator(mode="after")
    def _closes(self) -> DemoConfig:
        # a run that ends before the loop closes shows nothing of what the demo is for
        if self.open_s >= self.duration_s:
            raise ValueError(
                f"open_s ({self.open_s:g} s) must be shorter than duration_s "
                f"({self.duration_s:g} s), or the loop never closes"
            )
        return self

    @property
    def figure_path(self) -> Path:
        """Where the figure goes: ``figure``, or ``out_dir/closed_loop.png``."""
        return self.figure if self.figure is not None else self.out_dir / "closed_loop.png"


@dataclass(frozen=True)
class Endpoints:
    """The four loopback endpoints of a demo."""

    frames: str
    publish: str
    control: str
    bench_control: str

    @classmethod
    def free(cls) -> Endpoints:
        """Four loopback endpoints free at the time of the call."""
        return cls(*free_endpoints(4))


def daemon_toml(
    *,
    endpoints: Endpoints,
    state_path: Path,
    model: Path | None,
    gain: float,
    frames_per_update: int,
    step_limit_nm: float,
    offset_limit_nm: float,
    accept_bands: Sequence[str],
    pixscale_rtol: float,
) -> str:
    """The daemon's TOML configuration for a bench on loopback.

    Each section is built and validated as ``service.config``'s model of it,
    so that a key or bound the daemon would refuse is a one-line
    ``ValueError`` here, not an error in the child's log; only the keys set
    here are written (the daemon's defaults stand for the rest).
    """
    model_fields: dict[str, Any] = {
        "accept_bands": tuple(accept_bands),
        "pixscale_rtol": pixscale_rtol,
    }
    if model is not None:
        model_fields["path"] = model.resolve()
    builders: dict[str, tuple[type[BaseModel], dict[str, Any]]] = {
        "endpoints": (
            EndpointsConfig,
            {
                "frames": endpoints.frames,
                "publish": endpoints.publish,
                "control": endpoints.control,
            },
        ),
        # port 0: any free port, so that demos and tests never collide on 9108
        "metrics": (MetricsConfig, {"enabled": True, "host": "127.0.0.1", "port": 0}),
        "model": (ModelConfig, model_fields),
        "loop": (
            LoopConfig,
            {
                "gain": gain,
                "frames_per_update": frames_per_update,
                "step_limit_nm": step_limit_nm,
                "offset_limit_nm": offset_limit_nm,
                "initial_state": InitialState.OPEN,
            },
        ),
        "state": (StateConfig, {"path": state_path.resolve()}),
    }
    sections: dict[str, dict[str, Any]] = {}
    for name, (section, fields) in builders.items():
        try:
            built = section(**fields)
        except ValidationError as exc:
            err = exc.errors()[0]
            key = ".".join(str(part) for part in err["loc"])
            msg = str(err["msg"]).removeprefix("Value error, ")
            raise ValueError(f"daemon configuration [{name}] {key}: {msg}") from None
        sections[name] = built.model_dump(mode="json", exclude_unset=True)
    return render_toml(sections)


def daemon_argv(config_path: Path) -> list[str]:
    """The command line of the daemon child, reading ``config_path``."""
    return [sys.executable, "-m", "service.cli", "serve", "--config", str(config_path)]


def bench_argv(cfg: DemoConfig, endpoints: Endpoints, truth_log: Path) -> list[str]:
    """The command line of the ``sim-bench serve`` child of a demo."""
    return [
        sys.executable, "-m", "sim_bench.cli", "serve",
        "--scenario", cfg.scenario,
        "--rate", str(cfg.rate_hz),
        "--frames-endpoint", endpoints.frames,
        "--offsets-endpoint", endpoints.publish,
        "--control-endpoint", endpoints.bench_control,
        "--drift", cfg.drift,
        "--drift-start-km", str(cfg.drift_start_km),
        "--drift-rate-km-per-hour", str(cfg.drift_rate_km_per_hour),
        "--drift-sigma-km-per-sqrt-hour", str(cfg.drift_sigma_km_per_sqrt_hour),
        "--time-compression", str(cfg.time_compression),
        "--truth-log", str(truth_log),
        "--seed", str(cfg.seed),
        *bench_overrides(cfg),
    ]  # fmt: skip


def bench_overrides(cfg: DemoConfig) -> list[str]:
    """The camera overrides of ``cfg`` as ``sim-bench serve`` flags (none: the scenario's)."""
    out: list[str] = []
    if cfg.magnitude is not None:
        out += ["--magnitude", repr(cfg.magnitude)]
    if cfg.sampling is not None:
        out += ["--sampling", cfg.sampling]
    if cfg.diversity_range_nm is not None:
        out += ["--diversity-range-nm", *(repr(v) for v in cfg.diversity_range_nm)]
    return out
