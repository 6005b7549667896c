"""Paired comparison of two models scored on the same exposures.

On a few thousand faint exposures the RMSE rests on a few dozen gross
errors, so two models' RMSEs can differ by 20 nm by chance (docs/results.md,
"S8: why 80 nm is out of reach"). Whether a candidate is better is a
question about the difference, and both models saw the same exposures, so
the bootstrap draws the exposures once for both models: the shared
difficulty of each frame cancels and the interval is that of the difference
itself, much narrower than two separate intervals would suggest.

:func:`paired_bootstrap` is the pure core (arrays in, a frozen result out);
:func:`load_predictions` reads what ``model-export evaluate`` wrote.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from model_export.metrics import Scores, score, sign_error_fraction
from model_export.report_json import PREDICTIONS_FILE
from service.clitools import error_line

# Resamples drawn at a time: (chunk, n) indices stay a few tens of MB at the
# 8,800 exposures of a test set.
_CHUNK: Final = 256


class ComparisonError(ValueError):
    """Predictions that cannot be compared (one line naming what is wrong)."""


@dataclass(frozen=True)
class Predictions:
    """One model's estimates of a data set, as ``evaluate`` saved them.

    Attributes
    ----------
    true_nm, pred_nm
        True and estimated focus of each exposure (or ramp step), nm RMS.
    keys
        ``(n, 2)`` data-set seed and simulation batch of each exposure, or
        None in a file from before ``evaluate`` saved them.
    source
        The file they were read from.
    """

    true_nm: npt.NDArray[np.float64]
    pred_nm: npt.NDArray[np.float64]
    keys: npt.NDArray[np.int64] | None
    source: Path


def load_predictions(path: str | os.PathLike[str]) -> Predictions:
    """Read ``predictions.npz`` from an ``evaluate`` report directory, or that file itself.

    Raises
    ------
    ComparisonError
        The file is missing, not an ``.npz`` archive, or lacks ``true_nm``
        and ``pred_nm`` of equal, non-empty, finite length.
    """
    p = Path(path)
    f = p / PREDICTIONS_FILE if p.is_dir() else p
    if not f.is_file():
        raise ComparisonError(f"{p}: no {PREDICTIONS_FILE} (write one with model-export evaluate)")
    try:
        # allow_pickle=False: an archive from elsewhere must not run code
        loaded = np.load(f, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise ValueError("a single array, not an archive of named arrays")
        with loaded as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except Exception as exc:  # numpy and zipfile raise several types for a bad file
        raise ComparisonError(f"{f}: not a readable .npz archive ({error_line(exc)})") from None
    missing = [k for k in ("true_nm", "pred_nm") if k not in arrays]
    if missing:
        raise ComparisonError(f"{f}: has no {' or '.join(missing)} (not written by evaluate?)")
    t = arrays["true_nm"].astype(np.float64).ravel()
    pred = arrays["pred_nm"].astype(np.float64).ravel()
    if t.size == 0 or t.shape != pred.shape:
        raise ComparisonError(f"{f}: true_nm ({t.size}) and pred_nm ({pred.size}) must be equal")
    if not (np.isfinite(t).all() and np.isfinite(pred).all()):
        raise ComparisonError(f"{f}: true_nm or pred_nm holds NaN or infinite values")
    keys = None
    if "seed" in arrays and "batch" in arrays:
        seed, batch = arrays["seed"].ravel(), arrays["batch"].ravel()
        if seed.size != t.size or batch.size != t.size:
            raise ComparisonError(
                f"{f}: seed/batch hold {seed.size}/{batch.size} rows for {t.size} estimates"
            )
        keys = np.stack([seed, batch], axis=1).astype(np.int64)
    return Predictions(t, pred, keys, f)


def check_paired(baseline: Predictions, candidate: Predictions) -> None:
    """Refuse two sets of predictions that are not of the same exposures, in the same order.

    The truth is continuous, so equal true focus in the same order (and
    equal seed and batch, where both files have them) identifies the
    exposures.
    """
    a, b = baseline, candidate
    if a.true_nm.size != b.true_nm.size:
        raise ComparisonError(
            f"{a.source} has {a.true_nm.size} estimates and {b.source} {b.true_nm.size}: "
            "score both models on the same data set"
        )
    differ = int(np.count_nonzero(a.true_nm != b.true_nm))
    if differ:
        raise ComparisonError(
            f"{a.source} and {b.source} are not of the same exposures: the true focus differs "
            f"at {differ} of {a.true_nm.size}"
        )
    if a.keys is not None and b.keys is not None and not np.array_equal(a.keys, b.keys):
        raise ComparisonError(f"{a.source} and {b.source}: the exposures' seed/batch differ")


@dataclass(frozen=True)
class PairedComparison:
    """Two models on the same exposures, and the bootstrap interval of their RMSE difference.

    Attributes
    ----------
    baseline, candidate
        Each model's scores (nm RMS).
    baseline_sign_errors, candidate_sign_errors
        Fraction of wrong signs where ``|true focus|`` exceeds
        :data:`~model_export.metrics.SIGN_ERROR_BEYOND_NM` (700 nm)
        (:func:`~model_export.metrics.sign_error_fraction`); NaN if none is.
    rmse_difference_nm
        Candidate RMSE minus baseline RMSE, nm: negative if the candidate is better.
    ci_low_nm, ci_high_nm
        Percentile interval of that difference over the paired resamples, nm.
    confidence
        The interval's coverage, e.g. 0.95.
    candidate_better_fraction
        Fraction of resamples in which the candidate's RMSE is the lower.
    n_resamples
        Bootstrap resamples drawn.
    """

    baseline: Scores
    candidate: Scores
    baseline_sign_errors: float
    candidate_sign_errors: float
    rmse_difference_nm: float
    ci_low_nm: float
    ci_high_nm: float
    confidence: float
    candidate_better_fraction: float
    n_resamples: int

    def as_dict(self) -> dict[str, Any]:
        """The comparison for JSON (the report's keys; the interval as ``ci_nm``)."""
        return {
            "n": self.baseline.n,
            "baseline": self.baseline.as_dict(),
            "candidate": self.candidate.as_dict(),
            "baseline_sign_error_fraction": self.baseline_sign_errors,
            "candidate_sign_error_fraction": self.candidate_sign_errors,
            "rmse_difference_nm": self.rmse_difference_nm,
            "ci_nm": [self.ci_low_nm, self.ci_high_nm],
            "confidence": self.confidence,
            "candidate_better_fraction": self.candidate_better_fraction,
            "n_resamples": self.n_resamples,
        }


def paired_bootstrap(
    true_nm: npt.ArrayLike,
    baseline_nm: npt.ArrayLike,
    candidate_nm: npt.ArrayLike,
    *,
    rng: np.random.Generator,
    n_resamples: int = 4000,
    confidence: float = 0.95,
) -> PairedComparison:
    """Compare two models' estimates of the same exposures (all nm RMS).

    Each resample draws ``n`` exposures with replacement, the same ones for
    both models, and takes the difference of their RMSEs.

    Parameters
    ----------
    true_nm, baseline_nm, candidate_nm
        ``(n,)`` true focus and the two models' estimates, nm RMS.
    rng
        Source of the resampling (a seeded generator makes the interval
        reproducible).
    n_resamples
        Number of paired resamples (at least 100).
    confidence
        Coverage of the percentile interval, in (0, 1).
    """
    t = np.asarray(true_nm, dtype=np.float64).ravel()
    a = np.asarray(baseline_nm, dtype=np.float64).ravel()
    b = np.asarray(candidate_nm, dtype=np.float64).ravel()
    if not (t.shape == a.shape == b.shape) or t.size == 0:
        sizes = f"{t.size}, {a.size}, {b.size}"
        raise ValueError(f"truth and estimates must be equal, non-empty: {sizes}")
    if n_resamples < 100:
        raise ValueError(f"n_resamples must be at least 100, got {n_resamples}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    sq_a, sq_b = (a - t) ** 2, (b - t) ** 2
    diffs = np.empty(n_resamples)
    for start in range(0, n_resamples, _CHUNK):
        m = min(_CHUNK, n_resamples - start)
        idx = rng.integers(0, t.size, size=(m, t.size))
        diffs[start : start + m] = np.sqrt(sq_b[idx].mean(axis=1)) - np.sqrt(sq_a[idx].mean(axis=1))
    tail = 100.0 * (1.0 - confidence) / 2.0
    lo, hi = np.percentile(diffs, [tail, 100.0 - tail])
    sa, sb = score(t, a), score(t, b)
    return PairedComparison(
        baseline=sa,
        candidate=sb,
        baseline_sign_errors=sign_error_fraction(t, a),
        candidate_sign_errors=sign_error_fraction(t, b),
        rmse_difference_nm=sb.rmse_nm - sa.rmse_nm,
        ci_low_nm=float(lo),
        ci_high_nm=float(hi),
        confidence=confidence,
        candidate_better_fraction=float(np.mean(diffs < 0.0)),
        n_resamples=n_resamples,
    )


def rmse_by_focus(
    true_nm: npt.ArrayLike, pred_nm: npt.ArrayLike, edges_nm: npt.ArrayLike
) -> npt.NDArray[np.float64]:
    """RMSE (nm) of the estimates in each true-focus bin ``[edges[i], edges[i+1])``; NaN if empty.

    The last bin includes its upper edge.
    """
    t = np.asarray(true_nm, dtype=np.float64).ravel()
    e2 = (np.asarray(pred_nm, dtype=np.float64).ravel() - t) ** 2
    edges = np.asarray(edges_nm, dtype=np.float64)
    which = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, edges.size - 2)
    inside = (t >= edges[0]) & (t <= edges[-1])
    sums = np.bincount(which[inside], weights=e2[inside], minlength=edges.size - 1)
    counts = np.bincount(which[inside], minlength=edges.size - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, np.sqrt(sums / np.maximum(counts, 1)), np.nan)
