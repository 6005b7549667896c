"""``model-export export``: write the ONNX model with its metadata, and check it."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``export`` subcommand."""
    p = subparsers.add_parser(
        "export",
        help="export a checkpoint to ONNX with focusloop metadata",
        description=(
            "Export to ONNX (dynamic batch), embed the metadata, check onnxruntime "
            "against torch, and measure the valid (monotonic) range on a ramp."
        ),
    )
    p.add_argument("--checkpoint", type=Path, help="best.pt of a training run")
    p.add_argument("--out", type=Path, required=True, help="output .onnx file")
    p.add_argument("--data", type=Path, help="the training data set: test-split metrics + check")
    p.add_argument(
        "--ramp", type=Path, help="ramp directory beyond the sodium range, for the valid range"
    )
    p.add_argument(
        "--valid-range", type=float, nargs=2, metavar=("LO", "HI"),
        help="valid range (nm) to record when no --ramp is given",
    )  # fmt: skip
    p.add_argument("--name", help="model name (default from the scenario)")
    p.add_argument(
        "--untrained", action="store_true",
        help="export a freshly initialised network (placeholder; needs --valid-range)",
    )  # fmt: skip
    p.add_argument("--scenario", default="S4", help="with --untrained: scenario it stands for")
    p.add_argument("--band", default="H", help="with --untrained: band")
    p.add_argument("--pixscale", type=float, default=0.0467, help="with --untrained: arcsec/px")
    p.add_argument("--window", type=int, default=32, help="with --untrained: window side, px")
    p.add_argument("--width", type=int, default=16, help="with --untrained: first-stage width")
    p.add_argument("--seed", type=int, default=0, help="with --untrained: init seed")
    p.add_argument("--time", action="store_true", help="measure onnxruntime latency afterwards")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Export; the output file appears only once the check has passed."""
    import os
    import tempfile

    import numpy as np

    from model_export.data import DataError
    from model_export.export import ExportCheckError, check_export, export_onnx, git_revision
    from model_export.metadata import metadata_from_checkpoint
    from model_export.resnet import ResNetConfig, resnet18_focus
    from model_export.synthetic import psf
    from model_export.train import load_checkpoint, model_from_checkpoint
    from model_export.valid_range import ramp_valid_range, test_split
    from service.clitools import UserError
    from service.fitsfiles import FitsLayoutError
    from service.model_meta import ModelMetadata

    if not args.out.parent.is_dir():
        raise UserError(f"--out: directory {args.out.parent} does not exist")
    if args.out.suffix != ".onnx":
        raise UserError(f"--out: {args.out} must end in .onnx")
    rev = git_revision()
    if args.untrained:
        import torch

        if args.valid_range is None:
            raise UserError("--untrained needs --valid-range LO HI")
        lo, hi = args.valid_range
        if not lo < hi:
            raise UserError(f"--valid-range: LO {lo} must be < HI {hi}")
        torch.manual_seed(args.seed)
        cfg = ResNetConfig(width=args.width)
        model = resnet18_focus(cfg).eval()
        meta = ModelMetadata(
            name=f"focus-{args.scenario}-untrained-placeholder",
            band=args.band,
            pixscale_arcsec=args.pixscale,
            input_shape=(args.window, args.window),
            scenario=args.scenario,
            recipe={"untrained": True, "resnet": cfg.model_dump(mode="json"), "seed": args.seed},
            git_revision=rev,
            valid_range_nm=(lo, hi),
        )
        window_px = args.window
        check_windows = None
    else:
        if args.checkpoint is None or not args.checkpoint.is_file():
            raise UserError(f"--checkpoint: {args.checkpoint} is not a file")
        ckpt = load_checkpoint(args.checkpoint)
        model = model_from_checkpoint(ckpt)
        window_px = int(ckpt["info"]["window_px"])
        metrics: dict[str, float] = {}
        check_windows = None
        valid: tuple[float, float] | None = None
        source = "given"
        try:
            if args.data is not None:
                test = test_split(ckpt, args.data)
                check_windows = test.windows[:512]
                from model_export.metrics import score
                from model_export.train import predict

                s = score(test.focus_nm, predict(model, test.windows)[:, 0])
                metrics = {f"test_{k}": v for k, v in s.as_dict().items()}
                print(
                    f"test split ({s.n} exposures): R2 {s.r2:.4f}  RMSE {s.rmse_nm:.1f} nm  "
                    f"bias {s.bias_nm:.1f} nm  slope {s.slope:.3f}"
                )
            if args.ramp is not None:
                valid = ramp_valid_range(model, args.ramp, window_px=window_px)
                source = f"ramp {args.ramp}"
        except (DataError, FitsLayoutError, ValueError) as exc:
            raise UserError(str(exc)) from None
        if valid is None:
            if args.valid_range is None:
                raise UserError("give --ramp DIR (preferred) or --valid-range LO HI")
            valid = (float(args.valid_range[0]), float(args.valid_range[1]))
            if not valid[0] < valid[1]:
                raise UserError(f"--valid-range: LO {valid[0]} must be < HI {valid[1]}")
        print(f"valid (monotonic) range: {valid[0]:.0f} .. {valid[1]:.0f} nm ({source})")
        name = args.name or f"focus-{'>'.join(ckpt['info']['curriculum'])}-resnet18"
        meta = metadata_from_checkpoint(
            ckpt,
            name=name,
            metrics=metrics,
            valid_range_nm=valid,
            git_revision=rev,
            extra_recipe={"valid_range_source": source},
        )
    if check_windows is None:
        # No data: check on synthetic PSFs at several focus values, with noise.
        rng = np.random.default_rng(0)
        pad = max((window_px - 32) // 2, 0)
        imgs = [np.pad(psf(f, frame_px=min(window_px, 32)), pad) for f in (-900, -300, 0, 400)]
        stack = np.stack([5e3 * im + rng.normal(0, 2, im.shape) for im in imgs])
        check_windows = stack[:, None, :window_px, :window_px].astype(np.float32)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{args.out.name}.", suffix=".onnx", dir=args.out.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        export_onnx(model, tmp, meta)
        rel = check_export(model, tmp, check_windows)
        os.chmod(tmp, 0o644)  # mkstemp makes it private; the model is shared
        os.replace(tmp, args.out)
    except ExportCheckError as exc:
        raise UserError(str(exc)) from None
    finally:
        tmp.unlink(missing_ok=True)
    size_mb = args.out.stat().st_size / 1e6
    print(
        f"wrote {args.out} ({size_mb:.2f} MB): {meta.name}, input (batch, 1, {window_px}, "
        f"{window_px}); onnxruntime vs torch max relative difference {rel:.1e} "
        f"on {len(check_windows)} windows"
    )
    if args.time:
        from model_export.timing import time_onnx

        for t in time_onnx(args.out):
            print(
                f"onnxruntime threads={t.threads} batch={t.batch}: median {t.median_s * 1e3:.3f} ms"
                f" (p99 {t.p99_s * 1e3:.3f} ms), {t.per_window_s * 1e3:.4f} ms/window"
            )
    return 0
