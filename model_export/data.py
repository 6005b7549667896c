"""Load a simulated data set, cut the model's windows, and split it by batch.

Every window comes from :func:`service.window.preprocess_batch` with the
master background of the directory's background files of the same frame
shape (one master per shape, built and checked as ``focusloop estimate``
does, :func:`service.masters.master_for_shape`), exactly as the daemon does
it. A ramp read with ``average_cubes`` gives one window per focus step
(:func:`service.steps.focus_steps`: the frames with the same focus to
1e-3 nm, whichever files hold them), the paper's on-bench scoring.
Every object frame needs a finite true focus: a frame without one would
poison training and scores, so it is a :class:`DataError`.

Exposures of one simulation batch share an atmosphere, so the 80/20
train/test split is made over the ``BATCH`` column, never over exposures;
the validation split used for model selection is carved out of the training
batches only.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from service.fitsfiles import FitsLayoutError, FrameFile
from service.fitsread import split_directory
from service.manifests import unfinished_manifest
from service.masters import BackgroundShapeError, background_mismatch, master_for_shape
from service.model_meta import ModelMetadata
from service.sampling import Resampling, SamplingError, resampling_to_model
from service.steps import focus_steps, step_parts
from service.window import preprocess_batch

# Windows: 1.5 arcsec at 1/3 Nyquist in H (32 px of 46.7 mas), as the daemon's
# spec; at Nyquist (15.6 mas) 48 px = 0.75 arcsec holds the defocused core
# (blur radius about 0.26 arcsec at 1000 nm RMS) at a reasonable cost.
WINDOW_UNDERSAMPLED_PX = 32
WINDOW_NYQUIST_PX = 48
NYQUIST_LIMIT_ARCSEC = 0.03


def _check_frames_hold_window(objs: Sequence[FrameFile], span_px: int) -> None:
    """Refuse frames smaller than the model window (or, resampled, its span), px.

    The window cut would pad them with zeros, and the daemon rejects such
    frames (``shape``): a model trained or scored on them could never run.
    """
    for f in objs:
        ny, nx = int(f.data.shape[1]), int(f.data.shape[2])
        if min(ny, nx) < span_px:
            raise DataError(
                f"{f.path}: frames of {ny} x {nx} px are smaller than the model's "
                f"{span_px} px window, so the daemon would reject them (shape): a model "
                f"window of {min(ny, nx)} px or less (train --window), or larger frames"
            )


def default_window_px(pixscale_arcsec: float) -> int:
    """The model window for a detector pixel scale (arcsec/px)."""
    if pixscale_arcsec < NYQUIST_LIMIT_ARCSEC:
        return WINDOW_NYQUIST_PX
    return WINDOW_UNDERSAMPLED_PX


@dataclass(frozen=True)
class Dataset:
    """Preprocessed windows and their truth.

    Attributes
    ----------
    windows
        ``(n, 1, w, w)`` float32, background-subtracted ADU.
    focus_nm
        True focus (Noll Z4), nm RMS.
    astig_nm
        True astigmatism (``ASTIGNM``), nm RMS; NaN where absent.
    batch
        Simulation batch of each exposure.
    seed
        Data set seed of each exposure (``SEED``; -1 where absent).
    band, pixscale_arcsec
        Camera of the data set.
    read_noise_adu
        Read noise of the camera, ADU (0 for noiseless scenarios).
    gain_e_per_adu
        Gain of the camera, e-/ADU.
    scenario
        ``SCENARIO`` header keyword, if the writer gave one.
    source
        Resolved path of the directory.
    focus_scale
        Factor from the model's focus to nm at this data set's band, when the
        windows were rebinned to another model's sampling
        (:func:`service.sampling.resampling_for`); 1 otherwise.
    background_mismatch
        What differs between the directory's backgrounds and its object
        frames (filter, plate scale, exposure time:
        :func:`service.masters.background_mismatch`), for the commands to
        warn of; None when they agree. They are subtracted all the same.
    """

    windows: npt.NDArray[np.float32]
    focus_nm: npt.NDArray[np.float64]
    astig_nm: npt.NDArray[np.float64]
    batch: npt.NDArray[np.int64]
    seed: npt.NDArray[np.int64]
    band: str
    pixscale_arcsec: float
    read_noise_adu: float = 0.0
    gain_e_per_adu: float = 1.0
    scenario: str | None = None
    source: str = ""
    focus_scale: float = 1.0
    background_mismatch: str | None = None

    def __len__(self) -> int:
        return int(self.focus_nm.shape[0])

    def subset(self, mask: npt.NDArray[np.bool_]) -> Dataset:
        """The exposures where ``mask`` is True; every per-set field is kept."""
        return dataclasses.replace(
            self,
            windows=self.windows[mask],
            focus_nm=self.focus_nm[mask],
            astig_nm=self.astig_nm[mask],
            batch=self.batch[mask],
            seed=self.seed[mask],
        )

    def keys(self) -> npt.NDArray[np.int64]:
        """``(n, 2)`` (seed, batch) pairs: what identifies an atmosphere."""
        return np.stack([self.seed, self.batch], axis=1)


class DataError(ValueError):
    """A data set directory that cannot be used (one-line message)."""


def _column(f: FrameFile, name: str, default: float) -> npt.NDArray[np.float64]:
    col = f.table.get(name)
    if col is None:
        return np.full(f.n_frames, default, dtype=np.float64)
    if col.ndim != 1 or col.dtype.kind not in "iuf":
        raise DataError(f"{f.path}: FRAMES column {name} is not one number per frame")
    return np.asarray(col, dtype=np.float64)


def _integer_column(f: FrameFile, name: str, default: int) -> npt.NDArray[np.int64]:
    """An integer column (``BATCH``, ``SEED``); NaN or a fraction is a :class:`DataError`."""
    col = _column(f, name, default)
    bad = np.flatnonzero(~(np.isfinite(col) & (col == np.round(col)) & (np.abs(col) < 2.0**63)))
    if bad.size:
        raise DataError(f"{f.path}: frame {int(bad[0])} has {name} {col[bad[0]]}, not an integer")
    return col.astype(np.int64)


def _focus(f: FrameFile) -> npt.NDArray[np.float64]:
    """True focus of every frame of ``f``, nm RMS; :class:`DataError` where one is unknown.

    Read by :meth:`~service.fitsfiles.FrameFile.focus_nm`, as every reader
    does (an infinite value is refused there); here an unknown one (NaN, or
    no ``FOCUSNM`` at all) is an error too.
    """
    if "FOCUSNM" not in f.table and f.header.focus_nm is None:
        raise DataError(f"{f.path}: no FOCUSNM (table column or header): not labelled data")
    try:
        focus = f.focus_column()
    except FitsLayoutError as exc:
        raise DataError(str(exc)) from None
    bad = np.flatnonzero(np.isnan(focus))
    if bad.size:
        raise DataError(
            f"{f.path}: frame {int(bad[0])} has FOCUSNM nan (no true focus): not labelled data"
        )
    return focus


def _masters(
    directory: Path, backgrounds: list[FrameFile], objects: list[FrameFile]
) -> dict[tuple[int, ...], npt.NDArray[np.float32] | None]:
    """The master background of each object frame shape (None: the directory has no backgrounds).

    One master per shape, by ``service.masters.master_for_shape``, the rule
    ``focusloop estimate`` applies. An object file whose shape no background
    has, while there are backgrounds, is a :class:`DataError` naming the file
    and both shapes; an unusable master, one naming the background files.
    """
    masters: dict[tuple[int, ...], npt.NDArray[np.float32] | None] = {}
    for f in objects:
        shape = tuple(f.data.shape[1:])
        if shape in masters:
            continue
        try:
            masters[shape] = master_for_shape(backgrounds, shape, directory)
        except BackgroundShapeError as exc:
            raise DataError(f"{f.path}: {exc}") from None
        except FitsLayoutError as exc:  # names the background files: they are the problem
            raise DataError(str(exc)) from None
    return masters


_Labels = tuple[
    list[npt.NDArray[np.float64]],
    list[npt.NDArray[np.float64]],
    list[npt.NDArray[np.int64]],
    list[npt.NDArray[np.int64]],
]
"""Per-file (or per-step) true focus (nm), astigmatism (nm), ``BATCH`` and ``SEED``."""


def _object_files(d: Path) -> tuple[list[FrameFile], list[FrameFile]]:
    """The (background, object) files of a finished data set; :class:`DataError` if none."""
    if not d.is_dir():
        raise DataError(f"data directory {d} does not exist")
    unfinished = unfinished_manifest(d)
    if unfinished is not None:
        raise DataError(
            f"{d}: {unfinished.name} says the run that wrote it was interrupted "
            "(complete: false); rerun the same command to finish it"
        )
    bgs, objs = split_directory(d)
    if not objs:
        raise DataError(
            f"{d}: no OBJECT frames" + (" (only backgrounds)" if bgs else " (no FITS files)")
        )
    return bgs, objs


def _common_sampling(objs: Sequence[FrameFile]) -> tuple[str, float]:
    """The band and pixel scale (arcsec/px) every object file shares; :class:`DataError` if not."""
    band, pixscale = objs[0].header.band, objs[0].header.pixscale_arcsec
    for f in objs[1:]:
        if f.header.band != band or not np.isclose(f.header.pixscale_arcsec, pixscale):
            raise DataError(f"{f.path}: band/pixel scale differ from {objs[0].path}")
    return band, pixscale


def _window_sampling(
    d: Path,
    *,
    window_px: int | None,
    resample_to: ModelMetadata | None,
    band: str,
    pixscale_arcsec: float,
) -> tuple[int, Resampling | None]:
    """The window side (px) and the resampling to ``resample_to``'s sampling (None: none)."""
    w = window_px or default_window_px(pixscale_arcsec)
    if resample_to is None:
        return w, None
    try:
        resampling = resampling_to_model(
            resample_to, frame_band=band, frame_pixscale_arcsec=pixscale_arcsec
        )
    except SamplingError as exc:
        raise DataError(f"{d}: {exc}") from None
    return resample_to.window_px, resampling


def _labels(objs: Sequence[FrameFile]) -> _Labels:
    """Every object file's true focus (nm), astigmatism (nm), ``BATCH`` and ``SEED`` columns."""
    focus = [_focus(f) for f in objs]
    astig = [_column(f, "ASTIGNM", np.nan) for f in objs]
    batch = [_integer_column(f, "BATCH", i) for i, f in enumerate(objs)]
    seed = [_integer_column(f, "SEED", -1) for f in objs]
    return focus, astig, batch, seed


def _frame_windows(
    objs: Sequence[FrameFile],
    masters: Mapping[tuple[int, ...], npt.NDArray[np.float32] | None],
    *,
    window_px: int,
    resampling: Resampling | None,
) -> list[npt.NDArray[np.float32]]:
    """One window per object frame, file by file, each file with its shape's master."""
    windows = []
    for f in objs:
        bg = masters[tuple(f.data.shape[1:])]
        data = f.data.astype(np.float32)
        windows.append(
            preprocess_batch(data, window_px=window_px, background=bg, resampling=resampling)
        )
    return windows


def _step_windows(
    objs: list[FrameFile],
    masters: Mapping[tuple[int, ...], npt.NDArray[np.float32] | None],
    labels: _Labels,
    *,
    window_px: int,
    resampling: Resampling | None,
) -> tuple[list[npt.NDArray[np.float32]], _Labels]:
    """One window per focus step (its frames' average) and the step's labels (see load_dataset)."""
    focus, astig, batch, seed = labels
    # one sample per focus step, from whichever files hold its frames
    truth_all, astig_all = np.concatenate(focus), np.concatenate(astig)
    batch_all, seed_all = np.concatenate(batch), np.concatenate(seed)
    n_frames = [f.n_frames for f in objs]
    owner = np.repeat(np.arange(len(objs)), n_frames)
    steps = focus_steps(
        truth_all.tolist(), owner.tolist(), [tuple(objs[k].data.shape[1:]) for k in owner]
    )
    windows = []
    focus, astig, batch, seed = [], [], [], []
    for step in steps:
        where = step_parts(n_frames, step)
        data = np.concatenate([objs[k].data[i].astype(np.float32) for k, i in where]).mean(
            axis=0, keepdims=True
        )
        bg = masters[tuple(objs[where[0][0]].data.shape[1:])]
        windows.append(
            preprocess_batch(data, window_px=window_px, background=bg, resampling=resampling)
        )
        focus.append(truth_all[step].mean(keepdims=True))
        astig.append(astig_all[step].mean(keepdims=True))
        batch.append(batch_all[step[:1]])
        seed.append(seed_all[step[:1]])
    return windows, (focus, astig, batch, seed)


def _mismatch(bgs: Sequence[FrameFile], objs: Sequence[FrameFile]) -> str | None:
    """How the backgrounds differ from the object frames' settings (None: they match)."""
    settings = {(f.data.shape[1:], f.header.exptime_s): f.header for f in objs}
    mismatch = {background_mismatch(bgs, shape, fh) for (shape, _), fh in settings.items()}
    return "; ".join(sorted(m for m in mismatch if m)) or None


def load_dataset(
    directory: str | os.PathLike[str],
    *,
    window_px: int | None = None,
    average_cubes: bool = False,
    resample_to: ModelMetadata | None = None,
) -> Dataset:
    """Read a ``fits-frames.md`` directory and preprocess every object frame.

    Parameters
    ----------
    directory
        Data set or ramp directory.
    window_px
        Model window side, pixels; default :func:`default_window_px`.
    average_cubes
        Replace each focus step by the average of its frames (the paper's
        on-bench ramp method: one estimate per focus step from the
        background-removed average of its shots). The steps are
        :func:`service.steps.focus_steps` over the directory's object
        frames, in the order of their first frame; the label is the mean
        true focus of the step's frames, ``ASTIGNM`` their mean, ``BATCH``
        and ``SEED`` those of its first frame.
    resample_to
        A model whose sampling the windows are rebinned to when the data
        set's band or pixel scale differ (:mod:`service.sampling`); its
        window size replaces ``window_px``. The returned
        :attr:`Dataset.focus_scale` converts the model's focus to this band.
    """
    d = Path(directory)
    bgs, objs = _object_files(d)
    band, pixscale = _common_sampling(objs)
    w, resampling = _window_sampling(
        d, window_px=window_px, resample_to=resample_to, band=band, pixscale_arcsec=pixscale
    )
    _check_frames_hold_window(objs, resampling.span_px if resampling is not None else w)
    masters = _masters(d, bgs, objs)
    labels = _labels(objs)
    if average_cubes:
        windows, labels = _step_windows(objs, masters, labels, window_px=w, resampling=resampling)
    else:
        windows = _frame_windows(objs, masters, window_px=w, resampling=resampling)
    focus, astig, batch, seed = labels
    h = objs[0].header
    gain = 1.0 if h.gain_e_per_adu is None else h.gain_e_per_adu  # > 0: GAIN 0 is refused
    rdn_adu = (h.rdnoise_e or 0.0) / gain  # e- -> ADU
    scen = h.extra.get("SCENARIO")
    return Dataset(
        windows=np.concatenate(windows),
        focus_nm=np.concatenate(focus),
        astig_nm=np.concatenate(astig),
        batch=np.concatenate(batch),
        seed=np.concatenate(seed),
        band=band,
        pixscale_arcsec=float(pixscale),
        read_noise_adu=float(rdn_adu),
        gain_e_per_adu=float(gain),
        scenario=str(scen).strip() if scen is not None else None,
        source=str(d.resolve()),
        focus_scale=resampling.focus_scale if resampling is not None else 1.0,
        background_mismatch=_mismatch(bgs, objs),
    )


class SplitConfig(BaseModel):
    """How a data set is split by simulation batch.

    Attributes
    ----------
    test_fraction
        Fraction of the batches held out for the test split (never trained on
        nor used for selection).
    val_fraction
        Fraction of the remaining (training) batches used for validation
        (early stopping and checkpoint choice).
    seed
        Seed of the permutation of the batch ids.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    test_fraction: float = Field(default=0.2, gt=0, lt=1)
    val_fraction: float = Field(default=0.1, gt=0, lt=1)
    seed: int = 0


@dataclass(frozen=True)
class Split:
    """Batch ids of each split (sorted)."""

    train: tuple[int, ...]
    val: tuple[int, ...]
    test: tuple[int, ...]


def split_batches(
    batch_ids: npt.ArrayLike, config: SplitConfig, fixed: Mapping[int, str] | None = None
) -> Split:
    """Deterministic train/val/test split of the distinct batch ids.

    Needs at least 3 batches; each split gets at least one. ``fixed`` maps
    batch ids to the split (``"train"``, ``"val"`` or ``"test"``) they must
    keep: a curriculum stage's batches that an earlier stage already split
    (the same atmospheres), so that no test batch of the final stage was
    trained or selected on before, and no earlier test batch is trained on
    now. The other ids are drawn as without it, filling each split up to
    its fraction of all the ids; without ``fixed`` the split depends only
    on the ids and the seed.
    """
    ids = np.unique(np.asarray(batch_ids, dtype=np.int64))
    if ids.size < 3:
        raise DataError(f"need at least 3 simulation batches to split, got {ids.size}")
    known = set(ids.tolist())
    fixed = {int(k): v for k, v in (fixed or {}).items() if int(k) in known}
    bad = sorted({v for v in fixed.values()} - {"train", "val", "test"})
    if bad:
        raise ValueError(f"fixed splits must be train, val or test, got {bad}")
    free = np.asarray([i for i in ids.tolist() if i not in fixed], dtype=np.int64)
    perm = np.random.default_rng(config.seed).permutation(free)
    n_test = min(max(1, round(config.test_fraction * ids.size)), ids.size - 2)
    n_val = min(max(1, round(config.val_fraction * (ids.size - n_test))), ids.size - n_test - 1)
    kept = {role: [i for i, r in fixed.items() if r == role] for role in ("train", "val", "test")}
    take_test = max(0, n_test - len(kept["test"]))
    take_val = max(0, n_val - len(kept["val"]))
    test = [*kept["test"], *perm[:take_test].tolist()]
    val = [*kept["val"], *perm[take_test : take_test + take_val].tolist()]
    train = [*kept["train"], *perm[take_test + take_val :].tolist()]
    for name, part in (("test", test), ("val", val), ("train", train)):
        if not part:
            raise DataError(
                f"no simulation batch left for the {name} split: an earlier stage's split "
                f"took all {ids.size} (give this stage's data set its own generate --seed)"
            )

    def as_tuple(a: list[int]) -> tuple[int, ...]:
        return tuple(sorted(int(v) for v in a))

    return Split(train=as_tuple(train), val=as_tuple(val), test=as_tuple(test))


def keys_in(keys: npt.ArrayLike, table: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """Mask over the ``(n, 2)`` (seed, batch) ``keys``: which rows appear in ``table``."""
    k = np.asarray(keys, dtype=np.int64).reshape(-1, 2)
    t = np.asarray(table, dtype=np.int64).reshape(-1, 2)
    return (k[:, None, :] == t[None, :, :]).all(axis=2).any(axis=1)


def in_batches(ds: Dataset, batches: tuple[int, ...]) -> npt.NDArray[np.bool_]:
    """Mask of the exposures whose batch is in ``batches``."""
    return np.isin(ds.batch, np.asarray(batches, dtype=np.int64))
