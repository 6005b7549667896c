"""The ideal observer's figure: its estimates against the truth, coloured by its doubt."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from service.figures import save_figure_atomic


def plot_format_problem(path: Path) -> str | None:
    """Why matplotlib cannot write ``path`` in the format its suffix names (None: it can)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    formats = FigureCanvasAgg.get_supported_filetypes()
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in formats:
        return f"{path} needs one of the suffixes {', '.join('.' + f for f in sorted(formats))}"
    return None


def plot_bound(report: Mapping[str, Any], path: Path) -> Path:
    """Posterior mean against true focus (nm RMS), and the error, for a ``bound`` report.

    Each point is coloured by the posterior probability of the wrong sign,
    so the exposures whose sign the frames leave open stand out from those
    the observer reads with confidence. Written atomically.
    """
    # a Figure of its own, not pyplot's: no global backend is set for the caller
    from matplotlib.figure import Figure

    ex = report["exposures"]
    t = np.asarray(ex["truth_nm"], dtype=float)
    m = np.asarray(ex["mean_nm"], dtype=float)
    p_neg = np.asarray(ex["p_negative"], dtype=float)
    p_wrong = np.where(t > 0, p_neg, 1.0 - p_neg)
    s = report["summary"]
    lo, hi = s["rmse_ci95_nm"]
    fig = Figure(figsize=(11, 4.4), dpi=110, layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    order = np.argsort(p_wrong)  # the doubtful ones on top
    size = 4 if t.size > 200 else 14
    style = {"c": p_wrong[order], "cmap": "viridis", "vmin": 0.0, "vmax": 1.0, "s": size}
    sc = ax1.scatter(t[order], m[order], **style)
    lim = [float(min(t.min(), m.min())), float(max(t.max(), m.max()))]
    ax1.plot(lim, lim, "k--", lw=1)
    ax1.set_xlabel("true focus [nm RMS]")
    ax1.set_ylabel("posterior mean [nm RMS]")
    ax2.scatter(t[order], (m - t)[order], **style)
    ax2.axhline(0.0, color="k", lw=1)
    ax2.set_xlabel("true focus [nm RMS]")
    ax2.set_ylabel("posterior mean - truth [nm RMS]")
    fig.colorbar(sc, ax=[ax1, ax2], label="P(wrong sign)")
    fig.suptitle(
        f"{report['kind']}, {report['scenario']} (seed {report['seed']}): "
        f"RMSE {s['rmse_nm']:.1f} nm (95 % {lo:.1f}-{hi:.1f}) over {s['n_exposures']} exposures",
        fontsize=9,
    )
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    return save_figure_atomic(fig, path, dpi=110)
