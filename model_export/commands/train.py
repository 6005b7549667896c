"""``model-export train``: train the focus estimator on simulated data."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pydantic import BaseModel


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``train`` subcommand."""
    p = subparsers.add_parser(
        "train",
        help="train the ResNet18 focus estimator",
        description="Train on a sim-bench data set (or a curriculum of them), split by batch.",
    )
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
    p.add_argument("--epochs", type=int, default=40, help="epochs per stage (default 40)")
    p.add_argument("--seed", type=int, default=0, help="torch/numpy seed (default 0)")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the batch split (default 0)")
    p.add_argument("--batch-size", type=int, default=128, help="windows per step (default 128)")
    p.add_argument("--lr", type=float, default=3e-3, help="peak AdamW learning rate (default 3e-3)")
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
    p.add_argument("--bins", type=int, default=65, help="bins of the bins head (default 65)")
    p.add_argument(
        "--bins-range-nm", type=float, nargs=2, default=(-1600.0, 1600.0),
        metavar=("LO", "HI"),
        help="centres of the first and last bin, nm RMS (default -1600 1600)",
    )  # fmt: skip
    p.add_argument("--patience", type=int, default=0, help="early-stopping patience (0: off)")
    p.add_argument("--width", type=int, default=16, help="channels of the first stage (default 16)")
    p.add_argument(
        "--stem-stride", type=int, default=2,
        help="stride of the 3x3 stem, 1 or 2 (default 2; 1 costs four times the compute)",
    )  # fmt: skip
    p.add_argument(
        "--dropout", type=float, default=0.05, help="dropout before the head (default 0.05)"
    )
    p.add_argument("--outputs", type=int, choices=(1, 2), default=1, help="2 adds astigmatism")
    p.add_argument(
        "--window", type=int,
        help=(
            "window side, px (default 48 for pixels under 0.03 arcsec, else 32; at most "
            "the frames' side, which the daemon requires)"
        ),
    )  # fmt: skip
    p.add_argument(
        "--shift-px", type=float, default=0.0,
        help="max random sub-pixel shift, px (bilinear; 0 = off, the default: interpolation "
        "blurs undersampled PSFs, which mimics focus)",
    )  # fmt: skip
    p.add_argument(
        "--int-shift-px", type=int, default=2,
        help="max whole-pixel window shift, px (default 2; faint stars are centred worse)",
    )  # fmt: skip
    p.add_argument(
        "--no-flips",
        action="store_true",
        help="disable the flips (x/y flips; for a Z5 diversity the 180-degree rotation)",
    )
    p.add_argument(
        "--extra-noise", type=float, default=0.5,
        help="max added Gaussian noise, as a fraction of the data's read noise (default 0.5)",
    )  # fmt: skip
    p.add_argument(
        "--faint", type=float, default=0.5,
        help="fraction of windows made up to --faint-mag fainter, with consistent noise "
        "(noisy data only; default 0.5)",
    )  # fmt: skip
    p.add_argument("--faint-mag", type=float, default=2.0, help="max magnitude offset (2.0)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.set_defaults(func=run)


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
    from model_export.train import LAST, CheckpointError, load_checkpoint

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
    from service.fitsfiles import FitsLayoutError, list_frame_files, read_file_header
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
        check_finite(f"--{name.replace('_', '-')}", getattr(args, name))
    if args.extra_noise < 0:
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


def _configs(args: argparse.Namespace, head: str) -> dict[str, Any]:
    """The training, network, split and augmentation configurations; flags named in errors."""
    from pydantic import ValidationError

    from model_export.augment import AugmentConfig
    from model_export.data import SplitConfig
    from model_export.resnet import ResNetConfig
    from model_export.train import TrainConfig
    from service.clitools import UserError, validation_message

    wanted: dict[str, tuple[type[BaseModel], dict[str, Any], dict[str, str]]] = {
        "train_config": (
            TrainConfig,
            {k: getattr(args, k) for k in TRAIN_FLAGS} | {"loss": _loss_of(args, head)},
            TRAIN_FLAGS,
        ),
        "resnet_config": (
            ResNetConfig,
            {
                "width": args.width,
                "stem_stride": args.stem_stride,
                "dropout": args.dropout,
                "n_outputs": args.outputs,
                "head": head,
                "n_bins": args.bins,
                "bins_range_nm": tuple(args.bins_range_nm),
            },
            RESNET_FLAGS,
        ),
        "split_config": (SplitConfig, {"seed": args.split_seed}, SPLIT_FLAGS),
        "augment_config": (
            AugmentConfig,
            {
                "flips": not args.no_flips,
                "shift_px": args.shift_px,
                "int_shift_px": args.int_shift_px,
                "faint_probability": args.faint,
                "faint_max_mag": args.faint_mag,
            },
            AUGMENT_FLAGS,
        ),
    }
    out: dict[str, Any] = {}
    for key, (cls, values, flags) in wanted.items():
        try:
            out[key] = cls(**values)
        except ValidationError as exc:
            raise UserError(validation_message(exc, flags, default="--" + key)) from None
    return out


def _check_run_dirs(
    args: argparse.Namespace, stages: list[tuple[str, Path]], configs: dict[str, BaseModel]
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
    from model_export.train import LAST, RESUME_MAY_CHANGE
    from service.clitools import UserError

    check_out_dir(args.out)
    resumable = {
        "train_config": {k: v for k, v in TRAIN_FLAGS.items() if k not in RESUME_MAY_CHANGE},
        "augment_config": AUGMENT_FLAGS,
    }
    for k, (name, _) in enumerate(stages):
        last = (args.out if len(stages) == 1 else args.out / name) / LAST
        if not last.exists():
            continue
        if not args.resume:
            raise UserError(f"--out: {last} exists: pass --resume or choose another --out")
        ckpt, _ = read_checkpoint(last, "--resume")
        if k == 0 and args.init is None:
            want = configs["resnet_config"].model_dump(mode="json")
            _check_same_flags(last, _with_defaults(ckpt["resnet_config"]), want, RESNET_FLAGS)
        for key, flags in resumable.items():
            _check_same_flags(last, ckpt[key], configs[key].model_dump(mode="json"), flags)
        want = configs["split_config"].model_dump(mode="json")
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
    from model_export.commands.checks import read_checkpoint
    from model_export.data import DataError
    from model_export.stage import run_curriculum
    from model_export.train import CheckpointError, ResumeError
    from service.clitools import UserError
    from service.fitsfiles import FitsLayoutError

    stages = _stages(args)
    _check_numbers(args)
    init_head = None
    if args.init is not None:
        init_head = read_checkpoint(args.init, "--init")[1].config.head
    configs = _configs(args, _head_of(args, init_head))
    _check_run_dirs(args, stages, configs)
    try:
        best = run_curriculum(
            stages,
            run_dir=args.out,
            init=args.init,
            extra_noise_fraction=args.extra_noise,
            window_px=args.window,
            resume=args.resume,
            **configs,
        )
    except (DataError, FitsLayoutError) as exc:
        raise UserError(f"{'--data-root' if args.curriculum else '--data'}: {exc}") from None
    except ResumeError as exc:
        raise UserError(f"--resume: {exc}") from None
    except (CheckpointError, FileExistsError) as exc:
        raise UserError(str(exc)) from None
    print(f"best checkpoint: {best}")
    return 0
