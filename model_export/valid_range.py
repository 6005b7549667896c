"""The model's valid range, and the test split of its training data.

The valid range is the interval of true focus over which the model's mean
response increases at every step, measured on a simulated ramp that extends
beyond the sodium range (several exposures per step, same camera as the
model): outside it an estimate cannot be trusted, since a larger focus
would give a smaller (or equal) answer. A step counts as a rise only where
it exceeds twice the standard error of the two steps' means
(:data:`~model_export.metrics.RISE_SIGMA`): near saturation a noise-level
difference does not show that the response still increases.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from model_export.data import DataError, Dataset, keys_in, load_dataset
from model_export.metrics import monotonic_range, step_stats
from model_export.resnet import FocusResNet
from model_export.train import predict


@dataclass(frozen=True)
class ValidRange:
    """The monotonic interval of a model's mean response on a ramp.

    Attributes
    ----------
    interval_nm
        ``(lo, hi)``, true focus, nm RMS.
    at_ramp_end
        Whether ``lo`` and ``hi`` are the ramp's own first and last steps: there
        the response still rose, and the range may go on beyond the ramp.
    """

    interval_nm: tuple[float, float]
    at_ramp_end: tuple[bool, bool]


def ramp_valid_range(
    model: FocusResNet,
    ramp_dir: str | os.PathLike[str],
    *,
    window_px: int,
    band: str,
    pixscale_arcsec: float,
) -> ValidRange:
    """Monotonic interval (nm) of ``model``'s mean response over a ramp directory.

    Parameters
    ----------
    model
        The trained network.
    ramp_dir
        A ramp of the model's own camera (``model-export valid-ramp`` with
        the ``--scenario`` and the overrides, such as ``--sampling``, that
        its training data was generated with).
    window_px, band, pixscale_arcsec
        The model's window and camera (its checkpoint's ``info``).

    Raises
    ------
    DataError
        The ramp was taken with another band or pixel scale: the model's
        response to it says nothing about its valid range.
    """
    ramp = load_dataset(ramp_dir, window_px=window_px)
    if ramp.band != band or not np.isclose(ramp.pixscale_arcsec, pixscale_arcsec, rtol=1e-3):
        raise DataError(
            f"{ramp_dir}: a ramp in {ramp.band} at {ramp.pixscale_arcsec:.4f} arcsec/px, but the "
            f"model is for {band} at {pixscale_arcsec:.4f} arcsec/px (use a ramp of its camera: "
            "model-export valid-ramp with the --scenario and overrides of its data)"
        )
    pred = predict(model, ramp.windows)[:, 0]
    steps, means, sems = step_stats(ramp.focus_nm, pred)
    lo, hi = monotonic_range(steps, means, sems)
    return ValidRange((lo, hi), (lo == float(steps[0]), hi == float(steps[-1])))


def test_split(ckpt: dict[str, Any], data_dir: str | os.PathLike[str]) -> Dataset:
    """The exposures of ``data_dir`` in the checkpoint's test split: all of them, or an error.

    The test metrics stored in the model are only the test split's if
    ``data_dir`` is the data set the checkpoint was trained on (or a copy):
    the same camera, the same ``SCENARIO`` and every recorded test batch.
    Another camera's or scenario's set generated with the same seed repeats
    the test batches' atmospheres, and a partial copy holds only some of
    them; either would be recorded as "the test split".

    Raises
    ------
    DataError
        One line naming what differs.
    """
    info = ckpt["info"]
    entry = info["data"][-1]
    ds = load_dataset(data_dir, window_px=int(info["window_px"]))
    if ds.source != entry["source"] and not set(entry["seeds"]) & set(ds.seed.tolist()):
        raise DataError(f"{data_dir} is not the data set the checkpoint was trained on")
    band, pix = info.get("band"), info.get("pixscale_arcsec")
    if (
        band is not None
        and pix is not None
        and (ds.band != band or not np.isclose(ds.pixscale_arcsec, float(pix), rtol=1e-3))
    ):
        raise DataError(
            f"{data_dir}: frames in {ds.band} at {ds.pixscale_arcsec:.4f} arcsec/px, but the "
            f"checkpoint was trained in {band} at {float(pix):.4f} arcsec/px: not its test split"
        )
    scen = entry.get("header_scenario") or ""
    if scen and ds.scenario and ds.scenario != scen:
        raise DataError(
            f"{data_dir}: a {ds.scenario} data set, but the checkpoint was trained on {scen} "
            "data: not its test split"
        )
    keys = np.asarray(entry["test_keys"], dtype=np.int64).reshape(-1, 2)
    k = ds.keys()
    found = keys_in(keys, np.unique(k, axis=0))
    if not found.all():
        raise DataError(
            f"{data_dir}: holds {int(found.sum())} of the checkpoint's {len(keys)} test "
            "batches; the test metrics need all of them"
        )
    return ds.subset(keys_in(k, keys))
