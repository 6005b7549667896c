"""Focus steps of a ramp: which frames are averaged and estimated once.

fits-frames.md scores an on-bench ramp per focus step: the
background-removed average of a step's shots is estimated once. A step is
not a file. The per-frame focus may be in the ``FRAMES`` table, so one cube
can hold several steps (a whole ramp). The recorder (:mod:`service.record`)
also cuts its cubes every ``frames_per_file`` frames whatever the focus, so
one step can span two files. Steps are therefore found from the frames'
focus:

- Frames of the same frame shape whose focus, rounded to 1e-3 nm RMS
  (:data:`STEP_DECIMALS`), is the same make one step, across all the files
  given (the object files of one directory).
- Frames whose focus is unknown (no ``FOCUSNM``, or NaN) make one step per
  file, as each cube was before. Real observing data has no focus.

Steps come in the order of their first frame. So a simulated ramp, with one
cube per step, gives one step per file, in file order.

Used by ``focusloop estimate --average-cubes`` (:mod:`service.offline`) and
``model-export evaluate --ramp`` (``model_export.data.load_dataset``).
``model_export.metrics`` tells the steps of the scores apart by the same
rounding.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence
from typing import Final

import numpy as np
import numpy.typing as npt

#: Decimals (of nm RMS) to which two focus values are told apart: 1e-3 nm, far
#: below any step a bench takes, so labels a float rounding apart are one step.
STEP_DECIMALS: Final = 3


def step_focus(focus_nm: float | None) -> float | None:
    """The focus that tells a frame's step, nm RMS: rounded to :data:`STEP_DECIMALS`.

    None where the focus is unknown (None or NaN). -0.0 and 0.0 are the same step.
    """
    if focus_nm is None or math.isnan(focus_nm):
        return None
    return float(np.round(float(focus_nm), STEP_DECIMALS))


def focus_steps(
    focus_nm: Sequence[float | None],
    file_index: Sequence[int],
    shapes: Sequence[tuple[int, ...]],
    *,
    scope: Sequence[Hashable] | None = None,
) -> list[npt.NDArray[np.intp]]:
    """Group frames into focus steps (see the module docstring).

    Parameters
    ----------
    focus_nm
        True focus of each object frame, nm RMS (Noll Z4); None or NaN where
        unknown.
    file_index
        Index of the file each frame comes from.
    shapes
        Frame shape of each frame, ``(ny, nx)`` pixels.
    scope
        Optional: frames of different scope (e.g. directory, band, pixel
        scale) are never one step. Default: all frames share one scope.

    Returns
    -------
    list of numpy.ndarray
        One array per step: the positions of its frames in the inputs, in
        increasing order. Steps are in the order of their first frame, and
        every frame is in exactly one step.
    """
    n = len(focus_nm)
    if len(file_index) != n or len(shapes) != n or (scope is not None and len(scope) != n):
        raise ValueError("focus_nm, file_index, shapes (and scope) must have one entry per frame")
    groups: dict[Hashable, list[int]] = {}
    for i in range(n):
        where = (None if scope is None else scope[i], tuple(shapes[i]))
        focus = step_focus(focus_nm[i])
        key = (*where, "file", int(file_index[i])) if focus is None else (*where, "focus", focus)
        groups.setdefault(key, []).append(i)
    return [np.asarray(g, dtype=np.intp) for g in groups.values()]
