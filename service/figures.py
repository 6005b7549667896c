"""Writing matplotlib figures to disk without leaving half-written files."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from service.atomic import write_atomic


def save_figure_atomic(fig: Any, path: Path, *, dpi: int = 120) -> Path:
    """Save ``fig`` (a matplotlib Figure) to ``path`` atomically, then close it.

    The figure is written next to the destination and renamed, so a crash or
    Ctrl-C never leaves a truncated PNG where a plot is expected.
    """
    import matplotlib.pyplot as plt

    # the temporary name ends in .tmp: the image format comes from the destination's
    fmt = path.suffix.lstrip(".") or None
    try:
        write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt))
    finally:
        plt.close(fig)
    return path
