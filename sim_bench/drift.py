"""Slow drifts of the sodium layer, as focus seen by TRICK versus time.

The sodium layer's centroid altitude wanders by a few hundred metres over an
hour; through ``service.sodium`` that is a focus change of a few hundred nm
RMS (about 534 nm per km near 90 km). The live bench asks a drift model for
the sodium focus at each exposure. Four models:

- ``constant``: the layer sits at ``start_km``;
- ``ramp``: it moves linearly at ``rate_km_per_hour``;
- ``random-walk``: a Brownian walk of ``sigma_km_per_sqrt_hour``, drawn from
  an injected generator, optionally pulled back to ``start_km``;
- ``profile``: a recorded profile (CSV ``time_s,altitude_km`` or
  ``time_s,focus_nm``), linearly interpolated, held at its ends.

Time is the drift clock in seconds since the start; the live bench multiplies
the wall clock by its time compression before asking, so that a demo can show
an hour of drift in a minute.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from service.sodium import (
    SODIUM_MAX_M,
    SODIUM_MIN_M,
    focus_range_nm,
    sodium_altitude_m,
    sodium_focus_nm,
)
from sim_bench.units import M_PER_KM, S_PER_HOUR

# Where any drift keeps the layer, m: the 80-100 km that --drift-start-km
# allows. The random walk reflects at these limits and a ramp holds at them;
# a profile value outside them is a typing error (a profile in m, not km), and
# near 0 km the focus becomes infinite.
LAYER_MIN_M = 80.0 * M_PER_KM
LAYER_MAX_M = 100.0 * M_PER_KM
_LAYER_KM = (LAYER_MIN_M / M_PER_KM, LAYER_MAX_M / M_PER_KM)  # m -> km, for messages


class DriftKind(StrEnum):
    """The drift models."""

    CONSTANT = "constant"
    RAMP = "ramp"
    RANDOM_WALK = "random-walk"
    PROFILE = "profile"


class DriftConfig(BaseModel):
    """Configuration of a sodium drift model (altitudes in km, times in s/h)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    kind: DriftKind = DriftKind.RAMP
    start_km: float = Field(
        default=90.0,
        ge=_LAYER_KM[0],
        le=_LAYER_KM[1],
        description="Sodium altitude at t = 0, km",
    )
    rate_km_per_hour: float = Field(
        default=0.5, ge=-20.0, le=20.0, description="Ramp rate of the altitude, km per hour"
    )
    sigma_km_per_sqrt_hour: float = Field(
        default=0.5, ge=0.0, le=20.0, description="Random-walk diffusion, km per sqrt(hour)"
    )
    restore_hours: float | None = Field(
        default=None,
        gt=0.0,
        description="Random walk: time constant pulling back to start_km (None: free walk)",
    )
    step_s: float = Field(default=1.0, gt=0.0, description="Random-walk time step, s")
    profile: Path | None = Field(
        default=None, validate_default=True, description="CSV profile for kind 'profile'"
    )

    # a field's check, not the model's: the error names ``profile``, the value missing
    @field_validator("profile")
    @classmethod
    def _profile_for_its_kind(cls, value: Path | None, info: ValidationInfo) -> Path | None:
        if value is None and info.data.get("kind") is DriftKind.PROFILE:
            raise ValueError("drift kind 'profile' needs a profile CSV file")
        return value


class Drift(Protocol):
    """A drift model: sodium focus (nm RMS) at drift time ``t_s``."""

    def focus_nm(self, t_s: float) -> float: ...


@dataclass(frozen=True)
class ConstantDrift:
    """The layer stays at one altitude."""

    altitude_m: float

    def focus_nm(self, t_s: float) -> float:
        """Sodium focus, nm RMS, at drift time ``t_s`` (s): the same at every time."""
        return float(sodium_focus_nm(self.altitude_m))


@dataclass(frozen=True)
class RampDrift:
    """The altitude changes linearly with time, and holds at the layer's limits.

    Without the hold a long run at a high time compression would walk the
    layer out of the sky (and through 0 km, to an infinite focus).
    """

    start_m: float
    rate_m_per_s: float

    def focus_nm(self, t_s: float) -> float:
        """Sodium focus, nm RMS, at drift time ``t_s`` (s); the layer held at its limits."""
        h = min(max(self.start_m + self.rate_m_per_s * t_s, LAYER_MIN_M), LAYER_MAX_M)
        return float(sodium_focus_nm(h))


class RandomWalkDrift:
    """A Brownian (optionally Ornstein-Uhlenbeck) walk of the altitude.

    Steps of ``step_s`` are drawn lazily, so the walk is the same whatever
    the times asked for; between steps the altitude is interpolated.
    The altitude is confined to [80, 100] km by reflection so that a long
    demo cannot walk out of the physical range.
    """

    def __init__(
        self,
        *,
        start_m: float,
        sigma_m_per_sqrt_s: float,
        step_s: float,
        rng: np.random.Generator,
        restore_s: float | None = None,
    ) -> None:
        self._start_m = start_m
        self._sigma_step_m = sigma_m_per_sqrt_s * math.sqrt(step_s)
        self._step_s = step_s
        self._rng = rng
        self._restore = 0.0 if restore_s is None else step_s / restore_s
        self._alt_m: list[float] = [start_m]

    def _extend(self, n: int) -> None:
        lo_m, hi_m = LAYER_MIN_M, LAYER_MAX_M
        while len(self._alt_m) <= n:
            h = self._alt_m[-1]
            h += -self._restore * (h - self._start_m) + self._sigma_step_m * self._rng.normal()
            if h < lo_m:
                h = 2 * lo_m - h
            if h > hi_m:
                h = 2 * hi_m - h
            self._alt_m.append(h)

    def altitude_m(self, t_s: float) -> float:
        """Layer altitude, m, at drift time ``t_s`` (s), linear between the walk's steps."""
        u = max(t_s, 0.0) / self._step_s
        i = int(u)
        self._extend(i + 1)
        frac = u - i
        return (1 - frac) * self._alt_m[i] + frac * self._alt_m[i + 1]

    def focus_nm(self, t_s: float) -> float:
        """Sodium focus, nm RMS, at drift time ``t_s`` (s)."""
        return float(sodium_focus_nm(self.altitude_m(t_s)))


@dataclass(frozen=True)
class ProfileDrift:
    """A recorded profile of sodium focus, interpolated in time."""

    time_s: npt.NDArray[np.float64]
    focus_values_nm: npt.NDArray[np.float64]

    def __post_init__(self) -> None:
        if self.time_s.ndim != 1 or self.time_s.shape != self.focus_values_nm.shape:
            raise ValueError("profile time and focus must be 1-D arrays of equal length")
        if self.time_s.size < 1:
            raise ValueError("profile has no rows")
        # NaN compares false, so it would slip through the ordering check below
        if not (np.isfinite(self.time_s).all() and np.isfinite(self.focus_values_nm).all()):
            raise ValueError("profile times and focus values must be finite")
        if np.any(np.diff(self.time_s) <= 0):
            raise ValueError("profile time_s must be strictly increasing")

    def focus_nm(self, t_s: float) -> float:
        """Sodium focus, nm RMS, at ``t_s`` (s), interpolated; held beyond the profile's ends."""
        return float(np.interp(t_s, self.time_s, self.focus_values_nm))


def _cell(row: dict[str, str | None], column: str, where: str) -> float:
    """The finite number in ``column`` of ``row``; ValueError naming ``where`` otherwise."""
    text = row.get(column)
    if text is None or not text.strip():
        raise ValueError(f"{where}: {column} is empty")
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{where}: {column} {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{where}: {column} is {text.strip()}, must be finite")
    return value


def _profile_row(
    row: dict[str, str | None], where: str, *, in_focus: bool, previous_t: float | None
) -> tuple[float, float]:
    """``(time_s, focus_nm)`` of one checked profile row."""
    t = _cell(row, "time_s", where)
    if previous_t is not None and t <= previous_t:
        raise ValueError(
            f"{where}: time_s {t:g} is not after {previous_t:g} (times must be strictly increasing)"
        )
    if in_focus:
        focus = _cell(row, "focus_nm", where)
        lo_nm, hi_nm = focus_range_nm((LAYER_MIN_M, LAYER_MAX_M))
        if not lo_nm <= focus <= hi_nm:
            raise ValueError(
                f"{where}: focus_nm {focus:g} is outside {lo_nm:.0f}..{hi_nm:.0f} nm "
                f"(the {_LAYER_KM[0]:g}-{_LAYER_KM[1]:g} km layer)"
            )
        return t, focus
    alt_km = _cell(row, "altitude_km", where)
    if not LAYER_MIN_M <= alt_km * M_PER_KM <= LAYER_MAX_M:  # km -> m at the file boundary
        lo_km, hi_km = _LAYER_KM
        raise ValueError(f"{where}: altitude_km {alt_km:g} is outside {lo_km:g}..{hi_km:g} km")
    return t, float(sodium_focus_nm(alt_km * M_PER_KM))


def read_profile(path: Path) -> ProfileDrift:
    """Read a CSV profile with columns ``time_s`` and ``altitude_km`` or ``focus_nm``.

    Every row is checked here, not when the bench reaches it: times finite and
    strictly increasing, altitudes finite within 80-100 km (focus values within
    the focus of that range).

    Raises
    ------
    ValueError
        One line naming the file, and the row (data rows count from 1; the
        file line is given too) and column at fault.
    """
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            names = [n.strip() for n in (reader.fieldnames or [])]
            if "time_s" not in names or not ({"altitude_km", "focus_nm"} & set(names)):
                raise ValueError(
                    f"profile {path}: needs columns time_s and altitude_km or focus_nm, got {names}"
                )
            in_focus = "focus_nm" in names
            times: list[float] = []
            focus: list[float] = []
            for i, raw in enumerate(reader, start=1):
                row = {k.strip(): v for k, v in raw.items() if k is not None}
                where = f"profile {path}, row {i} (line {reader.line_num})"
                t, value = _profile_row(
                    row, where, in_focus=in_focus, previous_t=times[-1] if times else None
                )
                times.append(t)
                focus.append(value)
    except OSError as exc:
        raise ValueError(f"profile {path}: cannot read ({exc.strerror})") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"profile {path}: not a CSV text file ({exc})") from None
    if not times:
        raise ValueError(f"profile {path}: has a header but no rows")
    return ProfileDrift(time_s=np.array(times), focus_values_nm=np.array(focus))


def make_drift(config: DriftConfig, *, rng: np.random.Generator) -> Drift:
    """Build the drift model a configuration names."""
    # km -> m, and km/h, km/sqrt(h), h -> m/s, m/sqrt(s), s: SI inside the models
    start_m = config.start_km * M_PER_KM
    if config.kind is DriftKind.CONSTANT:
        return ConstantDrift(altitude_m=start_m)
    if config.kind is DriftKind.RAMP:
        return RampDrift(
            start_m=start_m, rate_m_per_s=config.rate_km_per_hour * M_PER_KM / S_PER_HOUR
        )
    if config.kind is DriftKind.RANDOM_WALK:
        return RandomWalkDrift(
            start_m=start_m,
            sigma_m_per_sqrt_s=config.sigma_km_per_sqrt_hour * M_PER_KM / math.sqrt(S_PER_HOUR),
            step_s=config.step_s,
            rng=rng,
            restore_s=None if config.restore_hours is None else config.restore_hours * S_PER_HOUR,
        )
    assert config.profile is not None  # checked by the validator
    return read_profile(config.profile)


def in_sodium_range(focus_nm: float) -> bool:
    """Whether a focus corresponds to an altitude inside the 88-92 km training range."""
    h = float(sodium_altitude_m(focus_nm))
    return SODIUM_MIN_M <= h <= SODIUM_MAX_M
