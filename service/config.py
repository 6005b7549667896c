"""The daemon's configuration: one TOML file plus ``FOCUSLOOP_...`` environment overrides.

:func:`load_config` reads the TOML file, then applies environment variables
named ``FOCUSLOOP_<SECTION>__<KEY>`` (e.g. ``FOCUSLOOP_LOOP__GAIN=0.3``),
which take precedence over the file. Everything is validated once at start:
an unknown key (in the file, or a ``FOCUSLOOP_*`` variable that names none),
an invalid or non-finite value raises :class:`ConfigError` whose message
is one line naming the key (``loop.gain: ...``), so ``focusloop serve`` and
``focusloop check-config`` can report it and exit with code 2.

All endpoints default to loopback. Units are in the key names; focus is in
nm RMS (Noll Z4) as everywhere at the project's boundaries.
"""

from __future__ import annotations

import difflib
import os
import tomllib
from collections.abc import Mapping
from enum import StrEnum
from pathlib import Path
from typing import Any, Final

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from service.control_protocol import GAIN_MAX, GAIN_MIN, MIN_FRAMES_PER_UPDATE
from service.frames import DEFAULT_SATURATION_ADU
from service.guard import narrow_range_warning
from service.loop import MAX_FRAMES_PER_UPDATE, MAX_OFFSET_LIMIT_NM
from service.model_meta import default_model_path
from service.protocol import (
    BANDS,
    DEFAULT_CONTROL_ENDPOINT,
    DEFAULT_FRAME_ENDPOINT,
    DEFAULT_PUB_ENDPOINT,
)
from service.sampling import band_centre_m

ENV_PREFIX: Final = "FOCUSLOOP_"
ENV_NESTED_DELIMITER: Final = "__"
#: ``FOCUSLOOP_*`` variables the project documents for purposes other than config
#: keys, exempt from :func:`check_environment` (none so far: grep docs/ and deploy/).
ENV_OTHER_USES: Final[frozenset[str]] = frozenset()

# allow_inf_nan=False: an infinite limit (TOML ``inf``) would silently disable its
# guard, and NaN compares false with every bound; every float key must be finite.
_SECTION = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class ConfigError(ValueError):
    """An unreadable or invalid configuration; the message is one line naming the key."""


class InitialState(StrEnum):
    """Loop state at start when no persisted state is restored."""

    OPEN = "open"
    CLOSED = "closed"
    HOLD = "hold"


class LogLevel(StrEnum):
    """Minimum level of the JSON log events on stdout."""

    DEBUG = "debug"
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"


def check_endpoint(value: str) -> str:
    """``value`` if it is a ZeroMQ endpoint the daemon and its tools use; else ``ValueError``.

    ZeroMQ accepts many transports; the daemon only needs these, and a typo
    (e.g. a missing ``tcp://``) should fail at start rather than at bind or
    connect time. ``focusloop watch`` and ``record`` check their flags with it.
    """
    if not value.startswith(("tcp://", "ipc://", "inproc://")):
        raise ValueError(f"endpoint {value!r} must start with tcp://, ipc:// or inproc://")
    return value


class EndpointsConfig(BaseModel):
    """ZeroMQ endpoints (protocol.md) and socket buffer sizes."""

    model_config = _SECTION

    frames: str = Field(
        default=DEFAULT_FRAME_ENDPOINT, description="Frame source PUB endpoint; the daemon connects"
    )
    publish: str = Field(
        default=DEFAULT_PUB_ENDPOINT, description="Estimates/offsets PUB endpoint; the daemon binds"
    )
    control: str = Field(
        default=DEFAULT_CONTROL_ENDPOINT, description="Control REP endpoint; the daemon binds"
    )
    rcvhwm: int = Field(
        default=100_000, ge=1, description="Receive high-water mark of the frame SUB, messages"
    )
    sndhwm: int = Field(
        default=100_000, ge=1, description="Send high-water mark of the publish PUB, messages"
    )
    max_message_bytes: int = Field(
        default=64 << 20,
        ge=1 << 16,
        description=(
            "Largest frame message the SUB takes, bytes (ZMQ_MAXMSGSIZE; a larger one drops "
            "the sender's connection, which then reconnects); 64 MiB is twice a 2048 x 2048 "
            "<f8 frame"
        ),
    )

    _frames = field_validator("frames", "publish", "control")(check_endpoint)


class MetricsConfig(BaseModel):
    """Prometheus HTTP endpoint."""

    model_config = _SECTION

    enabled: bool = Field(default=True, description="Serve /metrics over HTTP")
    host: str = Field(default="127.0.0.1", description="Address the metrics server binds")
    port: int = Field(default=9108, ge=0, le=65535, description="TCP port (0: any free port)")


class ModelConfig(BaseModel):
    """The ONNX focus estimator and how it is run."""

    model_config = _SECTION

    path: Path = Field(default_factory=default_model_path, description="ONNX model file")
    sha256: str | None = Field(
        default=None,
        pattern="^[0-9a-f]{64}$",
        description="Pinned sha256 (64 lower-case hex digits) of the model file; unset: no pin",
    )
    accept_bands: tuple[str, ...] | None = Field(
        default=None, description="Bands accepted for estimation; unset: the model's band"
    )
    pixscale_rtol: float = Field(
        default=0.10, ge=0.0, lt=1.0, description="Allowed relative pixel-scale mismatch"
    )
    resample: bool = Field(
        default=False,
        description=(
            "Rebin frames of another band or pixel scale to the model's sampling and convert "
            "its focus to the frame's band (replaces pixscale_rtol; widen accept_bands too)"
        ),
    )
    intra_op_threads: int = Field(default=1, ge=0, description="onnxruntime intra-op threads")
    inter_op_threads: int = Field(default=1, ge=0, description="onnxruntime inter-op threads")
    warmup_runs: int = Field(default=5, ge=0, description="Inference runs before READY")
    max_batch: int = Field(
        default=32, ge=1, le=4096, description="Most frames drained and run in one session call"
    )
    pipeline: bool = Field(
        default=True,
        description=(
            "Run the model in a worker thread, overlapping the next batch's decoding and "
            "the last batch's publishing (false: everything in the main thread)"
        ),
    )

    @field_validator("accept_bands")
    @classmethod
    def _bands(cls, value: tuple[str, ...] | None) -> tuple[str, ...] | None:
        if value is None:
            return None
        if not value:
            raise ValueError("accept_bands must name at least one band (or be left unset)")
        bad = [b for b in value if b not in BANDS]
        if bad:
            raise ValueError(f"unknown band(s) {bad}; choose from {sorted(BANDS)}")
        return value


class BackgroundConfig(BaseModel):
    """Master background and bad-pixel mask loaded at start."""

    model_config = _SECTION

    file: Path | None = Field(
        default=None,
        description="FITS file of background frames (docs/fits-layout.md); unset: none",
    )
    bad_pixel_mask: Path | None = Field(
        default=None, description="FITS image, nonzero = bad pixel; unset: no mask"
    )


class ChecksConfig(BaseModel):
    """Per-frame checks before estimation (``service.frames``)."""

    model_config = _SECTION

    saturation_adu: float = Field(
        default=DEFAULT_SATURATION_ADU,
        gt=0,
        description="A raw pixel at or above this level: saturated, ADU",
    )
    min_flux_adu: float = Field(
        default=100.0, ge=0, description="Least background-subtracted window sum, ADU"
    )
    max_frame_px: int = Field(
        default=1024,
        ge=1,
        le=16384,
        description=(
            "Largest frame side, pixels: a larger frame is rejected (shape) before any pixel "
            "work, so that a batch of them cannot hold the daemon past its watchdog"
        ),
    )


class LoopConfig(BaseModel):
    """The focus integrator and its guards (``service.loop``)."""

    model_config = _SECTION

    gain: float = Field(
        default=0.3, gt=GAIN_MIN, le=GAIN_MAX, description="Integrator gain, 0 < g <= 1"
    )
    frames_per_update: int = Field(
        default=30,
        ge=MIN_FRAMES_PER_UPDATE,
        le=MAX_FRAMES_PER_UPDATE,
        description="Accepted frames per loop update",
    )
    step_limit_nm: float = Field(
        default=100.0, gt=0, description="Largest offset change per update, nm RMS"
    )
    offset_limit_nm: float = Field(
        default=1100.0,
        gt=0,
        le=MAX_OFFSET_LIMIT_NM,
        description=(
            "Largest absolute accumulated offset, nm RMS (at most 20000: a sodium layer "
            "between 64 and 154 km)"
        ),
    )
    min_valid_fraction: float = Field(
        default=0.5,
        gt=0.0,
        le=1.0,
        description="Least fraction of object frames in a window that must be accepted",
    )
    stale_after_s: float = Field(
        default=5.0, gt=0, description="No frame for this long: automatic hold (stale), s"
    )
    clip_sigma: float = Field(default=3.0, gt=0, description="Sigma-clipping threshold, sigma")
    clip_iters: int = Field(default=5, ge=0, description="Sigma-clipping iterations")
    initial_state: InitialState = Field(
        default=InitialState.OPEN, description="State at start when none is restored"
    )


class StateConfig(BaseModel):
    """Persisted loop state (offset, state) across restarts."""

    model_config = _SECTION

    path: Path | None = Field(
        default=None, description="JSON state file, written atomically; unset: not persisted"
    )
    min_interval_s: float = Field(
        default=0.02,
        ge=0.0,
        le=10.0,
        description=(
            "Least time between two writes of the state file, s (newer states supersede "
            "waiting ones; shutdown writes at once)"
        ),
    )


class LoggingConfig(BaseModel):
    """Structured JSON logs on stdout."""

    model_config = _SECTION

    level: LogLevel = Field(default=LogLevel.INFO, description="Least level logged")
    rejection_summary_s: float = Field(
        default=10.0, gt=0, description="Interval of the rejection-summary event, s"
    )


class RuntimeConfig(BaseModel):
    """Main-loop timing."""

    model_config = _SECTION

    poll_interval_s: float = Field(
        default=0.05, gt=0, le=1.0, description="Longest wait of the socket poll, s"
    )
    background_timeout_s: float = Field(
        default=600.0, gt=0, description="A pending 'background' command gives up after this, s"
    )


class DaemonConfig(BaseSettings):
    """Everything ``focusloop serve`` needs; frozen and validated at start."""

    model_config = SettingsConfigDict(
        frozen=True,
        extra="forbid",
        env_prefix=ENV_PREFIX,
        env_nested_delimiter=ENV_NESTED_DELIMITER,
        case_sensitive=False,
    )

    endpoints: EndpointsConfig = Field(default_factory=EndpointsConfig)
    metrics: MetricsConfig = Field(default_factory=MetricsConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    background: BackgroundConfig = Field(default_factory=BackgroundConfig)
    checks: ChecksConfig = Field(default_factory=ChecksConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    state: StateConfig = Field(default_factory=StateConfig)
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # The environment overrides the file (the file arrives as init kwargs);
        # no .env or secrets directories: one file and the environment, nothing hidden.
        return (env_settings, init_settings)


_LOOPBACK_HOSTS: Final = frozenset({"localhost", "::1", "[::1]", "lo"})


def _is_loopback(host: str) -> bool:
    return host in _LOOPBACK_HOSTS or host.startswith("127.")


def config_warnings(
    cfg: DaemonConfig, *, model_band: str, valid_range_nm: tuple[float, float] | None = None
) -> list[str]:
    """What a valid configuration does that an operator may not have meant, one line each.

    ``model.accept_bands`` replaces the model's band rather than adding to it,
    so a list without it rejects the model's own frames (``band``); a bind
    beyond loopback exposes the unauthenticated control channel (which moves
    the telescope's focus), the estimates or the metrics to the network; and
    a model whose ``valid_range_nm`` does not cover the sodium range has its
    estimates clipped short of it (:func:`service.guard.narrow_range_warning`).
    ``check-config`` prints these and ``serve`` logs them (``config_warning``).
    """
    out: list[str] = []
    narrow = None if valid_range_nm is None else narrow_range_warning(valid_range_nm)
    if narrow is not None:
        out.append(f"model.path: {narrow}")
    elif valid_range_nm is not None and cfg.model.resample:
        # frames of another band are read in their band's nm (focus_scale = the ratio
        # of the band centres): a K model's range is narrower in H frames' nm
        lo, hi = valid_range_nm
        for band in sorted(set(cfg.model.accept_bands or ()) - {model_band}):
            scale = band_centre_m(band) / band_centre_m(model_band)
            narrow = narrow_range_warning((lo * scale, hi * scale))
            if narrow is not None:
                out.append(f"model.resample: for {band} frames, {narrow} (in {band}'s nm)")
    bands = cfg.model.accept_bands
    if bands and model_band not in bands:
        out.append(
            f"model.accept_bands {list(bands)} leaves out the model's own band {model_band}: "
            "its frames will be rejected (band); the list replaces the model's band"
        )
    for key, endpoint, who in (
        ("endpoints.control", cfg.endpoints.control, "command the loop"),
        ("endpoints.publish", cfg.endpoints.publish, "read the estimates and offsets"),
    ):
        if endpoint.startswith("tcp://"):
            host = endpoint.removeprefix("tcp://").rpartition(":")[0]
            if not _is_loopback(host):
                out.append(f"{key} {endpoint} is not loopback: anyone who reaches it can {who}")
    if cfg.metrics.enabled and not _is_loopback(cfg.metrics.host):
        out.append(
            f"metrics.host {cfg.metrics.host} is not loopback: anyone who reaches it can read "
            "the metrics"
        )
    return out


def _resolve_paths(values: dict[str, Any], base: Path) -> dict[str, Any]:
    """Make relative file paths in the TOML relative to the file's directory."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in values.items()}
    for section, key in (
        ("model", "path"),
        ("background", "file"),
        ("background", "bad_pixel_mask"),
        ("state", "path"),
    ):
        sec = out.get(section)
        if isinstance(sec, dict) and isinstance(sec.get(key), str):
            p = Path(sec[key]).expanduser()
            sec[key] = str(p if p.is_absolute() else base / p)
    return out


def env_names() -> frozenset[str]:
    """Upper-case names of the environment variables that set a config section or key."""
    names: set[str] = set()
    for section, info in DaemonConfig.model_fields.items():
        names.add(f"{ENV_PREFIX}{section}".upper())
        model = info.annotation
        if isinstance(model, type) and issubclass(model, BaseModel):
            names.update(
                f"{ENV_PREFIX}{section}{ENV_NESTED_DELIMITER}{key}".upper()
                for key in model.model_fields
            )
    return frozenset(names)


def check_environment(environ: Mapping[str, str]) -> None:
    """Refuse a ``FOCUSLOOP_*`` variable that names no config key.

    pydantic-settings ignores such variables, so a typo (``FOCUSLOOP_LOOPS__GAIN``,
    one underscore in ``FOCUSLOOP_LOOP_GAIN``) would leave the setting at its
    file value without a word, while the same typo in the file is an error.

    Raises
    ------
    ConfigError
        One line naming the first unknown variable, with the closest valid name.
    """
    known = env_names()
    for name in sorted(environ):
        upper = name.upper()  # the settings are read case-insensitively
        if not upper.startswith(ENV_PREFIX) or upper in known or upper in ENV_OTHER_USES:
            continue
        close = difflib.get_close_matches(upper, sorted(known), n=1, cutoff=0.85)
        hint = (
            f"did you mean {close[0]}?"
            if close
            else f"use {ENV_PREFIX}<SECTION>{ENV_NESTED_DELIMITER}<KEY>"
        )
        raise ConfigError(f"environment variable {name}: names no config key ({hint})")


def _one_line(exc: ValidationError, environ: Mapping[str, str]) -> str:
    first = exc.errors()[0]
    loc = ".".join(str(p) for p in first["loc"]) or "config"
    msg = str(first["msg"]).replace("\n", " ").removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    # a value set by the environment (a systemd drop-in, say) is not in the file:
    # name the variable, where the operator must look
    parts = [str(p) for p in first["loc"][:2]]
    var = ENV_PREFIX + ENV_NESTED_DELIMITER.join(p.upper() for p in parts)
    from_env = len(parts) == 2 and var in environ
    source = f" (set by the environment variable {var})" if from_env else ""
    if source and first["type"] in ("tuple_type", "list_type"):
        source += ', a JSON list such as \'["H", "K"]\''
    more = len(exc.errors()) - 1
    return f"{loc}: {msg}{source}" + (f" (and {more} more error(s))" if more else "")


def load_config(path: str | os.PathLike[str] | None) -> DaemonConfig:
    """Read, merge (file, then environment) and validate the configuration.

    Parameters
    ----------
    path
        TOML file; ``None`` uses the defaults and the environment only.
        Relative file paths inside it are relative to its directory.

    Raises
    ------
    ConfigError
        One line naming the file, the first invalid key or an environment
        variable that names no key (:func:`check_environment`).
    """
    values: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            with p.open("rb") as f:
                values = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"config file {p} does not exist") from None
        except OSError as exc:
            raise ConfigError(f"config file {p}: cannot read ({exc.strerror})") from None
        except UnicodeDecodeError:
            # tomllib decodes before parsing: a binary file (e.g. a FITS file) ends here
            raise ConfigError(f"config file {p}: not a UTF-8 TOML file") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {p}: not valid TOML ({exc})") from None
        values = _resolve_paths(values, p.resolve().parent)
    check_environment(os.environ)
    try:
        return DaemonConfig(**values)
    except ValidationError as exc:
        raise ConfigError(_one_line(exc, os.environ)) from None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str | Path):
        return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def render_toml(sections: Mapping[str, Mapping[str, Any]]) -> str:
    """A configuration file's text from ``{section: {key: value}}``, for :func:`load_config`.

    Values may be str, Path, bool, int, float, or lists of those. Used by the
    tools that start a daemon (the demo, the benchmark) and by the tests.
    """
    lines: list[str] = []
    for name, sec in sections.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in sec.items()]
        lines.append("")
    return "\n".join(lines)
