"""Scores and figure of a demo run, from the live bench's truth log.

The truth log (:mod:`sim_bench.truthlog`) holds, per frame, the sodium focus,
the daemon's applied offset and the true residual focus (nm RMS); a run is
scored after the loop closed and settled, against the residual the bench
would have shown with no correction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from service.figures import save_figure_atomic
from sim_bench.truthlog import TruthRows

# The last part of a run scored on its own, s (wall clock of the truth log).
FINAL_WINDOW_S: Final = 30.0


@dataclass(frozen=True)
class LoopScores:
    """True residual focus statistics from a truth log (nm RMS)."""

    open_loop_rms_nm: float
    closed_loop_rms_nm: float
    open_phase_rms_nm: float
    n_closed: int
    max_abs_offset_nm: float
    # the residual over the run's last FINAL_WINDOW_S: after a large acquisition
    # (the S8 bench starts ~1000 nm out) the settled loop, which the slew hides
    final_rms_nm: float = math.nan
    largest_offset_nm: float = 0.0  # the offset of largest magnitude, signed
    # what final_rms_nm covers, s: FINAL_WINDOW_S, or less in a run scored for less
    final_window_s: float = FINAL_WINDOW_S

    @property
    def ratio(self) -> float:
        """Closed-loop residual RMS over the open-loop (uncorrected) focus RMS."""
        return (
            self.closed_loop_rms_nm / self.open_loop_rms_nm if self.open_loop_rms_nm else math.nan
        )


def _rms(x: np.ndarray[Any, Any]) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def loop_scores(rows: TruthRows, *, t_close: float, settle_s: float) -> LoopScores:
    """Score a run: after ``t_close + settle_s``, the residual against the sodium focus.

    ``t_close`` is when the loop was closed, s since the epoch (the clock of
    ``rows.t``); ``settle_s`` is a duration, s.

    The open-loop RMS is that of the sodium focus over the scored interval,
    i.e. the residual the bench would have shown with no correction.
    """
    scored = rows.t >= t_close + settle_s
    t_end = rows.t[-1] if rows.t.size else 0.0
    final = scored & (rows.t >= t_end - FINAL_WINDOW_S)
    covered = float(t_end - rows.t[final][0]) if final.any() else 0.0
    k = int(np.argmax(np.abs(rows.offset_nm))) if rows.t.size else -1
    return LoopScores(
        open_loop_rms_nm=_rms(rows.sodium_focus_nm[scored]),
        closed_loop_rms_nm=_rms(rows.residual_focus_nm[scored]),
        open_phase_rms_nm=_rms(rows.residual_focus_nm[rows.t < t_close]),
        n_closed=int(scored.sum()),
        max_abs_offset_nm=float(abs(rows.offset_nm[k])) if k >= 0 else 0.0,
        final_rms_nm=_rms(rows.residual_focus_nm[final]),
        largest_offset_nm=float(rows.offset_nm[k]) if k >= 0 else 0.0,
        final_window_s=min(FINAL_WINDOW_S, covered),
    )


def closed_loop_figure(
    rows: TruthRows,
    *,
    t_close: float | None,
    path: Path,
    title: str,
    scores: LoopScores | None = None,
) -> Path:
    """True residual focus versus time, open and closed loop, as a PNG (atomic write).

    ``t_close``: when the loop was closed, s since the epoch (None: never).
    """
    # a Figure of its own, not pyplot's: no global backend is set for the caller
    from matplotlib.figure import Figure

    t0 = float(rows.t[0]) if rows.t.size else 0.0
    t = rows.t - t0
    fig = Figure(figsize=(8, 6), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(1, 1))
    ax1.plot(t, rows.sodium_focus_nm, color="tab:gray", label="sodium focus (open-loop residual)")
    ax1.plot(t, rows.offset_nm, color="tab:red", label="applied offset")
    ax1.set_ylabel("focus (nm RMS)")
    ax1.legend(loc="best", fontsize="small")
    ax2.plot(t, rows.residual_focus_nm, color="tab:blue", lw=0.8, label="true residual focus")
    ax2.axhline(0.0, color="k", lw=0.5)
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("residual focus (nm RMS)")
    for ax in (ax1, ax2):
        if t_close is not None:
            ax.axvspan(float(t[0]) if t.size else 0.0, t_close - t0, color="0.92", zorder=0)
            ax.axvline(t_close - t0, color="k", ls="--", lw=0.8)
    if t_close is not None:
        top = ax1.get_ylim()[1]
        ax1.text(t_close - t0, top, " loop closed", va="top", fontsize="small")
        ax1.text(0.0, top, " open loop", va="top", fontsize="small")
    if scores is not None:
        ax2.set_title(
            f"after settling: residual {scores.closed_loop_rms_nm:.1f} nm RMS vs "
            f"{scores.open_loop_rms_nm:.1f} nm RMS open loop",
            fontsize="small",
        )
    ax2.legend(loc="best", fontsize="small")
    fig.suptitle(title)
    return save_figure_atomic(fig, path, dpi=120)
