"""Figures as in the paper: predicted against true focus, and residuals.

Drawn on :class:`matplotlib.figure.Figure` itself, without pyplot: no
display, and the process-wide backend is left to the entry point. One PNG
per figure, written atomically so an interrupted evaluation never leaves a
truncated image.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from service.figures import save_figure_atomic

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from model_export.metrics import SpreadCut


def _figure(figsize: tuple[float, float]) -> tuple[Figure, Axes]:
    """A figure with one axes, outside pyplot (savefig picks the PNG canvas itself)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=110)
    return fig, fig.add_subplot()


def _finish(
    fig: Figure, ax: Axes, path: str | os.PathLike[str], xlabel: str, ylabel: str, title: str
) -> Path:
    """Label, grid and write one figure (the same look for every evaluation plot)."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure_atomic(fig, Path(path), dpi=110)


def plot_prediction(
    true_nm: npt.ArrayLike,
    pred_nm: npt.ArrayLike,
    path: str | os.PathLike[str],
    *,
    title: str,
    valid_range_nm: tuple[float, float] | None = None,
) -> Path:
    """Scatter of predicted vs true focus (nm RMS) with the 1:1 line."""
    t, p = np.asarray(true_nm, float), np.asarray(pred_nm, float)
    fig, ax = _figure((5, 5))
    ax.scatter(t, p, s=4 if t.size > 200 else 14, alpha=0.5, color="C0", label="estimates")
    lim = [min(t.min(), p.min()), max(t.max(), p.max())]
    ax.plot(lim, lim, "k--", lw=1, label="1:1")
    if valid_range_nm is not None:
        # only the ends that fall inside the data, so a short ramp keeps its scale
        for v in valid_range_nm:
            if t.min() <= v <= t.max():
                ax.axvline(v, color="C3", lw=0.8, ls=":")
    ax.legend(loc="upper left", fontsize=8)
    return _finish(fig, ax, path, "true focus [nm RMS]", "estimated focus [nm RMS]", title)


def plot_residuals(
    true_nm: npt.ArrayLike, pred_nm: npt.ArrayLike, path: str | os.PathLike[str], *, title: str
) -> Path:
    """Residual (estimate - truth) against true focus, nm RMS."""
    t, p = np.asarray(true_nm, float), np.asarray(pred_nm, float)
    fig, ax = _figure((6, 3.5))
    ax.scatter(t, p - t, s=4 if t.size > 200 else 14, alpha=0.5, color="C1")
    ax.axhline(0.0, color="k", lw=1)
    return _finish(fig, ax, path, "true focus [nm RMS]", "estimate - truth [nm RMS]", title)


def plot_spread_cuts(
    cuts: Sequence[SpreadCut], path: str | os.PathLike[str], *, title: str
) -> Path:
    """RMSE of the frames kept against the fraction kept, one point per spread limit."""
    kept = [c for c in cuts if c.kept_scores is not None]
    frac = [100 * c.kept_fraction for c in kept]
    rmse = [c.kept_scores.rmse_nm for c in kept if c.kept_scores is not None]
    fig, ax = _figure((5, 4))
    ax.plot(frac, rmse, "o-", color="C0")
    for f, r, c in zip(frac, rmse, kept, strict=True):
        ax.annotate(f"< {c.max_spread_nm:g} nm", (f, r), textcoords="offset points",
                    xytext=(4, 4), fontsize=7)  # fmt: skip
    xlabel = "frames kept [%] (the model's own spread below the limit)"
    return _finish(fig, ax, path, xlabel, "RMSE of the kept frames [nm RMS]", title)


def plot_comparison(
    edges_nm: npt.ArrayLike,
    rmse_nm: Sequence[npt.ArrayLike],
    labels: Sequence[str],
    path: str | os.PathLike[str],
    *,
    title: str,
) -> Path:
    """RMSE in bins of true focus (nm RMS), one line per model, to show where two models differ."""
    edges = np.asarray(edges_nm, float)
    centres = 0.5 * (edges[:-1] + edges[1:])
    fig, ax = _figure((6, 3.8))
    for i, (r, label) in enumerate(zip(rmse_nm, labels, strict=True)):
        ax.plot(centres, np.asarray(r, float), "o-", ms=3, color=f"C{i}", label=label)
    ax.set_yscale("log")
    ax.legend(loc="upper center", fontsize=8)
    return _finish(fig, ax, path, "true focus [nm RMS]", "RMSE in the bin [nm RMS]", title)
