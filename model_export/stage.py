"""One training stage (one scenario's data), and the curriculum of stages.

A stage loads a data set, splits it by batch, trains (optionally from the
previous stage's best weights; the network is fully convolutional, so the
window may change between stages) and records the provenance that export
and evaluation need: camera, window, seeds and the (seed, batch) keys of
every split.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from model_export.augment import AugmentConfig
from model_export.checkpoint import load_checkpoint, model_from_checkpoint
from model_export.data import (
    DataError,
    Dataset,
    Split,
    SplitConfig,
    in_batches,
    load_dataset,
    split_batches,
)
from model_export.data_manifest import (
    FLIP_DIVERSITY_MODE,
    ROTATE_DIVERSITY_MODE,
    is_ramp,
    manifest_bench,
    manifest_diversity_mode,
    manifest_seed,
)
from model_export.flops import count_macs
from model_export.resnet import FocusResNet, ResNetConfig, count_parameters, resnet18_focus
from model_export.train import BEST, LAST, TrainConfig, train
from service.manifests import RAMP_MANIFEST

# Default added read noise for augmentation, as a fraction of the scenario's
# read noise: keeps noisy-scenario windows statistically close to the simulated ones.
EXTRA_NOISE_FRACTION = 0.5


class TrainingPlan(BaseModel):
    """Everything a curriculum trains with, but the data and where it writes.

    Attributes
    ----------
    train_config
        Optimiser, schedule and seed.
    resnet_config
        The network to build (a stage started from a checkpoint keeps its network).
    split_config
        The batch split.
    augment_config
        The augmentation; each stage sets its noise fields from its data.
    extra_noise_fraction
        Maximum added Gaussian noise, as a fraction of the data's read noise.
    window_px
        Window side, px (None: :func:`model_export.data.load_dataset`'s default).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    train_config: TrainConfig
    resnet_config: ResNetConfig
    split_config: SplitConfig
    augment_config: AugmentConfig = Field(default_factory=AugmentConfig)
    extra_noise_fraction: float = Field(default=EXTRA_NOISE_FRACTION, ge=0)
    window_px: int | None = Field(default=None, ge=1)


def _keys(ds: Dataset) -> list[list[int]]:
    return [[int(s), int(b)] for s, b in np.unique(ds.keys(), axis=0)]


def run_stage(
    *,
    scenario: str,
    data_dir: str | os.PathLike[str],
    run_dir: Path,
    train_config: TrainConfig,
    split_config: SplitConfig,
    resnet_config: ResNetConfig,
    augment_config: AugmentConfig | None = None,
    extra_noise_fraction: float = EXTRA_NOISE_FRACTION,
    init: str | os.PathLike[str] | None = None,
    window_px: int | None = None,
    resume: bool = False,
    log: Callable[[str], None] = print,
) -> Path:
    """Train one scenario; returns the path of the stage's ``best.pt``."""
    t0 = time.perf_counter()
    _refuse_ramp(data_dir)
    augment_config, diversity_mode = _flip_policy(
        scenario, data_dir, augment_config or AugmentConfig(), log
    )
    log(f"[{scenario}] loading {data_dir}")
    ds = load_dataset(data_dir, window_px=window_px)
    _warn_about_data(scenario, data_dir, ds, log)
    prev = load_checkpoint(init) if init is not None else None
    lineage: list[dict[str, Any]] = [] if prev is None else list(prev["info"].get("data", []))
    split = _split(scenario, ds, lineage, split_config, log)
    train_ds = ds.subset(in_batches(ds, split.train))
    val_ds = ds.subset(in_batches(ds, split.val))
    test_ds = ds.subset(in_batches(ds, split.test))
    w = int(ds.windows.shape[-1])
    log(
        f"[{scenario}] {len(ds)} exposures in {len(np.unique(ds.batch))} batches, "
        f"{w} px windows: train {len(train_ds)}, val {len(val_ds)}, test {len(test_ds)} "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    model = _stage_model(prev, init, resnet_config, seed=train_config.seed)
    if prev is not None:
        log(f"[{scenario}] initialised from {init}")
    data_entry = _data_entry(
        scenario, data_dir, ds, split, (train_ds, val_ds, test_ds), diversity_mode=diversity_mode
    )
    info = _provenance(
        scenario,
        ds,
        model,
        lineage=lineage,
        data_entry=data_entry,
        split_config=split_config,
        init=init,
    )
    if (run_dir / LAST).exists() and not resume:
        raise FileExistsError(f"{run_dir / LAST} exists: pass --resume or choose another --out")
    train(
        model,
        train_ds,
        val_ds,
        config=train_config,
        augment_config=_noise_from_data(augment_config, ds, extra_noise_fraction),
        run_dir=run_dir,
        info=info,
        resume=resume,
        log=lambda msg: log(f"[{scenario}] {msg}"),
    )
    return run_dir / BEST


def _refuse_ramp(data_dir: str | os.PathLike[str]) -> None:
    """Raise :class:`DataError` where ``data_dir`` is a focus ramp, not a data set."""
    if is_ramp(data_dir):
        raise DataError(
            f"{data_dir} is a focus ramp ({RAMP_MANIFEST}), not a data set: its steps would pass "
            "for simulation batches, and a validity ramp trained on no longer tests the model; "
            "train on a sim-bench generate data set"
        )


def _flip_policy(
    scenario: str,
    data_dir: str | os.PathLike[str],
    augment_config: AugmentConfig,
    log: Callable[[str], None],
) -> tuple[AugmentConfig, int | None]:
    """The flips the data's diversity mode allows, and that mode (Noll index; None: unknown)."""
    check_flips_allowed(data_dir, augment_config)
    diversity_mode = manifest_diversity_mode(data_dir)
    if augment_config.flips and diversity_mode == ROTATE_DIVERSITY_MODE:
        augment_config = augment_config.model_copy(update={"flip_set": "rotate"})
        log(
            f"[{scenario}] its diversity is Z{ROTATE_DIVERSITY_MODE}: the x/y flips would invert "
            "the focus sign, so the flips are the 180-degree rotation only"
        )
    if augment_config.flips and diversity_mode is None:
        log(
            f"[{scenario}] warning: {data_dir} has no manifest naming its diversity mode; the "
            f"x/y flips keep the focus sign of a Z{FLIP_DIVERSITY_MODE} diversity only "
            "(train with --no-flips for another)"
        )
    return augment_config, diversity_mode


def _warn_about_data(
    scenario: str, data_dir: str | os.PathLike[str], ds: Dataset, log: Callable[[str], None]
) -> None:
    """Log the warnings the loaded data call for: mismatched backgrounds, another scenario."""
    if ds.background_mismatch is not None:
        log(
            f"[{scenario}] warning: the backgrounds of {data_dir} have "
            f"{ds.background_mismatch}; they are subtracted all the same"
        )
    if ds.scenario and ds.scenario != scenario:
        # the label names the model (focus-<scenario>-resnet18) and its recipe
        log(
            f"[{scenario}] warning: the data's SCENARIO header says {ds.scenario}; the model "
            f"is labelled {scenario} (--scenario), and named for it unless export --name"
        )


def _split(
    scenario: str,
    ds: Dataset,
    lineage: Sequence[dict[str, Any]],
    split_config: SplitConfig,
    log: Callable[[str], None],
) -> Split:
    """The batch split of ``ds``, keeping the split of batches earlier stages split."""
    fixed = inherited_splits(ds, lineage)
    if fixed:
        log(
            f"[{scenario}] {len(fixed)} of its batches hold atmospheres an earlier stage "
            "already split: they keep their split there"
        )
    return split_batches(ds.batch, split_config, fixed)


def _stage_model(
    prev: dict[str, Any] | None,
    init: str | os.PathLike[str] | None,
    resnet_config: ResNetConfig,
    *,
    seed: int,
) -> FocusResNet:
    """The previous stage's network (whatever ``resnet_config`` asks), else a fresh one."""
    # The weight init draws from torch's global generator (nn.init takes none):
    # seeded inside fork_rng, so that the caller's generator state is left as it was.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if prev is not None:
            return model_from_checkpoint(prev, where=str(init))
        return resnet18_focus(resnet_config)


def _noise_from_data(
    augment_config: AugmentConfig, ds: Dataset, extra_noise_fraction: float
) -> AugmentConfig:
    """``augment_config`` with the noise fields (ADU, e-/ADU) of the stage's data."""
    # The added noise follows each stage's data (0 for noiseless scenarios).
    return augment_config.model_copy(
        update={
            "extra_read_noise_adu": extra_noise_fraction * ds.read_noise_adu,
            "read_noise_adu": ds.read_noise_adu,
            "gain_e_per_adu": ds.gain_e_per_adu,
        }
    )


def _data_entry(
    scenario: str,
    data_dir: str | os.PathLike[str],
    ds: Dataset,
    split: Split,
    parts: tuple[Dataset, Dataset, Dataset],
    *,
    diversity_mode: int | None,
) -> dict[str, Any]:
    """This stage's record in ``info["data"]``: source, seeds, camera, split and split keys."""
    train_ds, val_ds, test_ds = parts
    return {
        "scenario": scenario,
        "header_scenario": ds.scenario or "",
        "source": ds.source,
        "seeds": sorted({int(s) for s in ds.seed}),
        "dataset_seed": manifest_seed(data_dir),
        "bench": manifest_bench(data_dir),  # the camera overrides it was simulated with
        "diversity_mode": diversity_mode,  # Noll index from the manifest; None: unknown
        "split": {"train": list(split.train), "val": list(split.val), "test": list(split.test)},
        "train_keys": _keys(train_ds),
        "val_keys": _keys(val_ds),
        "test_keys": _keys(test_ds),
    }


def _provenance(
    scenario: str,
    ds: Dataset,
    model: FocusResNet,
    *,
    lineage: Sequence[dict[str, Any]],
    data_entry: dict[str, Any],
    split_config: SplitConfig,
    init: str | os.PathLike[str] | None,
) -> dict[str, Any]:
    """The ``info`` record every checkpoint of the stage carries (camera, window, splits, cost)."""
    w = int(ds.windows.shape[-1])
    return {
        "scenario": scenario,
        "curriculum": [e["scenario"] for e in lineage] + [scenario],
        "band": ds.band,
        "pixscale_arcsec": ds.pixscale_arcsec,
        "window_px": w,
        "split_config": split_config.model_dump(mode="json"),
        "data": [*lineage, data_entry],
        "params": count_parameters(model),
        "mflops_per_window": 2 * count_macs(model, w) / 1e6,
        "init": str(init) if init else "",
    }


def inherited_splits(ds: Dataset, lineage: Sequence[dict[str, Any]]) -> dict[int, str]:
    """Batch ids of ``ds`` that earlier stages split, with the split each must keep.

    A batch's key (its derived seed and index) fixes its atmosphere and focus
    labels, so a stage's data generated with an earlier stage's ``--seed``
    repeats that stage's batches at another camera or magnitude. Were they
    split afresh, the final test split could hold atmospheres trained on
    before. An earlier test key stays in the test split even where another
    stage trained on it (it cannot have: every stage inherits it).

    Parameters
    ----------
    ds
        This stage's data set.
    lineage
        The recipe's data entries of the earlier stages (their
        ``train_keys``, ``val_keys`` and ``test_keys``).

    Returns
    -------
    Batch index of ``ds`` to ``"train"``, ``"val"`` or ``"test"``, for
    :func:`model_export.data.split_batches`' ``fixed``; empty when no
    batch of ``ds`` was split before.
    """
    role_of: dict[tuple[int, int], str] = {}
    for entry in lineage:
        for role in ("train", "val", "test"):
            for seed, batch in entry.get(f"{role}_keys", []):
                key = (int(seed), int(batch))
                # test wins: a test atmosphere must never be trained on later
                if role == "test" or key not in role_of:
                    role_of[key] = role
    if not role_of:
        return {}
    fixed: dict[int, str] = {}
    for seed, batch in np.unique(ds.keys(), axis=0).tolist():
        kept = role_of.get((int(seed), int(batch)))
        if kept is not None:
            fixed[int(batch)] = kept
    return fixed


def check_flips_allowed(data_dir: str | os.PathLike[str], augment_config: AugmentConfig) -> None:
    """Refuse flips for a data set whose manifest names a diversity other than Z5 or Z6.

    Z6 keeps its sign under the x and y flips, Z5 under the 180 degree
    rotation (which :func:`run_stage` then uses alone); for other modes no
    flip is known to be safe.

    Raises
    ------
    DataError
        The flips would teach the wrong focus sign (one line, naming the data set).
    """
    mode = manifest_diversity_mode(data_dir)
    safe = (FLIP_DIVERSITY_MODE, ROTATE_DIVERSITY_MODE)
    if augment_config.flips and mode is not None and mode not in safe:
        # for another mode (coma, trefoil, an astigmatism at another angle) a flip
        # can turn the diversity into its opposite: the window would look like the
        # opposite focus
        raise DataError(
            f"{data_dir}: its phase diversity is Z{mode}; the flips keep the focus sign of a "
            f"Z{FLIP_DIVERSITY_MODE} (x/y flips) or Z{ROTATE_DIVERSITY_MODE} (180-degree "
            "rotation) diversity only (train with --no-flips)"
        )


def run_curriculum(
    stages: Sequence[tuple[str, Path]],
    plan: TrainingPlan,
    *,
    run_dir: Path,
    init: str | os.PathLike[str] | None = None,
    resume: bool = False,
    log: Callable[[str], None] = print,
) -> Path:
    """Train the stages in order, each from the previous stage's best checkpoint.

    With one stage the checkpoints go straight into ``run_dir``; with several,
    into ``run_dir/<scenario>/``.

    Parameters
    ----------
    stages
        (scenario, data directory) of each stage, in training order.
    plan
        The configurations every stage trains with.
    run_dir
        Where the checkpoints go.
    init
        A checkpoint whose network the first stage starts from (None: a new one).
    resume
        Continue each stage from its ``last.pt`` where there is one.
    log
        Where the progress lines go.

    Returns
    -------
    The last stage's ``best.pt``.
    """
    # every stage's manifest before the first stage trains (a manifest read, no data load)
    for _, data_dir in stages:
        check_flips_allowed(data_dir, plan.augment_config)
    best: str | os.PathLike[str] | None = init
    for scenario, data_dir in stages:
        sub = run_dir if len(stages) == 1 else run_dir / scenario
        best = run_stage(
            scenario=scenario,
            data_dir=data_dir,
            run_dir=sub,
            train_config=plan.train_config,
            split_config=plan.split_config,
            resnet_config=plan.resnet_config,
            augment_config=plan.augment_config,
            extra_noise_fraction=plan.extra_noise_fraction,
            init=best,
            window_px=plan.window_px,
            resume=resume,
            log=log,
        )
    assert best is not None
    return Path(best)
