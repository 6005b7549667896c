"""Build the :class:`service.model_meta.ModelMetadata` of an exported model."""

from __future__ import annotations

import datetime as dt
from typing import Any

from service.model_meta import (
    ASTIG_OUTPUT,
    FOCUS_OUTPUT,
    FOCUS_SD_OUTPUT,
    ModelMetadata,
)


def _dataset_seed(entry: dict[str, Any]) -> int | None:
    """The ``--seed`` a training data set was generated with, as the stage recorded it.

    :func:`model_export.stage.run_stage` reads it from the data's manifest
    when it trains (None: no manifest of ours), so the export reads no file.
    """
    seed = entry.get("dataset_seed")
    return None if seed is None else int(seed)


def metadata_from_checkpoint(
    ckpt: dict[str, Any],
    *,
    name: str,
    metrics: dict[str, float],
    valid_range_nm: tuple[float, float],
    git_revision: str,
    created_utc: dt.datetime,
    extra_recipe: dict[str, Any] | None = None,
) -> ModelMetadata:
    """Metadata of a trained checkpoint: camera, window, recipe, seeds, metrics, range.

    A pure function of its arguments: the caller passes the time
    (``created_utc``, timezone-aware) and nothing is read from disk.
    """
    from model_export.resnet import ResNetConfig

    info = ckpt["info"]
    w = int(info["window_px"])
    # validated, not indexed: the field has a default a hand-made config may omit
    resnet = ResNetConfig.model_validate(ckpt["resnet_config"])
    n_out = resnet.n_outputs
    head = (
        f", {resnet.n_bins}-bin head (softmax expectation)"
        if resnet.head == "bins"
        else ", regression head"
    )
    outputs = (
        (FOCUS_OUTPUT, FOCUS_SD_OUTPUT)
        if resnet.head == "bins"
        else (FOCUS_OUTPUT, ASTIG_OUTPUT)[:n_out]
    )
    last = info["data"][-1]
    recipe = {
        "batch_seeds": sorted({int(s) for entry in info["data"] for s in entry["seeds"]}),
        "architecture": "ResNet18 (BasicBlock [2,2,2,2]), 3x3 stem, flux-normalised input" + head,
        "resnet": ckpt["resnet_config"],
        "train": ckpt["train_config"],
        "augment": ckpt["augment_config"],
        "split_config": info["split_config"],
        "curriculum": info["curriculum"],
        "epochs_run": int(ckpt["epoch"]),
        "best_epoch": int(ckpt["best_epoch"]),
        "train_wall_s": float(sum(h["time_s"] for h in ckpt["history"])),
        "params": info["params"],
        "mflops_per_window": info["mflops_per_window"],
        "data": info["data"],
        # The last stage's keys again, flat: our readers take them from "data",
        # but models already shipped carry these and outside tools may read them.
        "train_keys": last["train_keys"],
        "val_keys": last["val_keys"],
        "test_keys": last["test_keys"],
        **(extra_recipe or {}),
    }
    found = (_dataset_seed(entry) for entry in info["data"])
    seeds = sorted({s for s in found if s is not None})
    return ModelMetadata(
        name=name,
        band=info["band"],
        pixscale_arcsec=float(info["pixscale_arcsec"]),
        input_shape=(w, w),
        outputs=outputs,
        scenario=">".join(info["curriculum"]),
        recipe=recipe,
        dataset_seeds=seeds,
        git_revision=git_revision,
        metrics=metrics,
        valid_range_nm=valid_range_nm,
        created_utc=created_utc.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    )
