"""Writing matplotlib figures to disk without leaving half-written files."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any


def save_figure_atomic(fig: Any, path: Path, *, dpi: int = 120) -> Path:
    """Save ``fig`` (a matplotlib Figure) to ``path`` atomically, then close it.

    The figure is written next to the destination and renamed, so a crash or
    Ctrl-C never leaves a truncated PNG where a plot is expected.
    """
    import matplotlib.pyplot as plt

    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    try:
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path
