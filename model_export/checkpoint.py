"""Checkpoint files of :func:`model_export.train.train`: write, load, rebuild the network.

A checkpoint is ``torch.save`` of a plain dict of state dicts, numbers,
strings and lists, so it loads with ``torch.load(..., weights_only=True)``;
:data:`CHECKPOINT_KEYS` is what every one holds, and :func:`load_checkpoint`
refuses a file that lacks any of it in one line naming the file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from model_export.resnet import FocusResNet, ResNetConfig, resnet18_focus
from service.atomic import write_atomic

# What :func:`~model_export.train.train` writes in every checkpoint, and what export,
# ``--init`` and ``--resume`` read from it (``info`` is the stage's provenance).
CHECKPOINT_KEYS: tuple[str, ...] = (
    "model",
    "optimizer",
    "epoch",
    "best_val_rmse_nm",
    "best_epoch",
    "history",
    "resnet_config",
    "train_config",
    "augment_config",
    "info",
)
INFO_KEYS: tuple[str, ...] = (
    "scenario",
    "curriculum",
    "band",
    "pixscale_arcsec",
    "window_px",
    "split_config",
    "data",
    "params",
    "mflops_per_window",
)
DATA_ENTRY_KEYS: tuple[str, ...] = (
    "scenario",
    "source",
    "seeds",
    "train_keys",
    "val_keys",
    "test_keys",
)


class CheckpointError(ValueError):
    """A file that is not a usable checkpoint of training (one line, naming the file)."""


class ResumeError(CheckpointError):
    """A ``last.pt`` that the run asked to resume it did not make.

    See :func:`model_export.resume.resume_conflict`.
    """


def save_checkpoint(obj: dict[str, Any], path: Path) -> None:
    """Write the checkpoint ``obj`` to ``path`` with :func:`torch.save`, atomically."""
    # atomic: an interrupted or killed run never leaves a truncated checkpoint
    write_atomic(path, lambda tmp: torch.save(obj, tmp))


def _missing_keys(ckpt: dict[str, Any]) -> list[str]:
    """Dotted names of the :data:`CHECKPOINT_KEYS` (and nested keys) that ``ckpt`` lacks."""
    missing = [k for k in CHECKPOINT_KEYS if k not in ckpt]
    info = ckpt.get("info")
    if isinstance(info, dict):
        missing += [f"info.{k}" for k in INFO_KEYS if k not in info]
        data = info.get("data")
        if isinstance(data, list) and data and all(isinstance(e, dict) for e in data):
            missing += [f"info.data.{k}" for k in DATA_ENTRY_KEYS if any(k not in e for e in data)]
        elif "data" in info:
            missing.append("info.data (a non-empty list)")
    elif "info" in ckpt:
        missing.append("info (a dict)")
    return missing


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a checkpoint written by :func:`~model_export.train.train` (weights only: no code runs).

    Raises
    ------
    CheckpointError
        The file is unreadable, not a torch file, or lacks what training writes.
    """
    where = Path(path)
    try:
        empty = where.stat().st_size == 0
        ckpt: Any = None if empty else torch.load(where, map_location="cpu", weights_only=True)
    except OSError as exc:
        raise CheckpointError(f"{where}: cannot read ({exc.strerror})") from None
    except Exception as exc:
        # torch's unpickler raises whatever the bytes provoke (EOFError,
        # KeyError, UnpicklingError, RuntimeError, ...): all mean "not ours".
        raise CheckpointError(
            f"{where}: not a checkpoint of model-export train ({type(exc).__name__})"
        ) from None
    if empty:  # torch would say EOFError
        raise CheckpointError(f"{where}: empty file, not a checkpoint")
    if not isinstance(ckpt, dict):  # e.g. a bare tensor or list saved with torch.save
        raise CheckpointError(
            f"{where}: not a checkpoint of model-export train (holds a {type(ckpt).__name__})"
        )
    missing = _missing_keys(ckpt)
    if missing:
        shown = ", ".join(missing[:3]) + (", ..." if len(missing) > 3 else "")
        raise CheckpointError(f"{where}: not a checkpoint of model-export train (lacks {shown})")
    return dict(ckpt)


def model_from_checkpoint(ckpt: dict[str, Any], *, where: str = "checkpoint") -> FocusResNet:
    """The network of a checkpoint, in eval mode.

    Raises
    ------
    CheckpointError
        Its ``resnet_config`` is invalid or its weights do not fit that network.
    """
    try:
        model = resnet18_focus(ResNetConfig.model_validate(ckpt["resnet_config"]))
    except ValueError as exc:  # pydantic's ValidationError included
        raise CheckpointError(f"{where}: invalid resnet_config ({type(exc).__name__})") from None
    try:
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        # the weights of another architecture, or not a state dict at all
        raise CheckpointError(
            f"{where}: its weights do not fit its resnet_config ({type(exc).__name__})"
        ) from None
    return model.eval()
