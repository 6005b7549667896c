"""Offline focus estimates for FITS files and directories, without the daemon.

The same steps as the daemon: a master background from the background files
of each directory (:func:`service.window.master_background`), then
:func:`service.window.preprocess_batch` and the ONNX model, whose output
column 0 is focus in nm RMS. ``raw`` is the model's output; the estimate is
``raw`` clipped to the model's valid range (the daemon's range guard).

With ``average_cubes`` each cube is estimated once from its average frame
minus the master background (the paper's on-bench scoring of the ramps: one
prediction per focus step from the average of its 30 shots).

Scores: R^2 and RMSE against the true focus, raw and with the mean offset
between predictions and truth removed (the paper removes the mean focus of
the predictions: an uncalibrated offset between TRICK and the bench's own
wavefront sensor). Kept here and not imported from ``model_export``, which
``service`` must not import.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from service.atomic import write_atomic
from service.fitsfiles import FrameFile, is_fits_name, list_frame_files, read_frame_file
from service.model_meta import ModelMetadata
from service.protocol import FrameKind
from service.sampling import SamplingError, resampling_to_model
from service.window import master_background, preprocess_batch

CSV_COLUMNS = ("file", "index", "estimate_nm", "raw_estimate_nm", "focus_nm")
#: ``index`` value of a row estimated from a cube's average frame.
CUBE_INDEX = "mean"


@dataclass(frozen=True)
class Scores:
    """Regression scores of predictions against the true focus (nm RMS)."""

    n: int
    r2: float
    rmse_nm: float
    r2_mean_removed: float
    rmse_mean_removed_nm: float


def r2_rmse(pred_nm: npt.ArrayLike, true_nm: npt.ArrayLike) -> tuple[float, float]:
    """Coefficient of determination and RMS error of ``pred`` against ``true``."""
    p = np.asarray(pred_nm, dtype=np.float64)
    t = np.asarray(true_nm, dtype=np.float64)
    resid = p - t
    ss_res = float(np.sum(resid**2))
    ss_tot = float(np.sum((t - t.mean()) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else math.nan
    return r2, math.sqrt(ss_res / max(p.size, 1))


def score(pred_nm: npt.ArrayLike, true_nm: npt.ArrayLike) -> Scores:
    """Raw and mean-removed R^2 and RMSE (see the module docstring)."""
    p = np.asarray(pred_nm, dtype=np.float64)
    t = np.asarray(true_nm, dtype=np.float64)
    if p.shape != t.shape or p.ndim != 1 or p.size < 2:
        raise ValueError(f"need two 1-D arrays of equal length >= 2, got {p.shape}, {t.shape}")
    r2, rmse = r2_rmse(p, t)
    r2_m, rmse_m = r2_rmse(p - (p - t).mean(), t)
    return Scores(
        n=int(p.size), r2=r2, rmse_nm=rmse, r2_mean_removed=r2_m, rmse_mean_removed_nm=rmse_m
    )


class OnnxEstimator:
    """A loaded focus model: windows in, focus (nm RMS) out.

    Parameters
    ----------
    session
        An ``onnxruntime.InferenceSession`` of the model, checked against its
        metadata by :func:`service.estimator.load_model`.
    metadata
        Its metadata (:func:`service.model_meta.read_metadata`).
    batch_size
        Windows per ``session.run`` call.
    """

    def __init__(self, session: Any, metadata: ModelMetadata, *, batch_size: int = 256) -> None:
        self._session = session
        self.metadata = metadata
        # the names the metadata declares, as the daemon's Estimator uses
        self._input = metadata.input_name
        self._output = metadata.output_name
        self._batch = batch_size

    def raw(self, windows: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        """Model output column 0 for ``(n, 1, w, w)`` windows, nm RMS."""
        out = []
        for i in range(0, windows.shape[0], self._batch):
            chunk = np.ascontiguousarray(windows[i : i + self._batch], dtype=np.float32)
            (res,) = self._session.run([self._output], {self._input: chunk})
            out.append(np.asarray(res)[:, 0])
        return np.concatenate(out).astype(np.float64) if out else np.zeros(0)

    def clip(self, raw_nm: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """The range guard: clip to the model's valid range."""
        lo, hi = self.metadata.valid_range_nm
        return np.clip(raw_nm, lo, hi)


@dataclass(frozen=True)
class EstimateRow:
    """One estimate: a frame (``index``) or a cube average (``index`` = ``"mean"``)."""

    file: str
    index: int | str
    estimate_nm: float
    raw_estimate_nm: float
    focus_nm: float | None


def expand_paths(paths: Iterable[Path]) -> list[Path]:
    """FITS files named by ``paths`` (directories expand to their files, sorted)."""
    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            files += list_frame_files(p)
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"{p} does not exist")
    return files


class Masters:
    """Master backgrounds per (directory, frame shape), built once from its background files."""

    def __init__(self) -> None:
        self._cache: dict[tuple[Path, tuple[int, int]], npt.NDArray[np.float32] | None] = {}
        self._frames: dict[Path, list[FrameFile]] = {}

    def _backgrounds(self, directory: Path) -> list[FrameFile]:
        if directory not in self._frames:
            bgs = []
            for p in sorted(directory.iterdir()):
                if p.is_file() and is_fits_name(p):
                    f = read_frame_file(p)
                    if f.kind is FrameKind.BACKGROUND:
                        bgs.append(f)
            self._frames[directory] = bgs
        return self._frames[directory]

    def get(self, directory: Path, shape: tuple[int, int]) -> npt.NDArray[np.float32] | None:
        """The master for frames of ``shape`` in ``directory`` (None: no backgrounds there)."""
        key = (directory.resolve(), shape)
        if key not in self._cache:
            cubes = [f.data for f in self._backgrounds(directory) if f.data.shape[1:] == shape]
            self._cache[key] = master_background(np.concatenate(cubes)) if cubes else None
        return self._cache[key]


def estimate_files(
    files: Sequence[Path],
    estimator: OnnxEstimator,
    *,
    average_cubes: bool = False,
    resample: bool = False,
    progress: Callable[[int], None] | None = None,
) -> list[EstimateRow]:
    """Estimate every object frame (or cube average) of ``files``; backgrounds are skipped.

    With ``resample``, frames of another band or pixel scale are rebinned to
    the model's sampling and the focus converted to nm at their band, as the
    daemon does with ``model.resample`` (:mod:`service.sampling`; a camera
    it cannot convert raises :class:`~service.sampling.SamplingError`).
    """
    masters = Masters()
    meta = estimator.metadata
    window_px = meta.window_px
    rows: list[EstimateRow] = []
    for path in files:
        f = read_frame_file(path)
        if f.kind is FrameKind.OBJECT:
            shape = (int(f.data.shape[1]), int(f.data.shape[2]))
            bg = masters.get(path.parent, shape)
            truth = [f.focus_nm(i) for i in range(f.n_frames)]
            if average_cubes:
                images = f.data.astype(np.float64).mean(axis=0, keepdims=True)
                known = [t for t in truth if t is not None]
                labels: list[float | None] = [float(np.mean(known)) if known else None]
                indices: list[int | str] = [CUBE_INDEX]
            else:
                images = f.data
                labels, indices = list(truth), list(range(f.n_frames))
            res = None
            if resample:
                try:
                    res = resampling_to_model(
                        meta,
                        frame_band=f.header.band,
                        frame_pixscale_arcsec=f.header.pixscale_arcsec,
                    )
                except SamplingError as exc:
                    raise SamplingError(f"{path.name}: {exc}") from None
            wins = preprocess_batch(images, window_px=window_px, background=bg, resampling=res)
            raw = estimator.raw(wins)
            est = estimator.clip(raw)  # the guard acts in the model's units
            if res is not None:
                raw, est = raw * res.focus_scale, est * res.focus_scale
            rows += [
                EstimateRow(
                    file=path.name,
                    index=idx,
                    estimate_nm=float(e),
                    raw_estimate_nm=float(r),
                    focus_nm=lab,
                )
                for idx, e, r, lab in zip(indices, est, raw, labels, strict=True)
            ]
        if progress is not None:
            progress(1)
    return rows


def write_csv(rows: Sequence[EstimateRow], path: Path) -> None:
    """Write the estimates atomically; ``focus_nm`` only when some row knows it."""
    with_truth = any(r.focus_nm is not None for r in rows)
    columns = CSV_COLUMNS if with_truth else CSV_COLUMNS[:-1]

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(columns)
            for r in rows:
                line: list[Any] = [
                    r.file,
                    r.index,
                    f"{r.estimate_nm:.3f}",
                    f"{r.raw_estimate_nm:.3f}",
                ]
                if with_truth:
                    line.append("" if r.focus_nm is None else f"{r.focus_nm:.3f}")
                w.writerow(line)

    write_atomic(path, write)


def score_rows(rows: Sequence[EstimateRow]) -> tuple[Scores, Scores] | None:
    """Scores of the estimates and the raw estimates for rows with truth (None if < 2)."""
    known = [r for r in rows if r.focus_nm is not None]
    if len(known) < 2:
        return None
    truth = np.array([r.focus_nm for r in known], dtype=np.float64)
    est = np.array([r.estimate_nm for r in known])
    raw = np.array([r.raw_estimate_nm for r in known])
    return score(est, truth), score(raw, truth)
