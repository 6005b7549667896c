"""``model-export train``: train the focus estimator on simulated data."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``train`` subcommand."""
    p = subparsers.add_parser(
        "train",
        help="train the ResNet18 focus estimator",
        description="Train on a sim-bench data set (or a curriculum of them), split by batch.",
    )
    p.add_argument("--scenario", default="S4", help="scenario of --data (default S4)")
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
    p.add_argument("--split-seed", type=int, default=0, help="seed of the batch split")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--lr", type=float, default=3e-3, help="peak AdamW learning rate")
    p.add_argument("--loss", choices=("huber", "mse"), default="huber")
    p.add_argument("--patience", type=int, default=0, help="early-stopping patience (0: off)")
    p.add_argument("--width", type=int, default=16, help="channels of the first stage")
    p.add_argument("--dropout", type=float, default=0.05)
    p.add_argument("--outputs", type=int, choices=(1, 2), default=1, help="2 adds astigmatism")
    p.add_argument("--window", type=int, help="window side, px (default from the pixel scale)")
    p.add_argument(
        "--shift-px", type=float, default=0.0,
        help="max random sub-pixel shift, px (bilinear; 0 = off, the default: interpolation "
        "blurs undersampled PSFs, which mimics focus)",
    )  # fmt: skip
    p.add_argument(
        "--int-shift-px", type=int, default=2,
        help="max whole-pixel window shift, px (default 2; faint stars are centred worse)",
    )  # fmt: skip
    p.add_argument("--no-flips", action="store_true", help="disable the x/y flips")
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


def run(args: argparse.Namespace) -> int:
    """Run the training; one-line errors for bad input."""
    from pydantic import ValidationError

    from model_export.augment import AugmentConfig
    from model_export.data import DataError, SplitConfig
    from model_export.resnet import ResNetConfig
    from model_export.stage import run_curriculum
    from model_export.train import TrainConfig
    from service.clitools import UserError
    from service.fitsfiles import FitsLayoutError

    if args.curriculum:
        if args.data_root is None:
            raise UserError("--curriculum needs --data-root")
        names = [s.strip() for s in args.curriculum.split(",") if s.strip()]
        stages = [(name, args.data_root / name) for name in names]
    else:
        if args.data is None:
            raise UserError("--data is required (or --curriculum with --data-root)")
        stages = [(args.scenario, args.data)]
    for name, d in stages:
        if not d.is_dir():
            raise UserError(f"--data: {d} ({name}) is not a directory")
    if args.init is not None and not args.init.is_file():
        raise UserError(f"--init: {args.init} does not exist")
    try:
        train_config = TrainConfig(
            epochs=args.epochs,
            batch_size=args.batch_size,
            lr=args.lr,
            loss=args.loss,
            patience=args.patience,
            seed=args.seed,
            threads=args.threads,
        )
        resnet_config = ResNetConfig(width=args.width, dropout=args.dropout, n_outputs=args.outputs)
        split_config = SplitConfig(seed=args.split_seed)
        augment_config = AugmentConfig(
            flips=not args.no_flips,
            shift_px=args.shift_px,
            int_shift_px=args.int_shift_px,
            faint_probability=args.faint,
            faint_max_mag=args.faint_mag,
        )
        if args.extra_noise < 0:
            raise UserError(f"--extra-noise must be >= 0, got {args.extra_noise}")
    except ValidationError as exc:
        first = exc.errors()[0]
        raise UserError(f"--{first['loc'][0]}: {first['msg']}") from None
    try:
        best = run_curriculum(
            stages,
            run_dir=args.out,
            init=args.init,
            train_config=train_config,
            split_config=split_config,
            resnet_config=resnet_config,
            augment_config=augment_config,
            extra_noise_fraction=args.extra_noise,
            window_px=args.window,
            resume=args.resume,
        )
    except (DataError, FitsLayoutError, FileExistsError) as exc:
        raise UserError(str(exc)) from None
    print(f"best checkpoint: {best}")
    return 0
