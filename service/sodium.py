"""Sodium-layer altitude <-> focus (Noll Z4, nm RMS), from conventions.md.

a4 [nm] = 1e9 * D^2 / (16 sqrt 3) * (1/h - 1/h0), h and h0 in metres.
A lower sodium layer (h < h0) gives positive focus.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
import numpy.typing as npt

KECK_DIAMETER_M: Final = 10.949
SODIUM_REFERENCE_M: Final = 90_000.0
SODIUM_MIN_M: Final = 88_000.0
SODIUM_MAX_M: Final = 92_000.0


def _coefficient_nm_m(diameter_m: float) -> float:
    # 1e9 converts the OPD coefficient from metres to nm at the boundary.
    return 1e9 * diameter_m**2 / (16.0 * math.sqrt(3.0))


def sodium_focus_nm(
    altitude_m: float | npt.NDArray[np.float64],
    *,
    reference_m: float = SODIUM_REFERENCE_M,
    diameter_m: float = KECK_DIAMETER_M,
) -> npt.NDArray[np.float64]:
    """Focus (nm RMS, Noll Z4) seen for a sodium layer at ``altitude_m``."""
    h = np.asarray(altitude_m, dtype=np.float64)
    return _coefficient_nm_m(diameter_m) * (1.0 / h - 1.0 / reference_m)


def sodium_altitude_m(
    focus_nm: float | npt.NDArray[np.float64],
    *,
    reference_m: float = SODIUM_REFERENCE_M,
    diameter_m: float = KECK_DIAMETER_M,
) -> npt.NDArray[np.float64]:
    """Inverse of :func:`sodium_focus_nm`: the altitude (m) giving ``focus_nm``."""
    a = np.asarray(focus_nm, dtype=np.float64)
    return 1.0 / (a / _coefficient_nm_m(diameter_m) + 1.0 / reference_m)


def focus_range_nm(
    altitude_range_m: tuple[float, float], *, reference_m: float = SODIUM_REFERENCE_M
) -> tuple[float, float]:
    """The focus interval (nm RMS, low to high) of a layer between two altitudes (m).

    The higher altitude gives the lower focus: 88-92 km is about -1045..+1092 nm.
    """
    lo_m, hi_m = sorted(altitude_range_m)
    return (
        float(sodium_focus_nm(hi_m, reference_m=reference_m)),
        float(sodium_focus_nm(lo_m, reference_m=reference_m)),
    )


def sodium_change_km(focus_nm: float, *, reference_m: float = SODIUM_REFERENCE_M) -> float:
    """Sodium-altitude change (km, relative to the reference) equivalent to ``focus_nm``."""
    # metres -> km at the message boundary
    return float(sodium_altitude_m(focus_nm, reference_m=reference_m) - reference_m) / 1e3
