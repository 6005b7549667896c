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
from pydantic import BaseModel, ConfigDict, Field, model_validator

from service.sodium import SODIUM_MAX_M, SODIUM_MIN_M, sodium_altitude_m, sodium_focus_nm

_S_PER_HOUR = 3600.0
_M_PER_KM = 1e3


class DriftKind(StrEnum):
    """The drift models."""

    CONSTANT = "constant"
    RAMP = "ramp"
    RANDOM_WALK = "random-walk"
    PROFILE = "profile"


class DriftConfig(BaseModel):
    """Configuration of a sodium drift model (altitudes in km, times in s/h)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: DriftKind = DriftKind.RAMP
    start_km: float = Field(
        default=90.0, ge=80.0, le=100.0, description="Sodium altitude at t = 0, km"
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
    profile: Path | None = Field(default=None, description="CSV profile for kind 'profile'")

    @model_validator(mode="after")
    def _check(self) -> DriftConfig:
        if self.kind is DriftKind.PROFILE and self.profile is None:
            raise ValueError("drift kind 'profile' needs a profile CSV file")
        return self


class Drift(Protocol):
    """A drift model: sodium focus (nm RMS) at drift time ``t_s``."""

    def focus_nm(self, t_s: float) -> float: ...


@dataclass(frozen=True)
class ConstantDrift:
    """The layer stays at one altitude."""

    altitude_m: float

    def focus_nm(self, t_s: float) -> float:
        return float(sodium_focus_nm(self.altitude_m))


@dataclass(frozen=True)
class RampDrift:
    """The altitude changes linearly with time."""

    start_m: float
    rate_m_per_s: float

    def focus_nm(self, t_s: float) -> float:
        return float(sodium_focus_nm(self.start_m + self.rate_m_per_s * t_s))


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
        lo_m, hi_m = 80.0 * _M_PER_KM, 100.0 * _M_PER_KM
        while len(self._alt_m) <= n:
            h = self._alt_m[-1]
            h += -self._restore * (h - self._start_m) + self._sigma_step_m * self._rng.normal()
            if h < lo_m:
                h = 2 * lo_m - h
            if h > hi_m:
                h = 2 * hi_m - h
            self._alt_m.append(h)

    def altitude_m(self, t_s: float) -> float:
        u = max(t_s, 0.0) / self._step_s
        i = int(u)
        self._extend(i + 1)
        frac = u - i
        return (1 - frac) * self._alt_m[i] + frac * self._alt_m[i + 1]

    def focus_nm(self, t_s: float) -> float:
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
        if np.any(np.diff(self.time_s) <= 0):
            raise ValueError("profile time_s must be strictly increasing")

    def focus_nm(self, t_s: float) -> float:
        return float(np.interp(t_s, self.time_s, self.focus_values_nm))


def read_profile(path: Path) -> ProfileDrift:
    """Read a CSV profile with columns ``time_s`` and ``altitude_km`` or ``focus_nm``.

    Raises ``ValueError`` with one line naming the problem.
    """
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            names = [n.strip() for n in (reader.fieldnames or [])]
            if "time_s" not in names or not ({"altitude_km", "focus_nm"} & set(names)):
                raise ValueError(
                    f"profile {path}: needs columns time_s and altitude_km or focus_nm, got {names}"
                )
            rows = [{k.strip(): v for k, v in row.items() if k is not None} for row in reader]
    except OSError as exc:
        raise ValueError(f"profile {path}: cannot read ({exc.strerror})") from None
    try:
        t = np.array([float(r["time_s"]) for r in rows])
        if "focus_nm" in names:
            focus = np.array([float(r["focus_nm"]) for r in rows])
        else:
            # km -> m at the file boundary
            alt_m = np.array([float(r["altitude_km"]) * _M_PER_KM for r in rows])
            focus = sodium_focus_nm(alt_m)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"profile {path}: bad number ({exc})") from None
    return ProfileDrift(time_s=t, focus_values_nm=np.asarray(focus, dtype=np.float64))


def make_drift(config: DriftConfig, *, rng: np.random.Generator) -> Drift:
    """Build the drift model a configuration names."""
    start_m = config.start_km * _M_PER_KM
    if config.kind is DriftKind.CONSTANT:
        return ConstantDrift(altitude_m=start_m)
    if config.kind is DriftKind.RAMP:
        return RampDrift(
            start_m=start_m, rate_m_per_s=config.rate_km_per_hour * _M_PER_KM / _S_PER_HOUR
        )
    if config.kind is DriftKind.RANDOM_WALK:
        return RandomWalkDrift(
            start_m=start_m,
            sigma_m_per_sqrt_s=config.sigma_km_per_sqrt_hour * _M_PER_KM / math.sqrt(_S_PER_HOUR),
            step_s=config.step_s,
            rng=rng,
            restore_s=None if config.restore_hours is None else config.restore_hours * _S_PER_HOUR,
        )
    assert config.profile is not None  # checked by the validator
    return read_profile(config.profile)


def in_sodium_range(focus_nm: float) -> bool:
    """Whether a focus corresponds to an altitude inside the 88-92 km training range."""
    h = float(sodium_altitude_m(focus_nm))
    return SODIUM_MIN_M <= h <= SODIUM_MAX_M
