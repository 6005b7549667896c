"""The range guard: estimates outside the model's valid range are clipped.

Outside ``valid_range_nm`` the model's mean response is no longer monotonic
(model metadata), so a larger raw output does not mean a larger focus error;
the clipped value still points the loop the right way without overshooting.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from service.sodium import SODIUM_MAX_M, SODIUM_MIN_M, focus_range_nm


def range_guard(
    raw_nm: npt.NDArray[np.float64], valid_range_nm: tuple[float, float]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Clip estimates to the valid range.

    Parameters
    ----------
    raw_nm
        Raw estimator outputs, nm RMS.
    valid_range_nm
        ``(lo, hi)`` from the model's metadata, nm RMS.

    Returns
    -------
    clipped_nm, was_clipped
        The guarded estimates (nm RMS) and a mask of those that were clipped.
    """
    lo, hi = valid_range_nm
    raw = np.asarray(raw_nm, dtype=np.float64)
    clipped = np.clip(raw, lo, hi)
    # comparisons, not clipped != raw: a NaN (which the daemon rejects before the
    # guard) must not count as clipped
    return clipped, (raw < lo) | (raw > hi)


def narrow_range_warning(valid_range_nm: tuple[float, float]) -> str | None:
    """A one-line warning when a valid range (nm RMS) does not cover the sodium range's focus.

    The guard clips every estimate to the valid range, so a model that is
    monotonic only over a narrower interval (one trained too briefly, or a
    range given by hand) cannot report the sodium drift it exists to measure.
    None when it covers -1045..+1092 nm.
    """
    lo, hi = valid_range_nm
    s_lo, s_hi = focus_range_nm((SODIUM_MIN_M, SODIUM_MAX_M))
    if lo <= s_lo and hi >= s_hi:
        return None
    # m -> km for the message; the higher layer gives the lower focus
    km = f"{SODIUM_MAX_M / 1e3:.0f}..{SODIUM_MIN_M / 1e3:.0f} km"
    return (
        f"the model's valid range {lo:g}..{hi:g} nm does not cover the sodium range's focus "
        f"({s_lo:.0f}..{s_hi:+.0f} nm, {km}): the range guard clips every estimate to it"
    )
