"""Offline focus estimates for FITS files and directories, without the daemon.

The same steps as the daemon: a master background from the background files
of each directory (:func:`service.window.master_background`), then
:func:`service.window.preprocess_batch` and the ONNX model, whose output
column 0 is focus in nm RMS (run by the daemon's
:class:`service.estimator.Estimator`). ``raw`` is the model's output; the
estimate is ``raw`` clipped to the model's valid range by the daemon's range
guard (:func:`service.guard.range_guard`). A NaN or infinite model output is
what the daemon rejects as ``nonfinite_estimate``: its row has an empty
estimate and raw estimate, is not scored, and ``warn`` is told.

With ``average_cubes`` each focus step is estimated once from the average
of its frames minus the master background (the paper's on-bench scoring of
the ramps: one prediction per focus step from the average of its 30 shots).
The steps are those of :func:`service.steps.focus_steps`: runs of
consecutive frames of one directory (and camera) with the same focus to
1e-3 nm, which may cross from one file into the next; frames of unknown
focus, one step per file. A step's row names the
file of its first frame, with ``index`` ``"mean"``. A NaN ``FOCUSNM`` is an
unknown focus (:meth:`service.fitsfiles.FrameFile.focus_nm`), as in replay.

Backgrounds (:mod:`service.masters`): frames of a directory that has
background files but none of their frame shape are an error (the daemon
rejects such frames), and so is a master the daemon would refuse
(:func:`service.masters.checked_master`); backgrounds of another filter,
plate scale or exposure time are a warning; a directory without background
files uses the border-median fallback of :func:`service.window.preprocess`. Files are read by
:func:`service.fitsread.read_frame_file`, which refuses NaN or infinite
pixels and an infinite ``FOCUSNM`` (one line naming the file).

Scores: R^2 and RMSE against the true focus, raw and with the mean
prediction error removed (mean prediction minus mean true focus: an
uncalibrated offset between TRICK and the bench's own wavefront sensor).
Kept here and not imported from ``model_export``, which ``service`` must not
import.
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
from service.estimator import Estimator, Session
from service.fitsfiles import FitsLayoutError, FrameFile
from service.fitsread import list_frame_files, read_file_header, read_frame_file
from service.frames import MAX_PIXEL_ADU, NONFINITE_ESTIMATE, PIXSCALE, SHAPE, out_of_range_rows
from service.guard import range_guard
from service.masters import BackgroundShapeError, Masters
from service.model_meta import ModelMetadata
from service.protocol import FrameKind
from service.sampling import SamplingError, resampling_to_model
from service.steps import focus_steps, step_parts
from service.window import preprocess_batch

CSV_COLUMNS = ("file", "index", "estimate_nm", "raw_estimate_nm", "focus_nm")
#: ``index`` value of a row estimated from a focus step's average frame.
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
    """A loaded focus model: windows in, focus (nm RMS) out, through the daemon's estimator.

    Parameters
    ----------
    session
        An ``onnxruntime.InferenceSession`` of the model, checked against its
        metadata by :func:`service.estimator.load_model` (or a fake with ``run``).
    metadata
        Its metadata (:func:`service.model_meta.read_metadata`).
    batch_size
        Windows per ``session.run`` call.
    """

    def __init__(self, session: Session, metadata: ModelMetadata, *, batch_size: int = 256) -> None:
        self._estimator = Estimator(session, metadata)
        self.metadata = metadata
        self._batch = batch_size

    def raw(self, windows: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        """Model output column 0 for ``(n, 1, w, w)`` windows, nm RMS (NaN or inf kept)."""
        out = [
            self._estimator.estimate(
                np.ascontiguousarray(windows[i : i + self._batch], dtype=np.float32)
            )
            for i in range(0, windows.shape[0], self._batch)
        ]
        return np.concatenate(out) if out else np.zeros(0)

    def clip(self, raw_nm: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """The daemon's range guard (:func:`service.guard.range_guard`): clip to the valid range."""
        clipped, _ = range_guard(raw_nm, self.metadata.valid_range_nm)
        return clipped


@dataclass(frozen=True)
class EstimateRow:
    """One estimate: a frame (``index``) or a focus step's average (``index`` = ``"mean"``).

    A step's ``file`` is the file of its first frame; ``focus_nm`` is the
    mean true focus of its frames (None where unknown). ``estimate_nm`` and
    ``raw_estimate_nm`` are None where the model's output was NaN or infinite
    (the daemon's ``nonfinite_estimate``).
    """

    file: str
    index: int | str
    estimate_nm: float | None
    raw_estimate_nm: float | None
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


class CameraMismatchError(ValueError):
    """Frames the model cannot take at all (one line naming the file)."""


def daemon_verdict(
    meta: ModelMetadata,
    *,
    band: str,
    pixscale_arcsec: float,
    shape: tuple[int, int] | None,
    resample: bool,
) -> str | None:
    """The reason the daemon would reject frames of this camera; None if it takes them.

    The daemon's own header check (:func:`service.frames.check_header`) with
    its default model settings (``model.accept_bands`` the model's band,
    ``model.pixscale_rtol``), or with ``model.resample`` and every band, so
    that offline scores never silently cover frames the loop would not use.

    Parameters
    ----------
    meta
        The model's metadata.
    band, pixscale_arcsec, shape
        The frames' band, pixel scale (arcsec/px) and ``(ny, nx)`` (px);
        ``shape`` None judges the band and pixel scale only.
    resample
        Whether the frames are rebinned to the model's sampling.
    """
    from service.config import ModelConfig
    from service.frames import FrameCriteria, check_header
    from service.protocol import BANDS, FrameHeader

    res = None
    if resample:
        try:
            res = resampling_to_model(meta, frame_band=band, frame_pixscale_arcsec=pixscale_arcsec)
        except SamplingError:
            return PIXSCALE
    # the default model section (the model's band, its pixel-scale tolerance), or every band
    # with model.resample; the camera only, not the pixels' checks
    model = ModelConfig(accept_bands=tuple(sorted(BANDS)) if resample else None, resample=resample)
    crit = FrameCriteria.for_model(meta, model)
    if shape is None:
        shape = (2**31 - 1, 2**31 - 1)  # larger than any window's span: not judged
    header = FrameHeader(
        seq=0, t=0.0, exptime_s=1.0, shape=shape, dtype="<f4", kind=FrameKind.OBJECT,
        band=band, pixscale_arcsec=pixscale_arcsec,
    )  # fmt: skip
    return check_header(header, crit, res)


def estimate_files(
    files: Sequence[Path],
    estimator: OnnxEstimator,
    *,
    average_cubes: bool = False,
    resample: bool = False,
    progress: Callable[[int], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> list[EstimateRow]:
    """Estimate every object frame (or focus-step average) of ``files``; backgrounds are skipped.

    Frames the daemon would reject for their band or pixel scale
    (:func:`daemon_verdict`) are still estimated, as the paper scores
    another camera's ramps, but ``warn`` is told, once per camera. Frames
    smaller than the model window raise :class:`CameraMismatchError`: the
    window cut would pad them with zeros.

    Parameters
    ----------
    files
        FITS files, in the order of the rows (a directory's in sorted order,
        :func:`expand_paths`).
    estimator
        The model.
    average_cubes
        Estimate each focus step once, from the background-removed average of
        its frames (:func:`service.steps.focus_steps`, steps found over the
        files of each directory, in the order of their first frame). The
        object frames are then held in memory until all files are read.
    resample
        Rebin frames of another band or pixel scale to the model's sampling
        and convert the focus to nm at their band, as the daemon does with
        ``model.resample`` (:mod:`service.sampling`; a camera it cannot
        convert raises :class:`~service.sampling.SamplingError`).
    progress
        Called with 1 after each file is read.
    warn
        Called with a one-line message for each camera the daemon would reject,
        for each directory whose backgrounds were taken with another
        filter, plate scale or exposure time than its object frames (they are
        subtracted all the same, as fits-frames.md says), and for each file
        (or focus step) with a NaN or infinite model output, which the daemon
        rejects (``nonfinite_estimate``): such a row has no estimate.

    Returns
    -------
    list of EstimateRow
        Estimates in nm RMS, one per frame, or one per focus step (None
        where the model's output was not finite).
    """
    masters = Masters()
    rows: list[EstimateRow] = []
    objects: list[FrameFile] = []
    warned: set[tuple[str, float, tuple[int, int]]] = set()
    warned_backgrounds: set[tuple[Path, tuple[str, float, tuple[int, int]], float]] = set()
    meta = estimator.metadata
    for path in files:
        # a background's pixels are read, and judged, where its directory's master is
        # built (Masters): read here as well, every background would be read twice
        if read_file_header(path).kind is FrameKind.OBJECT:
            f = read_frame_file(path)
            shape = (int(f.data.shape[1]), int(f.data.shape[2]))
            camera = (f.header.band, f.header.pixscale_arcsec, shape)
            if camera not in warned:
                warned.add(camera)
                _check_camera(path, f, meta, resample, warn)
            _check_pixel_range(path, f.data)
            try:
                masters.get(path.parent, shape)  # a background of the wrong shape: found now
            except BackgroundShapeError as exc:
                raise BackgroundShapeError(f"{path}: {exc}") from None
            setting = (path.parent.resolve(), camera, f.header.exptime_s)
            if setting not in warned_backgrounds:
                warned_backgrounds.add(setting)
                differ = masters.mismatch(path.parent, shape, f.header)
                if differ is not None and warn is not None:
                    where = path.parent if path.parent != Path() else Path.cwd()  # not "."
                    warn(
                        f"{path}: the backgrounds of {where} have {differ}; "
                        "they are subtracted all the same"
                    )
            if average_cubes:
                objects.append(f)
            else:
                truth = [f.focus_nm(i) for i in range(f.n_frames)]
                indices: list[int | str] = list(range(f.n_frames))
                rows += _estimate(f, f.data, indices, truth, estimator, masters, resample, warn)
        if progress is not None:
            progress(1)
    if average_cubes:
        rows = _estimate_steps(objects, estimator, masters, resample, warn)
    return rows


def _check_camera(
    path: Path,
    f: FrameFile,
    meta: ModelMetadata,
    resample: bool,
    warn: Callable[[str], None] | None,
) -> None:
    """Refuse frames smaller than the window; tell ``warn`` of a camera the daemon refuses."""
    h = f.header
    shape = (int(f.data.shape[1]), int(f.data.shape[2]))
    verdict = daemon_verdict(
        meta, band=h.band, pixscale_arcsec=h.pixscale_arcsec, shape=shape, resample=resample
    )
    if verdict == SHAPE:
        raise CameraMismatchError(
            f"{path}: frames of {shape[0]} x {shape[1]} px are smaller than the model's "
            f"window{' span' if resample else ''}, so the daemon would reject them (shape)"
        )
    if verdict is not None and warn is not None:
        warn(
            f"{path}: {h.band} frames at {h.pixscale_arcsec:.4g} arcsec/px, the model is "
            f"{meta.band} at {meta.pixscale_arcsec:.4g}: the daemon would reject them "
            f"({verdict})" + ("" if resample else "; --resample rebins them as model.resample does")
        )


def _check_pixel_range(path: Path, frames: npt.NDArray[Any]) -> None:
    """Refuse object frames the daemon rejects as ``pixel_range`` (one line naming the frame).

    A pixel beyond +-:data:`~service.frames.MAX_PIXEL_ADU` is no detector's,
    and a score over such a frame would cover one the loop never uses. The
    reader keeps them, as the writer widens such values: replayed, the daemon
    rejects them itself.
    """
    wild = out_of_range_rows(frames)
    if wild.any():
        raise FitsLayoutError(
            f"{path}: frame {int(np.flatnonzero(wild)[0])} has pixels beyond "
            f"+-2^{math.log2(MAX_PIXEL_ADU):g} ADU, "
            "which the daemon rejects (pixel_range)"
        )


def _estimate_steps(
    objects: Sequence[FrameFile],
    estimator: OnnxEstimator,
    masters: Masters,
    resample: bool,
    warn: Callable[[str], None] | None,
) -> list[EstimateRow]:
    """One row per focus step of the object files ``objects`` (see :func:`estimate_files`)."""
    focus: list[float | None] = []
    file_index: list[int] = []
    shapes: list[tuple[int, ...]] = []
    scope: list[tuple[Path, str, float]] = []
    for k, f in enumerate(objects):
        where = (f.path.parent.resolve(), f.header.band, f.header.pixscale_arcsec)
        for i in range(f.n_frames):
            focus.append(f.focus_nm(i))
            file_index.append(k)
            shapes.append(tuple(int(n) for n in f.data.shape[1:]))
            scope.append(where)
    n_frames = [f.n_frames for f in objects]
    rows: list[EstimateRow] = []
    for step in focus_steps(focus, file_index, shapes, scope=scope):
        held = step_parts(n_frames, step)
        parts = [objects[k].data[i] for k, i in held]
        frames = parts[0] if len(parts) == 1 else np.concatenate(parts)
        images = frames.astype(np.float64).mean(axis=0, keepdims=True)
        known = [focus[j] for j in step if focus[j] is not None]
        label: float | None = float(np.mean(known)) if known else None
        first = objects[held[0][0]]
        rows += _estimate(first, images, [CUBE_INDEX], [label], estimator, masters, resample, warn)
    return rows


def _estimate(
    f: FrameFile,
    images: npt.NDArray[Any],
    indices: Sequence[int | str],
    labels: Sequence[float | None],
    estimator: OnnxEstimator,
    masters: Masters,
    resample: bool,
    warn: Callable[[str], None] | None,
) -> list[EstimateRow]:
    """Rows for ``images`` (frames of ``f``'s camera and directory, or their average)."""
    meta = estimator.metadata
    shape = (int(images.shape[1]), int(images.shape[2]))
    bg = masters.get(f.path.parent, shape)
    res = None
    if resample:
        try:
            res = resampling_to_model(
                meta, frame_band=f.header.band, frame_pixscale_arcsec=f.header.pixscale_arcsec
            )
        except SamplingError as exc:
            raise SamplingError(f"{f.path}: {exc}") from None
    wins = preprocess_batch(images, window_px=meta.window_px, background=bg, resampling=res)
    raw = estimator.raw(wins)
    # the daemon's rule: a NaN or inf output rejects its frame (nonfinite_estimate), so
    # no such value reaches the guard's result, the CSV or the scores
    ok = np.isfinite(raw)
    if not ok.all() and warn is not None:
        what = "focus-step average" if indices[0] == CUBE_INDEX else "frames"
        warn(
            f"{f.path}: the model returns NaN or inf for {int((~ok).sum())} of {ok.size} "
            f"{what}, which the daemon rejects ({NONFINITE_ESTIMATE}): written without "
            "an estimate and not scored"
        )
    est = estimator.clip(raw)  # the guard acts in the model's units
    if res is not None:
        raw, est = raw * res.focus_scale, est * res.focus_scale
    return [
        EstimateRow(
            file=f.path.name,
            index=idx,
            estimate_nm=float(e) if good else None,
            raw_estimate_nm=float(r) if good else None,
            focus_nm=lab,
        )
        for idx, e, r, good, lab in zip(indices, est, raw, ok, labels, strict=True)
    ]


def write_csv(rows: Sequence[EstimateRow], path: Path) -> None:
    """Write the estimates atomically; ``focus_nm`` only when some row knows it.

    A row without an estimate (a non-finite model output) has empty
    ``estimate_nm`` and ``raw_estimate_nm`` cells, as an unknown ``focus_nm``.
    """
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
                    "" if r.estimate_nm is None else f"{r.estimate_nm:.3f}",
                    "" if r.raw_estimate_nm is None else f"{r.raw_estimate_nm:.3f}",
                ]
                if with_truth:
                    line.append("" if r.focus_nm is None else f"{r.focus_nm:.3f}")
                w.writerow(line)

    write_atomic(path, write)


def score_rows(rows: Sequence[EstimateRow]) -> tuple[Scores, Scores] | None:
    """Scores of the estimates and the raw estimates for rows with truth and an estimate.

    None if fewer than 2 such rows.
    """
    known = [r for r in rows if r.focus_nm is not None and r.estimate_nm is not None]
    if len(known) < 2:
        return None
    truth = np.array([r.focus_nm for r in known], dtype=np.float64)
    est = np.array([r.estimate_nm for r in known])
    raw = np.array([r.raw_estimate_nm for r in known])
    return score(est, truth), score(raw, truth)
