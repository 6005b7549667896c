"""``model-export train``: train the focus estimator on simulated data."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pydantic import BaseModel

    from model_export.stage import TrainingPlan

# Flags whose default is a configuration field's (flag dest -> configuration,
# field): the flag defaults to None, so that only a flag given overrides the
# field, and the help reads the field's default when it is printed (the
# configurations import torch, which a plain parse must not wait for).
CONFIG_DEFAULTS: dict[str, tuple[str, str]] = {
    "epochs": ("train_config", "epochs"),
    "batch_size": ("train_config", "batch_size"),
    "lr": ("train_config", "lr"),
    "patience": ("train_config", "patience"),
    "threads": ("train_config", "threads"),
    "width": ("resnet_config", "width"),
    "stem_stride": ("resnet_config", "stem_stride"),
    "dropout": ("resnet_config", "dropout"),
    "bins": ("resnet_config", "n_bins"),
    "bins_range_nm": ("resnet_config", "bins_range_nm"),
    "shift_px": ("augment_config", "shift_px"),
    "int_shift_px": ("augment_config", "int_shift_px"),
    "faint": ("augment_config", "faint_probability"),
    "faint_mag": ("augment_config", "faint_max_mag"),
    "extra_noise": ("plan", "extra_noise_fraction"),
}


def config_default(dest: str) -> Any:
    """The default of the configuration field behind the flag ``dest`` (:data:`CONFIG_DEFAULTS`)."""
    from model_export.augment import AugmentConfig
    from model_export.resnet import ResNetConfig
    from model_export.stage import TrainingPlan
    from model_export.train import TrainConfig

    owners: dict[str, type[BaseModel]] = {
        "train_config": TrainConfig,
        "resnet_config": ResNetConfig,
        "augment_config": AugmentConfig,
        "plan": TrainingPlan,
    }
    owner, field = CONFIG_DEFAULTS[dest]
    return owners[owner].model_fields[field].default


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``train`` subcommand."""
    from service.clitools import lazy_defaults_formatter

    p = subparsers.add_parser(
        "train",
        help="train the ResNet18 focus estimator",
        description="Train on a sim-bench data set (or a curriculum of them), split by batch.",
        formatter_class=lazy_defaults_formatter(config_default, frozenset(CONFIG_DEFAULTS)),
    )
    _add_run_flags(p)
    _add_training_flags(p)
    _add_network_flags(p)
    _add_augment_flags(p)
    p.add_argument("--threads", type=int, help="torch threads (default %(default)s)")
    p.set_defaults(func=run)


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    """The flags naming the data, the curriculum, the starting weights and the run directory."""
    p.add_argument(
        "--scenario",
        default=None,
        help="scenario of --data (default: the SCENARIO its files' headers record, else S4)",
    )
    p.add_argument("--data", type=Path, help="data set directory (sim-bench generate --out)")
    p.add_argument(
        "--curriculum",
        help="comma-separated scenarios trained in order, e.g. S1,S2,S3,S4 (needs --data-root)",
    )
    p.add_argument("--data-root", type=Path, help="directory holding one data set per scenario")
    p.add_argument("--init", type=Path, help="start from this checkpoint's weights")
    p.add_argument("--out", type=Path, required=True, help="run directory (checkpoints, history)")
    p.add_argument(
        "--resume", action="store_true",
        help="continue from OUT/last.pt if it exists (else start afresh)",
    )  # fmt: skip


def _add_training_flags(p: argparse.ArgumentParser) -> None:
    """The flags of the schedule, seeds, loss, head and early stopping."""
    p.add_argument("--epochs", type=int, help="epochs per stage (default %(default)s)")
    p.add_argument(
        "--seed", type=int, default=0,
        help="torch seed: weight init, dropout, shuffles, augmentation (default 0)",
    )  # fmt: skip
    p.add_argument("--split-seed", type=int, default=0, help="seed of the batch split (default 0)")
    p.add_argument("--batch-size", type=int, help="windows per step (default %(default)s)")
    p.add_argument("--lr", type=float, help="peak AdamW learning rate (default %(default)s)")
    p.add_argument(
        "--loss", choices=("huber", "mse", "cross-entropy"),
        help="huber (the regression head's default) or mse; cross-entropy, the bins head's "
        "only loss, is its default",
    )  # fmt: skip
    p.add_argument(
        "--head", choices=("regression", "bins"), default=None,
        help="regression (default): one output; bins: logits over focus bins, trained by "
        "cross-entropy, output their expectation (the posterior mean) and spread; with "
        "--init, the checkpoint's head",
    )  # fmt: skip
    p.add_argument("--bins", type=int, help="bins of the bins head (default %(default)s)")
    p.add_argument(
        "--bins-range-nm", type=float, nargs=2, metavar=("LO", "HI"),
        help="centres of the first and last bin, nm RMS (default %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--patience", type=int, help="early-stopping patience (0: off; default %(default)s)"
    )


def _add_network_flags(p: argparse.ArgumentParser) -> None:
    """The flags of the network's shape (width, stem, dropout, outputs) and its window (px)."""
    p.add_argument("--width", type=int, help="channels of the first stage (default %(default)s)")
    p.add_argument(
        "--stem-stride", type=int,
        help="stride of the 3x3 stem, 1 or 2 (default %(default)s; 1 costs four times the "
        "compute)",
    )  # fmt: skip
    p.add_argument("--dropout", type=float, help="dropout before the head (default %(default)s)")
    p.add_argument("--outputs", type=int, choices=(1, 2), default=1, help="2 adds astigmatism")
    p.add_argument(
        "--window", type=int,
        help=(
            "window side, px (default 48 for pixels under 0.03 arcsec, else 32; at most "
            "the frames' side, which the daemon requires)"
        ),
    )  # fmt: skip


def _add_augment_flags(p: argparse.ArgumentParser) -> None:
    """The flags of the augmentation: shifts (px), flips, added noise and faint stars (mag)."""
    p.add_argument(
        "--shift-px", type=float,
        help="max random sub-pixel shift, px (bilinear; 0 = off; default %(default)s: "
        "interpolation blurs undersampled PSFs, which mimics focus)",
    )  # fmt: skip
    p.add_argument(
        "--int-shift-px", type=int,
        help="max whole-pixel window shift, px (default %(default)s; faint stars are centred "
        "worse)",
    )  # fmt: skip
    p.add_argument(
        "--no-flips",
        action="store_true",
        help="disable the flips (x/y flips; for a Z5 diversity the 180-degree rotation)",
    )
    p.add_argument(
        "--extra-noise", type=float,
        help="max added Gaussian noise, as a fraction of the data's read noise "
        "(default %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--faint", type=float,
        help="fraction of windows made up to --faint-mag fainter, with consistent noise "
        "(noisy data only; default %(default)s)",
    )  # fmt: skip
    p.add_argument("--faint-mag", type=float, help="max magnitude offset (default %(default)s)")


# Configuration field -> the flag that sets it, for pydantic's messages.
TRAIN_FLAGS: dict[str, str] = {
    "epochs": "--epochs",
    "batch_size": "--batch-size",
    "lr": "--lr",
    "loss": "--loss",
    "patience": "--patience",
    "seed": "--seed",
    "threads": "--threads",
}
RESNET_FLAGS: dict[str, str] = {
    "width": "--width",
    "stem_stride": "--stem-stride",
    "dropout": "--dropout",
    "n_outputs": "--outputs",
    "head": "--head",
    "n_bins": "--bins",
    "bins_range_nm": "--bins-range-nm",
}
SPLIT_FLAGS: dict[str, str] = {"seed": "--split-seed"}
PLAN_FLAGS: dict[str, str] = {"extra_noise_fraction": "--extra-noise", "window_px": "--window"}
AUGMENT_FLAGS: dict[str, str] = {
    "flips": "--no-flips",
    "shift_px": "--shift-px",
    "int_shift_px": "--int-shift-px",
    "faint_probability": "--faint",
    "faint_max_mag": "--faint-mag",
}
FLOAT_FLAGS: tuple[str, ...] = ("lr", "dropout", "shift_px", "extra_noise", "faint", "faint_mag")


def _stages(args: argparse.Namespace) -> list[tuple[str, Path]]:
    """(scenario, data directory) of each stage; every directory must exist."""
    from service.clitools import UserError

    if args.curriculum:
        if args.data_root is None:
            raise UserError("--curriculum needs --data-root")
        names = [s.strip() for s in args.curriculum.split(",") if s.strip()]
        if not names:
            raise UserError(f"--curriculum {args.curriculum!r} names no scenario")
        stages = [(name, args.data_root / name) for name in names]
        flag = "--data-root"
    else:
        if args.data is None:
            raise UserError("--data is required (or --curriculum with --data-root)")
        # a resumed run keeps its own label, whichever default labelled it
        label = args.scenario or (_resumed_scenario(args.out) if args.resume else None)
        stages = [(label or _recorded_scenario(args.data) or "S4", args.data)]
        flag = "--data"
    for name, d in stages:
        if not d.is_dir():
            raise UserError(f"{flag}: {d} ({name}) is not a directory")
    return stages


def _resumed_scenario(out: Path) -> str | None:
    """The label of the run whose ``last.pt`` is in ``out`` (None: none, or not readable).

    Runs started before the label came from the data's header were labelled
    S4 by default: resumed without ``--scenario`` they keep it. A checkpoint
    that cannot be read is left to the resume checks, which name it.
    """
    from model_export.checkpoint import CheckpointError, load_checkpoint
    from model_export.train import LAST

    if not (out / LAST).is_file():
        return None
    try:
        label = load_checkpoint(out / LAST)["info"]["scenario"]
    except (CheckpointError, KeyError, TypeError):
        return None
    return label if isinstance(label, str) and label else None


def _recorded_scenario(data: Path) -> str | None:
    """The ``SCENARIO`` of the first OBJECT file of ``data`` that has one (None: none found).

    A K4 data set trained without ``--scenario`` was labelled S4, the default,
    and its model named for S4; the files know better. Read as the data
    loader reads its ``SCENARIO`` (its object files'), so that the two agree;
    a file that cannot be read is left to the loader, which names it.
    """
    from service.fitsfiles import FitsLayoutError
    from service.fitsread import list_frame_files, read_file_header
    from service.protocol import FrameKind

    try:
        for path in list_frame_files(data):
            header = read_file_header(path)
            if header.kind is FrameKind.OBJECT:
                name = str(header.extra.get("SCENARIO", "")).strip()
                return name or None
    except FitsLayoutError:
        return None
    return None


def _check_numbers(args: argparse.Namespace) -> None:
    """The flags that no configuration model checks (or checks too leniently)."""
    from model_export.commands.checks import check_finite, check_seed, check_window
    from service.clitools import UserError

    for name in FLOAT_FLAGS:
        if getattr(args, name) is not None:  # None: the configuration's default
            check_finite(f"--{name.replace('_', '-')}", getattr(args, name))
    if args.extra_noise is not None and args.extra_noise < 0:
        raise UserError(f"--extra-noise must be >= 0, got {args.extra_noise}")
    check_seed("--seed", args.seed)
    check_seed("--split-seed", args.split_seed)
    if args.window is not None:
        check_window("--window", args.window)


def _head_of(args: argparse.Namespace, init_head: str | None) -> str:
    """``--head``, or the ``--init`` checkpoint's head (a network keeps its head)."""
    from service.clitools import UserError

    if init_head is None:
        return str(args.head or "regression")
    if args.head is not None and args.head != init_head:
        raise UserError(f"--head {args.head}: --init {args.init} has a {init_head} head")
    return init_head


def _loss_of(args: argparse.Namespace, head: str) -> str:
    """The loss: ``--loss``, or the head's default; refused where it cannot train the head.

    Also refuses ``--outputs 2`` with the bins head, naming the flag (the
    network's configuration checks it too, but its message has no field).
    """
    from model_export.train import HEAD_LOSSES, loss_problem
    from service.clitools import UserError

    if head == "bins" and args.outputs != 1:
        raise UserError(f"--outputs {args.outputs}: --head bins outputs focus only")
    if args.loss is None:
        return HEAD_LOSSES[head][0]
    problem = loss_problem(head, args.loss)
    if problem is not None:
        raise UserError(f"--loss {args.loss}: {problem}")
    return str(args.loss)


def _given(args: argparse.Namespace, owner: str) -> dict[str, Any]:
    """The fields of ``owner`` (:data:`CONFIG_DEFAULTS`) whose flag was given, by field."""
    out: dict[str, Any] = {}
    for dest, (config, field) in CONFIG_DEFAULTS.items():
        value = getattr(args, dest)
        if config == owner and value is not None:
            out[field] = tuple(value) if isinstance(value, list) else value
    return out


def _plan(args: argparse.Namespace, head: str) -> TrainingPlan:
    """The training plan: its training, network, split and augmentation configurations.

    A flag not given leaves its field at the configuration's default; a bad
    value is refused in one line naming the flag.
    """
    from model_export.augment import AugmentConfig
    from model_export.data import SplitConfig
    from model_export.resnet import ResNetConfig
    from model_export.stage import TrainingPlan
    from model_export.train import TrainConfig

    wanted: dict[str, tuple[type[BaseModel], dict[str, Any], dict[str, str]]] = {
        "train_config": (
            TrainConfig,
            _given(args, "train_config") | {"seed": args.seed, "loss": _loss_of(args, head)},
            TRAIN_FLAGS,
        ),
        "resnet_config": (
            ResNetConfig,
            _given(args, "resnet_config") | {"n_outputs": args.outputs, "head": head},
            RESNET_FLAGS,
        ),
        "split_config": (SplitConfig, {"seed": args.split_seed}, SPLIT_FLAGS),
        "augment_config": (
            AugmentConfig,
            _given(args, "augment_config") | {"flips": not args.no_flips},
            AUGMENT_FLAGS,
        ),
    }
    built: dict[str, Any] = {}
    for key, (cls, values, flags) in wanted.items():
        built[key] = _validated(cls, values, flags, default="--" + key)
    plan = _validated(
        TrainingPlan, _given(args, "plan") | {"window_px": args.window} | built, PLAN_FLAGS
    )
    assert isinstance(plan, TrainingPlan)
    return plan


def _validated(
    cls: type[BaseModel], values: dict[str, Any], flags: dict[str, str], default: str | None = None
) -> BaseModel:
    """``cls(**values)``; a bad value is a one-line error naming its flag (``field -> flag``)."""
    from pydantic import ValidationError

    from service.clitools import UserError, validation_message

    try:
        return cls(**values)
    except ValidationError as exc:
        raise UserError(validation_message(exc, flags, default=default)) from None


def _check_run_dirs(
    args: argparse.Namespace, stages: list[tuple[str, Path]], plan: TrainingPlan
) -> None:
    """``--out`` is usable, and each stage's checkpoints are absent (or resumable).

    A resumed stage must continue the network its ``last.pt`` holds: the
    first stage's comes from the flags (unless ``--init``), later ones from
    the previous stage. Every resumed stage must also keep the run's
    training, split and augmentation flags (all but ``--epochs``,
    ``--patience`` and ``--threads``): another ``--split-seed`` would put
    batches already trained on or selected on into the test split.
    """
    from model_export.commands.checks import check_out_dir, read_checkpoint
    from model_export.resume import RESUME_MAY_CHANGE
    from model_export.train import LAST
    from service.clitools import UserError

    check_out_dir(args.out)
    # (checkpoint key, the run's configuration, the fields that must match -> flag)
    resumable: list[tuple[str, BaseModel, dict[str, str]]] = [
        (
            "train_config",
            plan.train_config,
            {k: v for k, v in TRAIN_FLAGS.items() if k not in RESUME_MAY_CHANGE},
        ),
        ("augment_config", plan.augment_config, AUGMENT_FLAGS),
    ]
    for k, (name, _) in enumerate(stages):
        last = (args.out if len(stages) == 1 else args.out / name) / LAST
        if not last.exists():
            continue
        if not args.resume:
            raise UserError(f"--out: {last} exists: pass --resume or choose another --out")
        ckpt, _ = read_checkpoint(last, "--resume")
        if k == 0 and args.init is None:
            want = plan.resnet_config.model_dump(mode="json")
            _check_same_flags(last, _with_defaults(ckpt["resnet_config"]), want, RESNET_FLAGS)
        for key, config, flags in resumable:
            _check_same_flags(last, ckpt[key], config.model_dump(mode="json"), flags)
        want = plan.split_config.model_dump(mode="json")
        _check_same_flags(last, ckpt["info"]["split_config"], want, SPLIT_FLAGS)


def _with_defaults(resnet_config: Any) -> Any:
    """A checkpoint's network configuration with the fields it predates at their defaults.

    A run from before the bins head has no ``head``: it is a regression head,
    and resuming it with the default flags must not be refused for that.
    """
    from model_export.resnet import ResNetConfig

    try:
        return ResNetConfig.model_validate(resnet_config).model_dump(mode="json")
    except ValueError:  # invalid: compared as stored, so the refusal names a flag
        return resnet_config


def _check_same_flags(
    last: Path, had: dict[str, Any], want: dict[str, Any], flags: dict[str, str]
) -> None:
    """Refuse ``--resume`` with flags (``field -> flag``) other than the run's."""
    from service.clitools import UserError

    had = had if isinstance(had, dict) else {}
    for field, flag in flags.items():
        old, new = had.get(field), want[field]
        if old != new:
            if field == "flips":  # the flag says the opposite of the field
                old, new = not old, not new
            raise UserError(f"--resume: {last} was made with {flag} {old}, not {new}")


def run(args: argparse.Namespace) -> int:
    """Run the training; one-line errors for bad input, all found before the data load."""
    import torch

    from model_export.checkpoint import CheckpointError, ResumeError
    from model_export.commands.checks import read_checkpoint
    from model_export.data import DataError
    from model_export.stage import run_curriculum
    from service.clitools import UserError
    from service.fitsfiles import FitsLayoutError

    stages = _stages(args)
    _check_numbers(args)
    init_head = None
    if args.init is not None:
        init_head = read_checkpoint(args.init, "--init")[1].config.head
    plan = _plan(args, _head_of(args, init_head))
    _check_run_dirs(args, stages, plan)
    # the entry point's to set: process-wide, so not the library's
    torch.set_num_threads(plan.train_config.threads)
    try:
        best = run_curriculum(stages, plan, run_dir=args.out, init=args.init, resume=args.resume)
    except (DataError, FitsLayoutError) as exc:
        raise UserError(f"{'--data-root' if args.curriculum else '--data'}: {exc}") from None
    except ResumeError as exc:
        raise UserError(f"--resume: {exc}") from None
    except (CheckpointError, FileExistsError) as exc:
        raise UserError(str(exc)) from None
    print(f"best checkpoint: {best}")
    return 0
