"""Focus steps of a ramp: which frames are averaged and estimated once.

fits-frames.md scores an on-bench ramp per focus step: the
background-removed average of a step's shots is estimated once. A step is
not a file. The per-frame focus may be in the ``FRAMES`` table, so one cube
can hold several steps (a whole ramp). The recorder (:mod:`service.record`)
also cuts its cubes every ``frames_per_file`` frames whatever the focus, so
one step can span two files. Steps are therefore found from the frames'
focus:

- A step is a run of consecutive frames (in file order, across the files
  given: the object files of one directory) of the same frame shape whose
  focus agrees to 1e-3 nm RMS (:data:`STEP_DECIMALS`); the run may cross
  from one file into the next.
- A frame whose focus differs from the one before starts a new step. So a
  ramp that comes back to a focus gives a new step for the second visit,
  and a data set's continuous labels (every exposure its own focus) never
  merge exposures of different batches, even where two labels agree to
  1e-3 nm.
- Frames whose focus is unknown (no ``FOCUSNM``, or NaN) make one step per
  file, as each cube was before. Real observing data has no focus.

Steps come in file order. So a simulated ramp, with one cube per step,
gives one step per file.

Used by ``focusloop estimate --average-cubes`` (:mod:`service.offline`) and
``model-export evaluate --ramp`` (``model_export.data.load_dataset``).
``model_export.metrics`` tells the steps of the scores apart by the same
1e-3 nm.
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
    tol = 10.0**-STEP_DECIMALS
    steps: list[list[int]] = []
    start: tuple[Hashable, tuple[int, ...], int, float | None] | None = None
    for i in range(n):
        where = None if scope is None else scope[i]
        shape = tuple(shapes[i])
        f = focus_nm[i]
        focus = None if f is None or math.isnan(f) else float(f)
        same = start is not None and start[0] == where and start[1] == shape
        if same and start is not None:
            first = start[3]
            if focus is None or first is None:
                # unknown focus: one step per file
                same = focus is None and first is None and start[2] == int(file_index[i])
            else:
                # compared with the step's first frame, not rounded: two labels a float
                # step apart at a rounding boundary are still one step
                same = abs(focus - first) <= tol / 2
        if not same:
            start = (where, shape, int(file_index[i]), focus)
            steps.append([])
        steps[-1].append(i)
    return [np.asarray(g, dtype=np.intp) for g in steps]


def step_parts(
    n_frames: Sequence[int], step: npt.NDArray[np.intp]
) -> list[tuple[int, npt.NDArray[np.intp]]]:
    """Where the frames of ``step`` are: ``(file, frame indices in it)``, files in order.

    Parameters
    ----------
    n_frames
        Frames of each file, in the order :func:`focus_steps` was given them.
    step
        One step of :func:`focus_steps`: positions in the files' frames, end to end.
    """
    starts = np.cumsum([0, *n_frames])
    owner = np.searchsorted(starts, step, side="right") - 1
    return [(int(k), step[owner == k] - starts[k]) for k in dict.fromkeys(owner.tolist())]
