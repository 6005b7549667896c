"""Writing matplotlib figures to disk without leaving half-written files."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from service.atomic import write_atomic


def save_figure_atomic(fig: Any, path: Path, *, dpi: int = 120) -> Path:
    """Save ``fig`` (a :class:`matplotlib.figure.Figure`) to ``path`` atomically.

    The figure is written next to the destination and renamed, so a crash or
    Ctrl-C never leaves a truncated PNG where a plot is expected. Our figures
    are made outside pyplot (no backend is chosen or changed), so there is no
    pyplot figure manager to close: the figure is freed with its last reference.
    """
    # the temporary name ends in .tmp: the image format comes from the destination's
    fmt = path.suffix.lstrip(".") or None
    write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt))
    return path
