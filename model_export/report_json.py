"""JSON reports that every JSON parser reads: undefined numbers become null.

R^2 and the slope are undefined when the truth does not vary (a one-step
ramp), and a sign-error fraction when no truth lies beyond its limit;
standard JSON has no NaN, so the reports say null there.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Final

from service.atomic import write_text_atomic

# The files of an ``evaluate`` report directory: written by
# :func:`model_export.evaluate.write_report`, read by ``compare``.
REPORT_FILE: Final = "report.json"
PREDICTIONS_FILE: Final = "predictions.npz"


def finite_or_null(value: Any) -> Any:
    """``value`` with every NaN or infinite float, at any depth, replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_null(v) for v in value]
    return value


def write_json_report(path: str | os.PathLike[str], report: Any) -> Path:
    """Write ``report`` as indented standard JSON, atomically (a partial file never shows)."""
    text = json.dumps(finite_or_null(report), indent=2, allow_nan=False)
    return write_text_atomic(Path(path), text)
