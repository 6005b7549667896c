"""The model's valid range, and the test split of its training data.

The valid range is the interval of true focus over which the model's mean
response strictly increases, measured on a simulated ramp that extends
beyond the sodium range (several exposures per step, same camera as the
model): outside it an estimate cannot be trusted, since a larger focus
would give a smaller (or equal) answer.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from model_export.data import DataError, Dataset, load_dataset
from model_export.metrics import monotonic_range, step_means
from model_export.resnet import FocusResNet
from model_export.train import predict


def ramp_valid_range(
    model: FocusResNet,
    ramp_dir: str | os.PathLike[str],
    *,
    window_px: int,
    band: str,
    pixscale_arcsec: float,
) -> tuple[float, float]:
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
    steps, means = step_means(ramp.focus_nm, predict(model, ramp.windows)[:, 0])
    return monotonic_range(steps, means)


def test_split(ckpt: dict[str, Any], data_dir: str | os.PathLike[str]) -> Dataset:
    """The exposures of ``data_dir`` in the checkpoint's test split (same data set only)."""
    entry = ckpt["info"]["data"][-1]
    ds = load_dataset(data_dir, window_px=int(ckpt["info"]["window_px"]))
    if ds.source != entry["source"] and not set(entry["seeds"]) & set(ds.seed.tolist()):
        raise DataError(f"{data_dir} is not the data set the checkpoint was trained on")
    keys = np.asarray(entry["test_keys"], dtype=np.int64).reshape(-1, 2)
    k = ds.keys()
    mask = (k[:, None, :] == keys[None, :, :]).all(axis=2).any(axis=1)
    if not mask.any():
        raise DataError(f"{data_dir}: none of the checkpoint's test batches found")
    return ds.subset(mask)
