"""The truth log: the live bench's CSV of the true residual focus, one row per object frame.

Columns ``t`` (s since the epoch), ``sodium_focus_nm``, ``offset_nm``,
``residual_focus_nm`` (nm RMS: the sodium focus minus the applied offset) and
``seq`` (the frame's sequence number). :class:`TruthLog` writes it (flushed per
row, so a reader sees every frame published so far); :func:`read_truth_log`
reads it back as arrays for scoring.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
import numpy.typing as npt

TRUTH_COLUMNS = ("t", "sodium_focus_nm", "offset_nm", "residual_focus_nm", "seq")


class TruthLog:
    """CSV log of the true residual focus, one row per object frame, flushed per row."""

    def __init__(self, stream: IO[str]) -> None:
        self._stream = stream
        self._writer = csv.writer(stream)
        self._writer.writerow(TRUTH_COLUMNS)
        stream.flush()

    def write(self, *, time_s: float, sodium_focus_nm: float, offset_nm: float, seq: int) -> None:
        """Append the row of frame ``seq`` (``time_s``: s since the epoch; focus in nm RMS)."""
        residual = sodium_focus_nm - offset_nm
        self._writer.writerow(
            [f"{time_s:.6f}", f"{sodium_focus_nm:.3f}", f"{offset_nm:.3f}", f"{residual:.3f}", seq]
        )
        self._stream.flush()


@dataclass(frozen=True)
class TruthRows:
    """A truth log read back as arrays.

    Attributes
    ----------
    t
        Frame time, s since the epoch (the CSV's ``t`` column).
    sodium_focus_nm, offset_nm, residual_focus_nm
        Sodium focus, applied offset and their difference, nm RMS.
    seq
        Frame sequence number.
    """

    t: npt.NDArray[np.float64]
    sodium_focus_nm: npt.NDArray[np.float64]
    offset_nm: npt.NDArray[np.float64]
    residual_focus_nm: npt.NDArray[np.float64]
    seq: npt.NDArray[np.int64]


def read_truth_log(path: Path) -> TruthRows:
    """Read a truth log written by :class:`TruthLog` (partial last lines are skipped)."""
    rows: list[list[str]] = []
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header) != TRUTH_COLUMNS:
            raise ValueError(f"{path}: not a truth log (header {header})")
        rows = [r for r in reader if len(r) == len(TRUTH_COLUMNS)]
    arr = np.array(rows, dtype=np.float64).reshape(-1, len(TRUTH_COLUMNS))
    return TruthRows(
        t=arr[:, 0],
        sodium_focus_nm=arr[:, 1],
        offset_nm=arr[:, 2],
        residual_focus_nm=arr[:, 3],
        seq=arr[:, 4].astype(np.int64),
    )
