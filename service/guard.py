"""The range guard: estimates outside the model's valid range are clipped.

Outside ``valid_range_nm`` the model's mean response is no longer monotonic
(model metadata), so a larger raw output does not mean a larger focus error;
the clipped value still points the loop the right way without overshooting.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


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
