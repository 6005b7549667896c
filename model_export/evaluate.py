"""Score an exported model on a data set or a ramp, as the paper's Table 4.

Data sets are scored per exposure; ramps (``average_cubes``) per focus step,
from the background-removed average of the step's shots, and reported both
raw and with the mean error removed. Exposures from the model's own
training or validation batches (of any stage, recognised by their
simulation batch, whatever the data set) are always excluded. Scoring the
training directory thus scores every batch the model never trained or
selected on: its recorded test split, and any batches added since, which
the report counts apart (``n_recorded_test``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import numpy.typing as npt

from model_export.data import Dataset, keys_in, load_dataset
from model_export.export import predict_onnx
from model_export.metrics import (
    RISE_SIGMA,
    Scores,
    SpreadCut,
    monotonic_range,
    score,
    spread_cuts,
    step_stats,
)
from model_export.plots import plot_prediction, plot_residuals, plot_spread_cuts
from model_export.report_json import PREDICTIONS_FILE, REPORT_FILE, write_json_report
from service.atomic import write_atomic
from service.model_meta import ASTIG_OUTPUT, FOCUS_SD_OUTPUT, ModelMetadata, ModelMetadataError

if TYPE_CHECKING:
    import onnxruntime as ort


@dataclass(frozen=True)
class Evaluation:
    """Truth, estimates and scores of one evaluation."""

    true_nm: npt.NDArray[np.float64]
    pred_nm: npt.NDArray[np.float64]
    scores: Scores
    n_excluded: int
    monotonic_range_nm: tuple[float, float] | None
    astig_scores: Scores | None = None  # a model with an astigmatism output, on labelled data
    # a model that reports its own uncertainty (bins head): it, nm RMS, and the
    # scores of the frames kept below each limit
    spread_nm: npt.NDArray[np.float64] | None = None
    spread_cuts: tuple[SpreadCut, ...] = ()
    # scored exposures in the model's recorded test split (the last stage's)
    n_recorded_test: int = 0
    # how a step of monotonic_range_nm counted as a rise (MONOTONIC_RULES)
    monotonic_rule: str | None = None


# The rule behind ``monotonic_range_nm``. Several windows per step give the
# valid range's rule; one window per step (an averaged ramp) has no standard
# error, so any rise counts there, and the range is not comparable with the
# model's recorded valid range.
RULE_SE: Final = f"rise beyond {RISE_SIGMA:g} standard errors of the step means"
RULE_ANY: Final = "any rise (one window per step: no standard error)"
MONOTONIC_RULES: Final = (RULE_SE, RULE_ANY)


def training_keys(meta: ModelMetadata, ds: Dataset) -> npt.NDArray[np.int64]:
    """``(k, 2)`` (seed, batch) pairs of ``ds`` that the model trained or selected on.

    A key is a simulation batch's own derived seed and its index: the
    batch's atmosphere and focus labels follow from it alone, whatever the
    scenario or camera. So the training and validation keys of every stage
    of the recipe are excluded from any data set that holds them: an S8
    set generated with the S4 training set's ``--seed`` repeats its
    atmospheres and labels at another magnitude, and scoring those would
    score the training data.
    """
    keys: list[list[int]] = []
    for entry in meta.recipe.get("data", []):
        keys += list(entry.get("train_keys", [])) + list(entry.get("val_keys", []))
    if not keys:
        return np.zeros((0, 2), dtype=np.int64)
    used = np.asarray(keys, dtype=np.int64).reshape(-1, 2)
    return used[keys_in(used, np.unique(ds.keys(), axis=0))]


def recorded_test_count(meta: ModelMetadata, ds: Dataset) -> int:
    """Exposures of ``ds`` in the model's recorded test split (its last stage's test keys)."""
    entries = meta.recipe.get("data", [])
    if not entries or len(ds) == 0:
        return 0
    return int(keys_in(ds.keys(), entries[-1].get("test_keys", [])).sum())


def exclude_training(ds: Dataset, meta: ModelMetadata) -> tuple[Dataset, int]:
    """Drop exposures of the model's training/validation batches; returns (kept, n dropped)."""
    keys = training_keys(meta, ds)
    if keys.size == 0:
        return ds, 0
    used = keys_in(ds.keys(), keys)
    return ds.subset(~used), int(used.sum())


def open_model(
    model_path: str | os.PathLike[str], *, threads: int = 2
) -> tuple[ort.InferenceSession, ModelMetadata]:
    """An onnxruntime session of a focusloop model, checked as the daemon checks it.

    The same checks as :func:`service.estimator.load_model` (a loadable ONNX
    file, valid metadata, the input and output the metadata names), so that
    a model that evaluates is one the daemon accepts, and a bad one is
    refused before any data is loaded.

    Raises
    ------
    ModelMetadataError
        One line naming the file.
    """
    from service.estimator import ModelLoadError, load_model

    try:
        loaded = load_model(
            Path(model_path), sha256_pin=None, intra_op_threads=threads, inter_op_threads=1
        )
    except ModelLoadError as exc:
        # load_model names the daemon's config key; here the file is a flag's
        raise ModelMetadataError(str(exc).removeprefix("model.path: ")) from None
    return loaded.session, loaded.meta


def evaluate(
    model_path: str | os.PathLike[str],
    data_dir: str | os.PathLike[str],
    *,
    average_cubes: bool = False,
    resample: bool = False,
    first: int | None = None,
    threads: int = 2,
) -> tuple[Evaluation, ModelMetadata, Dataset]:
    """Estimate every exposure (or step average) of ``data_dir`` and score it.

    With ``resample``, frames of another band or pixel scale are rebinned to
    the model's sampling and its focus converted to nm at the data's band
    (:mod:`service.sampling`), as the daemon does with ``model.resample``.
    With ``first``, only the directory's first ``first`` exposures (in file
    order, before the training batches are excluded) are scored: those
    ``sim-bench bound --exposures`` observes for the same scenario and seed.
    """
    sess, meta = open_model(model_path, threads=threads)
    ds = load_dataset(
        data_dir,
        window_px=meta.window_px,
        average_cubes=average_cubes,
        resample_to=meta if resample else None,
    )
    if first is not None:
        if first < 1:
            raise ValueError(f"first must be at least 1, got {first}")
        ds = ds.subset(np.arange(len(ds)) < first)
    ds, n_excluded = exclude_training(ds, meta)
    if len(ds) == 0:
        raise ValueError(f"{data_dir}: every exposure was used in training or validation")
    # model nm -> nm at the data's band, every column (the spread is nm too)
    out = predict_onnx(sess, ds.windows) * ds.focus_scale
    pred = out[:, 0]
    steps, means, sems = step_stats(ds.focus_nm, pred)
    mono: tuple[float, float] | None = None
    rule: str | None = None
    is_ramp = average_cubes or repeats_labels(ds.focus_nm)
    if is_ramp and steps.size >= 2 and steps[0] <= 0.0 <= steps[-1]:
        try:
            mono = monotonic_range(steps, means, sems)
        except ValueError:
            mono = None  # not increasing across 0: no valid interval
        else:
            rule = RULE_SE if len(ds) > steps.size and not average_cubes else RULE_ANY
    astig = None
    if meta.outputs[1:2] == (ASTIG_OUTPUT,) and np.isfinite(ds.astig_nm).all():
        astig = score(ds.astig_nm, out[:, 1])
    spread: npt.NDArray[np.float64] | None = None
    cuts: tuple[SpreadCut, ...] = ()
    if FOCUS_SD_OUTPUT in meta.outputs:
        spread = out[:, meta.outputs.index(FOCUS_SD_OUTPUT)]
        cuts = tuple(spread_cuts(ds.focus_nm, pred, spread))
    scores = score(ds.focus_nm, pred)
    ev = Evaluation(
        ds.focus_nm,
        pred,
        scores,
        n_excluded,
        mono,
        astig,
        spread,
        cuts,
        n_recorded_test=recorded_test_count(meta, ds),
        monotonic_rule=rule,
    )
    return ev, meta, ds


def repeats_labels(true_nm: npt.ArrayLike) -> bool:
    """Whether some true focus values repeat exactly: the shots of a ramp's steps.

    The continuous labels of a data set never repeat exactly, though two of
    thousands may fall within :func:`~model_export.metrics.step_means`'
    rounding, so the test is on the exact values.
    """
    t = np.asarray(true_nm, dtype=np.float64)
    return bool(np.unique(t).size < t.size)


def write_report(
    out_dir: str | os.PathLike[str],
    ev: Evaluation,
    meta: ModelMetadata,
    ds: Dataset,
    *,
    label: str,
    extra: dict[str, Any] | None = None,
) -> Path:
    """``report.json`` plus ``eval_<label>_prediction.png`` and ``eval_<label>_residuals.png``.

    A report already in ``out_dir`` is replaced whole: the plots of its label
    that this one does not write are removed once the new ``report.json`` is
    in place, so that a directory never holds plots of two reports.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    before = _report_plots(out)
    s = ev.scores
    title = (
        f"{label}: model {meta.name}\n"
        f"R$^2$ {s.r2:.3f}, RMSE {s.rmse_nm:.1f} nm (mean removed: {s.rmse_mean_removed_nm:.1f} nm)"
    )
    plots = _plot_names(label)
    plot_prediction(
        ev.true_nm, ev.pred_nm, out / plots["prediction"],
        title=title, valid_range_nm=meta.valid_range_nm,
    )  # fmt: skip
    plot_residuals(ev.true_nm, ev.pred_nm, out / plots["residuals"], title=title)
    written = [plots["prediction"], plots["residuals"]]
    if ev.spread_cuts:
        plot_spread_cuts(ev.spread_cuts, out / plots["spread"], title=title)
        written.append(plots["spread"])
    report = {
        "label": label,
        "model": meta.name,
        "model_scenario": meta.scenario,
        "model_band": meta.band,
        "model_pixscale_arcsec": meta.pixscale_arcsec,
        "data_band": ds.band,
        "data_pixscale_arcsec": ds.pixscale_arcsec,
        "focus_scale": ds.focus_scale,
        "n_excluded_training": ev.n_excluded,
        "n_recorded_test": ev.n_recorded_test,
        "scores": s.as_dict(),
        "astig_scores": ev.astig_scores.as_dict() if ev.astig_scores is not None else None,
        "spread_cuts": [c.as_dict() for c in ev.spread_cuts] or None,
        "monotonic_range_nm": list(ev.monotonic_range_nm) if ev.monotonic_range_nm else None,
        "monotonic_rule": ev.monotonic_rule,
        "valid_range_nm": list(meta.valid_range_nm),
        "plots": written,
        **(extra or {}),
    }
    path = out / REPORT_FILE
    write_atomic(out / PREDICTIONS_FILE, lambda tmp: _savez(tmp, ev, ds))
    # last and atomic: a report.json means the whole report is there
    write_json_report(path, report)
    for stale in sorted(before - set(written)):
        (out / stale).unlink(missing_ok=True)
    return path


def _plot_names(label: str) -> dict[str, str]:
    """The file names of a report's plots, by kind."""
    return {kind: f"eval_{label}_{kind}.png" for kind in ("prediction", "residuals", "spread")}


def _report_plots(out: Path) -> set[str]:
    """The plots of the report already in ``out`` (none: no report of ours there)."""
    try:
        old = json.loads((out / REPORT_FILE).read_text())
    except (OSError, ValueError):
        return set()
    label = old.get("label") if isinstance(old, dict) else None
    if not isinstance(label, str) or not label:
        return set()
    # a report.json edited by hand must not name files outside ``out`` for removal
    names = [n for n in _plot_names(label).values() if Path(n).name == n]
    return {name for name in names if _is_file(out / name)}


def _is_file(path: Path) -> bool:
    """``path.is_file()``, False where the name itself is unusable (too long, a NUL)."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def _savez(path: Path, ev: Evaluation, ds: Dataset) -> None:
    """Per-exposure truth and estimates, with each exposure's seed and batch.

    The seed and batch let ``model-export compare`` check that two reports
    scored the same exposures.
    """
    arrays: dict[str, Any] = {
        "true_nm": ev.true_nm,
        "pred_nm": ev.pred_nm,
        "seed": ds.seed,
        "batch": ds.batch,
    }
    if ev.spread_nm is not None:
        arrays["spread_nm"] = ev.spread_nm
    # through a file object: np.savez would append .npz to the temporary name
    with open(path, "wb") as f:
        np.savez(f, **arrays)
