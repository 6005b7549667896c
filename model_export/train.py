"""Training loop: seeded, checkpointed each epoch, resumable, with progress lines.

AdamW on a Huber (or MSE) loss of the scaled target ``focus_nm /
target_scale_nm`` for the regression head, or on the cross-entropy against
two-hot labels for the bins head (:mod:`model_export.binned`), a linear
warm-up then cosine learning rate computed from
the global step (so a resumed run follows the same schedule without a
scheduler state), and model selection on the validation batches only.

Checkpoints are ``torch.save`` of plain dicts of state dicts, numbers, strings
and lists, so they load with ``torch.load(..., weights_only=True)``:
``last.pt`` after every epoch (for ``--resume``) and ``best.pt`` at the best
validation RMSE (the one to export); :mod:`model_export.checkpoint` writes
and reads them, and :mod:`model_export.resume` says whether a ``last.pt``
may be resumed.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field

from model_export.augment import AugmentConfig, augment
from model_export.binned import two_hot_cross_entropy
from model_export.checkpoint import CheckpointError, ResumeError, load_checkpoint, save_checkpoint
from model_export.data import DataError, Dataset
from model_export.resnet import FocusResNet, ResNetConfig
from model_export.resume import resume_conflict
from service.atomic import remove_stale_temps, write_text_atomic

LAST: str = "last.pt"
BEST: str = "best.pt"
HISTORY: str = "history.json"


class TrainConfig(BaseModel):
    """Optimiser and schedule.

    Attributes
    ----------
    epochs
        Passes over the training batches.
    batch_size
        Windows per optimiser step.
    lr
        Peak learning rate of AdamW.
    weight_decay
        AdamW decoupled weight decay.
    warmup_epochs
        Linear warm-up, epochs (fractional allowed).
    loss
        ``huber`` (robust to the rare badly-centred window) or ``mse``, for
        the regression head; ``cross-entropy`` (against the two-hot labels)
        for the bins head, and only for it.
    huber_delta
        Huber transition, in units of the scaled target (0.05 = 50 nm).
    patience
        Stop after this many epochs without a better validation RMSE (0: never).
    seed
        Seeds torch (init, dropout, shuffling, augmentation); nothing in training draws
        from numpy's global generator (the split has its own).
    threads
        Torch threads, recorded as provenance: the entry point
        (``model-export train``) sets them, since ``torch.set_num_threads``
        is process-wide and a library call must not change it.
    bn_batches
        Batches of augmented training windows over which the batch-norm
        statistics are re-estimated after each epoch (0: keep the running
        averages).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    epochs: int = Field(default=40, ge=1)
    batch_size: int = Field(default=128, ge=2)
    lr: float = Field(default=3e-3, gt=0)
    weight_decay: float = Field(default=1e-4, ge=0)
    warmup_epochs: float = Field(default=1.0, ge=0)
    loss: Literal["huber", "mse", "cross-entropy"] = "huber"
    huber_delta: float = Field(default=0.05, gt=0)
    patience: int = Field(default=0, ge=0)
    seed: int = 0
    threads: int = Field(default=2, ge=1)
    bn_batches: int = Field(default=32, ge=0)


@dataclass(frozen=True)
class EpochLog:
    """One epoch's figures (losses in scaled units, RMSE in nm)."""

    epoch: int
    train_loss: float
    val_loss: float
    val_rmse_nm: float
    lr: float
    time_s: float


def learning_rate(step: int, steps_per_epoch: int, config: TrainConfig) -> float:
    """Linear warm-up then cosine decay to 0 at the last step."""
    total = config.epochs * steps_per_epoch
    warm = config.warmup_epochs * steps_per_epoch
    if step < warm:
        return config.lr * (step + 1) / warm
    progress = (step - warm) / max(total - warm, 1.0)
    return config.lr * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def targets(ds: Dataset, model_config: ResNetConfig) -> npt.NDArray[np.float32]:
    """``(n, n_outputs)`` scaled labels: focus, then astigmatism if asked for."""
    cols = [ds.focus_nm]
    if model_config.n_outputs == 2:
        if np.any(np.isnan(ds.astig_nm)):
            raise DataError("two outputs (--outputs 2) need the ASTIGNM column for every exposure")
        cols.append(ds.astig_nm)
    return (np.stack(cols, axis=1) / model_config.target_scale_nm).astype(np.float32)


def _check_bins_cover(model_config: ResNetConfig, *datasets: Dataset) -> None:
    """Refuse labels beyond the bins head's range: it would clip them, biased."""
    lo, hi = model_config.bins_range_nm
    focus = np.concatenate([ds.focus_nm for ds in datasets])
    if focus.size and (focus.min() < lo or focus.max() > hi):
        raise DataError(
            f"focus labels span {focus.min():.0f} .. {focus.max():.0f} nm, beyond the bins "
            f"head's {lo:g} .. {hi:g} nm (--bins-range-nm)"
        )


def predict(
    model: FocusResNet, windows: npt.NDArray[np.float32], batch: int = 512
) -> npt.NDArray[np.float64]:
    """Model output in nm, ``(n, n_outputs)``, eval mode, no gradients."""
    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, windows.shape[0], batch):
            out.append(model(torch.from_numpy(windows[i : i + batch])).numpy())
    return np.concatenate(out).astype(np.float64)


# The losses that can train each head; the first is its default.
HEAD_LOSSES: Final = {"regression": ("huber", "mse"), "bins": ("cross-entropy",)}


def loss_problem(head: str, loss: str) -> str | None:
    """Why ``loss`` cannot train a ``head`` head (None: it can)."""
    if loss not in HEAD_LOSSES[head]:
        return (
            f"the {head} head cannot be trained with the {loss} loss "
            "(cross-entropy is for the bins head, and only for it)"
        )
    return None


def _loss(
    model: FocusResNet, head_output: torch.Tensor, y: torch.Tensor, config: TrainConfig
) -> torch.Tensor:
    """The training loss of :meth:`FocusResNet.head_output` against scaled labels."""
    if config.loss == "cross-entropy":
        return two_hot_cross_entropy(head_output, y[:, 0], model.bin_centres)
    if config.loss == "mse":
        return F.mse_loss(head_output, y)
    return F.huber_loss(head_output, y, delta=config.huber_delta)


def validation_pass(
    model: FocusResNet,
    windows: npt.NDArray[np.float32],
    y: npt.NDArray[np.float32],
    config: TrainConfig,
    batch: int = 512,
) -> tuple[npt.NDArray[np.float64], float]:
    """One pass over a split: the output in scaled units and :func:`_loss`, eval mode.

    Both from the same head outputs, so the split runs through the network once.
    """
    model.eval()
    total, scaled = 0.0, []
    with torch.no_grad():
        for i in range(0, windows.shape[0], batch):
            out = model.head_output(torch.from_numpy(windows[i : i + batch]))
            part = _loss(model, out, torch.from_numpy(y[i : i + batch]), config)
            total += float(part) * out.shape[0]
            scaled.append(model.scaled(out).numpy())
    return np.concatenate(scaled).astype(np.float64), total / max(windows.shape[0], 1)


def recompute_batchnorm(
    model: FocusResNet,
    x_train: torch.Tensor,
    *,
    n_batches: int,
    batch_size: int,
    augment_config: AugmentConfig,
    generator: torch.Generator,
) -> None:
    """Re-estimate every batch norm's statistics as plain averages ("precise BN").

    The exponential running averages follow the last few batches; when the
    augmentation mixes noise levels (the fainter-star transform), they
    fluctuate from batch to batch and the eval-mode output with them. An
    equal-weight average over many augmented batches is the population
    statistic the network was trained against.
    """
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average: equal weight per batch
    model.train()
    with torch.no_grad():
        for _ in range(n_batches):
            idx = torch.randint(0, x_train.shape[0], (batch_size,), generator=generator)
            model.head_output(augment(x_train[idx], augment_config, generator))
    for m, mom in zip(bns, saved, strict=True):
        m.momentum = mom
    model.eval()


@dataclass
class _RunState:
    """Where a run stands: epochs done, their log and the best validation so far."""

    start_epoch: int = 0
    history: list[dict[str, float]] = field(default_factory=list)
    best_rmse_nm: float = math.inf
    best_epoch: int = -1  # 1-based; -1: none yet


def _resumed_state(
    model: FocusResNet,
    opt: torch.optim.Optimizer,
    path: Path,
    *,
    config: TrainConfig,
    augment_config: AugmentConfig,
    info: dict[str, Any],
) -> _RunState:
    """Load ``path`` (a ``last.pt``) into ``model`` and ``opt``; refuse another run's."""
    last = load_checkpoint(path)
    try:
        model.load_state_dict(last["model"])
        opt.load_state_dict(last["optimizer"])
    except (RuntimeError, ValueError, KeyError) as exc:
        raise CheckpointError(
            f"{path}: made by a run with another network ({type(exc).__name__})"
        ) from None
    conflict = resume_conflict(last, config=config, augment_config=augment_config, info=info)
    if conflict is not None:
        raise ResumeError(f"{path}: cannot resume, it was made with {conflict}")
    return _RunState(
        start_epoch=int(last["epoch"]),
        history=list(last["history"]),
        best_rmse_nm=float(last["best_val_rmse_nm"]),
        best_epoch=int(last["best_epoch"]),
    )


def epoch_seed(seed: int, epoch: int) -> int:
    """The seed of epoch ``epoch`` (0-based) of a run seeded ``seed``.

    Per-epoch seeds: a resumed run draws the same shuffles, augmentation
    and dropout masks as the uninterrupted one from its epoch on.
    """
    return seed * 100_003 + epoch


def _train_epoch(
    model: FocusResNet,
    opt: torch.optim.Optimizer,
    x_train: torch.Tensor,
    y_train: torch.Tensor,
    *,
    epoch: int,
    config: TrainConfig,
    augment_config: AugmentConfig,
    gen: torch.Generator,
) -> tuple[float, float]:
    """One pass over the training windows in a seeded order; (mean loss, last learning rate)."""
    n = x_train.shape[0]
    steps_per_epoch = max(n // config.batch_size, 1)
    perm = torch.randperm(n, generator=gen)
    model.train()
    total, count, lr = 0.0, 0, config.lr
    for k in range(steps_per_epoch):
        idx = perm[k * config.batch_size : (k + 1) * config.batch_size]
        lr = learning_rate(epoch * steps_per_epoch + k, steps_per_epoch, config)
        for group in opt.param_groups:
            group["lr"] = lr
        xb = augment(x_train[idx], augment_config, gen)
        loss = _loss(model, model.head_output(xb), y_train[idx], config)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        total += float(loss.detach()) * idx.numel()
        count += idx.numel()
    return total / count, lr


def train(
    model: FocusResNet,
    train_ds: Dataset,
    val_ds: Dataset,
    *,
    config: TrainConfig,
    augment_config: AugmentConfig,
    run_dir: Path,
    info: dict[str, Any],
    resume: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train ``model`` and write ``last.pt``/``best.pt`` under ``run_dir``.

    Torch's global generator is left as the caller had it (the dropout draws
    from it under :func:`torch.random.fork_rng`); the thread count is the
    caller's to set.

    Parameters
    ----------
    model
        The network to train, in place (its head must suit ``config.loss``).
    train_ds
        The training windows and labels.
    val_ds
        The validation windows and labels (model selection, patience).
    config
        Optimiser, schedule, loss and seed.
    augment_config
        The augmentation of every training batch.
    run_dir
        Where ``last.pt``, ``best.pt`` and ``history.json`` are written
        (created if absent).
    info
        Provenance stored in every checkpoint (scenario, camera, splits, seeds).
    resume
        Continue from ``run_dir/last.pt`` (same configuration).
    log
        Where the progress lines go.

    Returns
    -------
    The best checkpoint's dict.
    """
    _prepare_run(model, train_ds, val_ds, config=config, run_dir=run_dir)
    x_train = torch.from_numpy(train_ds.windows)
    y_train = torch.from_numpy(targets(train_ds, model.config))
    y_val = targets(val_ds, model.config)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    st = _RunState()
    if resume and (run_dir / LAST).exists():
        st = _resumed_state(
            model, opt, run_dir / LAST, config=config, augment_config=augment_config, info=info
        )
        log(f"resuming {run_dir} after epoch {st.start_epoch}")
        if st.start_epoch >= config.epochs:
            log(f"nothing to do: {st.start_epoch} of {config.epochs} epochs are done")
    # Epochs without improvement so far count against the patience, as they
    # would have in an uninterrupted run; a run that stopped early stays stopped.
    patience_left = config.patience - (st.start_epoch - max(st.best_epoch, 0))
    if config.patience and st.start_epoch > 0 and patience_left <= 0:
        log(f"early stop: no better validation RMSE for {config.patience} epochs (before resuming)")
        return load_checkpoint(run_dir / BEST)
    _run_epochs(
        model,
        opt,
        st,
        x_train=x_train,
        y_train=y_train,
        x_val=val_ds.windows,
        y_val=y_val,
        patience_left=patience_left,
        config=config,
        augment_config=augment_config,
        run_dir=run_dir,
        info=info,
        log=log,
    )
    return load_checkpoint(run_dir / BEST)


def _run_epochs(
    model: FocusResNet,
    opt: torch.optim.Optimizer,
    st: _RunState,
    *,
    x_train: torch.Tensor,
    y_train: torch.Tensor,
    x_val: npt.NDArray[np.float32],
    y_val: npt.NDArray[np.float32],
    patience_left: int,
    config: TrainConfig,
    augment_config: AugmentConfig,
    run_dir: Path,
    info: dict[str, Any],
    log: Callable[[str], None],
) -> None:
    """Epochs ``st.start_epoch`` on, each written as it ends, until done or out of patience."""
    for epoch in range(st.start_epoch, config.epochs):
        t0 = time.perf_counter()
        train_loss, lr = _fit_epoch(
            model, opt, x_train, y_train, epoch=epoch, config=config, augment_config=augment_config
        )
        pred_val, val_loss = validation_pass(model, x_val, y_val, config)
        # scaled units -> nm
        val_rmse_nm = model.config.target_scale_nm * float(
            np.sqrt(np.mean((pred_val[:, 0] - y_val[:, 0]) ** 2))
        )
        entry = EpochLog(epoch + 1, train_loss, val_loss, val_rmse_nm, lr, time.perf_counter() - t0)
        st.history.append(entry.__dict__)
        improved = val_rmse_nm < st.best_rmse_nm
        if improved:
            st.best_rmse_nm, st.best_epoch = val_rmse_nm, epoch + 1
            patience_left = config.patience
        else:
            patience_left -= 1
        ck = _checkpoint(
            model, opt, st, epoch=epoch + 1, config=config, augment_config=augment_config, info=info
        )
        _write_epoch(ck, st, run_dir, improved=improved)
        log(
            f"epoch {epoch + 1}/{config.epochs}  train {entry.train_loss:.5f}  "
            f"val {val_loss:.5f}  val RMSE {val_rmse_nm:.1f} nm{' *' if improved else ''}  "
            f"lr {lr:.2e}  {entry.time_s:.1f} s"
        )
        if config.patience and patience_left <= 0:
            log(f"early stop: no better validation RMSE for {config.patience} epochs")
            break


def _prepare_run(
    model: FocusResNet, train_ds: Dataset, val_ds: Dataset, *, config: TrainConfig, run_dir: Path
) -> None:
    """Refuse a loss the head cannot take or labels its bins miss; make ``run_dir``, tidy it."""
    problem = loss_problem(model.config.head, config.loss)
    if problem is not None:
        raise ValueError(problem)
    run_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(run_dir, {LAST, BEST, HISTORY}.__contains__)
    if model.config.head == "bins":
        _check_bins_cover(model.config, train_ds, val_ds)


def _fit_epoch(
    model: FocusResNet,
    opt: torch.optim.Optimizer,
    x_train: torch.Tensor,
    y_train: torch.Tensor,
    *,
    epoch: int,
    config: TrainConfig,
    augment_config: AugmentConfig,
) -> tuple[float, float]:
    """Epoch ``epoch``'s training pass and batch-norm refresh; (mean loss, last learning rate)."""
    gen = torch.Generator().manual_seed(epoch_seed(config.seed, epoch))
    # nn.Dropout cannot take a generator: it draws from torch's global one,
    # seeded per epoch inside fork_rng so that the caller's state is restored.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(epoch_seed(config.seed, epoch))
        train_loss, lr = _train_epoch(
            model,
            opt,
            x_train,
            y_train,
            epoch=epoch,
            config=config,
            augment_config=augment_config,
            gen=gen,
        )
        if config.bn_batches:
            recompute_batchnorm(
                model,
                x_train,
                n_batches=config.bn_batches,
                batch_size=config.batch_size,
                augment_config=augment_config,
                generator=gen,
            )
    return train_loss, lr


def _checkpoint(
    model: FocusResNet,
    opt: torch.optim.Optimizer,
    st: _RunState,
    *,
    epoch: int,
    config: TrainConfig,
    augment_config: AugmentConfig,
    info: dict[str, Any],
) -> dict[str, Any]:
    """The checkpoint after ``epoch`` (1-based) epochs: weights, optimiser, history, configs."""
    return {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "epoch": epoch,
        "best_val_rmse_nm": st.best_rmse_nm,
        "best_epoch": st.best_epoch,
        "history": st.history,
        "resnet_config": model.config.model_dump(mode="json"),
        "train_config": config.model_dump(mode="json"),
        "augment_config": augment_config.model_dump(mode="json"),
        "info": info,
    }


def _write_epoch(ck: dict[str, Any], st: _RunState, run_dir: Path, *, improved: bool) -> None:
    """Write ``last.pt``, ``best.pt`` (where ``improved``) and the history, each atomically."""
    if improved:
        save_checkpoint(ck, run_dir / BEST)
    save_checkpoint(ck, run_dir / LAST)
    write_text_atomic(run_dir / HISTORY, json.dumps(st.history, indent=1))
