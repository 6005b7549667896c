"""Scores of a focus estimator, as in the paper's Table 4.

Pure functions on arrays of true and predicted focus (nm RMS). "Mean
removed" scores subtract the mean prediction error first, as the paper does
for the on-bench ramps (an uncalibrated focus offset between TRICK and the
bench's own wavefront sensor).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from service.steps import STEP_DECIMALS

Array = npt.ArrayLike


def _pair(true_nm: Array, pred_nm: Array) -> tuple[npt.NDArray[np.float64], ...]:
    t = np.asarray(true_nm, dtype=np.float64).ravel()
    p = np.asarray(pred_nm, dtype=np.float64).ravel()
    if t.shape != p.shape or t.size == 0:
        raise ValueError(f"true and predicted must be equal, non-empty: {t.shape} vs {p.shape}")
    return t, p


def rmse(true_nm: Array, pred_nm: Array) -> float:
    """Root-mean-square error, nm."""
    t, p = _pair(true_nm, pred_nm)
    return float(np.sqrt(np.mean((p - t) ** 2)))


def bias(true_nm: Array, pred_nm: Array) -> float:
    """Mean of prediction - truth, nm."""
    t, p = _pair(true_nm, pred_nm)
    return float(np.mean(p - t))


def r2(true_nm: Array, pred_nm: Array) -> float:
    """Coefficient of determination 1 - SS_res / SS_tot (NaN for constant truth)."""
    t, p = _pair(true_nm, pred_nm)
    ss_tot = float(np.sum((t - t.mean()) ** 2))
    if ss_tot == 0.0:
        return float("nan")
    return 1.0 - float(np.sum((p - t) ** 2)) / ss_tot


def slope(true_nm: Array, pred_nm: Array) -> float:
    """Least-squares slope of prediction against truth (1 is ideal)."""
    t, p = _pair(true_nm, pred_nm)
    var = float(np.sum((t - t.mean()) ** 2))
    if var == 0.0:
        return float("nan")
    return float(np.sum((t - t.mean()) * (p - p.mean())) / var)


def remove_mean(true_nm: Array, pred_nm: Array) -> npt.NDArray[np.float64]:
    """Predictions with the mean error removed (their mean becomes the truth's)."""
    t, p = _pair(true_nm, pred_nm)
    return p - p.mean() + t.mean()


# A "gross" error: a quarter of the sodium half-range; such estimates are
# usually a sign confusion of a faint, strongly defocused PSF.
GROSS_ERROR_NM = 250.0


def gross_error_fraction(true_nm: Array, pred_nm: Array, limit_nm: float = GROSS_ERROR_NM) -> float:
    """Fraction of estimates off by more than ``limit_nm``."""
    t, p = _pair(true_nm, pred_nm)
    return float(np.mean(np.abs(p - t) > limit_nm))


# Beyond this |true focus| (nm RMS) a faint star's PSF is strongly defocused,
# and an estimate of the wrong sign is the typical gross error.
SIGN_ERROR_BEYOND_NM: Final = 700.0


def sign_error_fraction(
    true_nm: Array, pred_nm: Array, beyond_nm: float = SIGN_ERROR_BEYOND_NM
) -> float:
    """Fraction of the estimates of ``|true focus| > beyond_nm`` whose sign is wrong.

    NaN where no true focus lies beyond ``beyond_nm`` (nm RMS).
    """
    t, p = _pair(true_nm, pred_nm)
    far = np.abs(t) > beyond_nm
    if not far.any():
        return float("nan")
    return float(np.mean(np.sign(p[far]) != np.sign(t[far])))


@dataclass(frozen=True)
class Scores:
    """R^2, RMSE (nm), bias (nm) and slope, raw and mean-removed; robust extras."""

    n: int
    r2: float
    rmse_nm: float
    bias_nm: float
    slope: float
    r2_mean_removed: float
    rmse_mean_removed_nm: float
    median_abs_error_nm: float
    gross_error_fraction: float

    def as_dict(self) -> dict[str, float | int]:
        """The scores by name, for JSON: ``n`` stays an int, the rest are floats."""
        return {k: v if k == "n" else float(v) for k, v in asdict(self).items()}


def score(true_nm: Array, pred_nm: Array) -> Scores:
    """All scores of one evaluation."""
    t, p = _pair(true_nm, pred_nm)
    pm = remove_mean(t, p)
    return Scores(
        n=int(t.size),
        r2=r2(t, p),
        rmse_nm=rmse(t, p),
        bias_nm=bias(t, p),
        slope=slope(t, p),
        r2_mean_removed=r2(t, pm),
        rmse_mean_removed_nm=rmse(t, pm),
        median_abs_error_nm=float(np.median(np.abs(p - t))),
        gross_error_fraction=gross_error_fraction(t, p),
    )


def step_means(
    true_nm: Array, pred_nm: Array
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Distinct true focus steps (sorted) and the mean prediction at each.

    The steps are the true focus rounded to 1e-3 nm
    (:data:`service.steps.STEP_DECIMALS`, the rounding that groups a ramp's
    frames into steps), so that labels a float rounding apart (a ramp's shots,
    averaged steps) count as one step; export's valid range and evaluate's
    monotonic range group them the same way.
    """
    steps, means, _ = step_stats(true_nm, pred_nm)
    return steps, means


# A ramp step counts as a rise of the mean response only when it exceeds this many
# standard errors of the difference of the two steps' means: a rise lost in the
# shots' noise does not show that the response still increases.
RISE_SIGMA: Final = 2.0


def step_stats(
    true_nm: Array, pred_nm: Array
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """:func:`step_means`' steps and means, and the standard error of each mean (0: one shot)."""
    t, p = _pair(true_nm, pred_nm)
    steps, inverse = np.unique(np.round(t, STEP_DECIMALS), return_inverse=True)
    counts = np.bincount(inverse).astype(np.float64)
    means = np.bincount(inverse, weights=p) / counts
    ss = np.bincount(inverse, weights=(p - means[inverse]) ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        var = np.where(counts > 1, ss / (counts - 1), 0.0)
    return steps, means, np.sqrt(var / counts)


class NotMonotonicError(ValueError):
    """The response does not rise beyond its noise at 0 itself: the model has no valid range."""


def monotonic_range(
    steps_nm: Array, mean_pred_nm: Array, sem_nm: Array | None = None
) -> tuple[float, float]:
    """Largest interval of steps containing 0 over which the response rises beyond its noise.

    Parameters
    ----------
    steps_nm
        Sorted, distinct true focus of each ramp step, nm; must bracket 0.
    mean_pred_nm
        Mean prediction at each step, nm.
    sem_nm
        Standard error of each step's mean, nm (:func:`step_stats`).
        With it, a step rises only where the difference of the means exceeds
        :data:`RISE_SIGMA` times its standard error; without it (or with
        zeros: one shot per step), any positive difference counts.

    Returns
    -------
    ``(lo, hi)``: the first and last steps of the interval, nm. An end that is
    the ramp's own first or last step says only that the response still
    rose there.

    Raises
    ------
    NotMonotonicError
        Where the response does not rise across 0 (a model, not a ramp, at fault).
    ValueError
        For steps that are not a ramp bracketing 0.
    """
    s = np.asarray(steps_nm, dtype=np.float64)
    m = np.asarray(mean_pred_nm, dtype=np.float64)
    if s.shape != m.shape or s.size < 2:
        raise ValueError("steps and mean predictions must be equal arrays of >= 2 steps")
    se = np.zeros_like(m) if sem_nm is None else np.asarray(sem_nm, dtype=np.float64)
    if se.shape != m.shape:
        raise ValueError("sem_nm must have one value per step")
    # rises[i]: the response rises from step i to step i + 1
    rises = np.diff(m) > RISE_SIGMA * np.hypot(se[:-1], se[1:])
    if np.any(np.diff(s) <= 0):
        raise ValueError("steps must be sorted and distinct")
    if not s[0] <= 0.0 <= s[-1]:
        raise ValueError(f"the ramp {s[0]:.0f}..{s[-1]:.0f} nm does not contain 0")
    # Start from the segment that contains 0 (the step at or just below 0).
    i0 = int(np.searchsorted(s, 0.0, side="right")) - 1
    i0 = min(max(i0, 0), s.size - 2)
    if s[i0] == 0.0 and i0 > 0 and not rises[i0] and rises[i0 - 1]:
        # 0 is a step: the segment that ends there contains 0 as well
        i0 -= 1
    if not rises[i0]:
        raise NotMonotonicError(
            f"the mean response does not increase between {s[i0]:.0f} and {s[i0 + 1]:.0f} nm"
        )
    lo, hi = i0, i0 + 1
    while lo > 0 and rises[lo - 1]:
        lo -= 1
    while hi < s.size - 1 and rises[hi]:
        hi += 1
    return float(s[lo]), float(s[hi])


# Limits on a bins-head model's own spread (``focus_sd_nm``) at which
# ``evaluate`` scores the frames it would keep.
SPREAD_LIMITS_NM: Final = (50.0, 100.0, 150.0, 200.0, 300.0, 400.0)


@dataclass(frozen=True)
class SpreadCut:
    """The frames whose estimated spread is below a limit, and their scores.

    ``kept_scores`` is None where no frame is kept.
    """

    max_spread_nm: float
    kept_fraction: float
    kept_scores: Scores | None

    def as_dict(self) -> dict[str, Any]:
        """The cut for JSON: its limit, the fraction kept and their scores (None: none kept)."""
        scores = self.kept_scores.as_dict() if self.kept_scores is not None else None
        return {
            "max_spread_nm": self.max_spread_nm,
            "kept_fraction": self.kept_fraction,
            "kept_scores": scores,
        }


def spread_cuts(
    true_nm: Array, pred_nm: Array, spread_nm: Array, limits_nm: Sequence[float] = SPREAD_LIMITS_NM
) -> list[SpreadCut]:
    """Score the estimates whose own spread (nm RMS) is below each limit (nm RMS).

    A model that reports its uncertainty lets a user drop the frames it
    cannot read; this says what is kept, and how good that is.
    """
    t, p = _pair(true_nm, pred_nm)
    sd = np.asarray(spread_nm, dtype=np.float64).ravel()
    if sd.shape != t.shape:
        raise ValueError(f"spread has {sd.size} values for {t.size} estimates")
    cuts = []
    for limit in limits_nm:
        keep = sd < limit
        kept = score(t[keep], p[keep]) if keep.any() else None
        cuts.append(SpreadCut(float(limit), float(keep.mean()) if t.size else 0.0, kept))
    return cuts
