"""``focusloop estimate``: offline focus estimates for FITS files, without the daemon."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "estimate",
        help="estimate focus offline for FITS files or directories",
        description=(
            "Estimate focus for the object frames of FITS files or directories with the ONNX "
            "model and the daemon's preprocessing; master backgrounds come from the "
            "background files of each directory. Prints R^2 and RMSE when the files carry "
            "the true focus."
        ),
    )
    p.add_argument("paths", nargs="+", metavar="PATH", help="FITS files or directories")
    p.add_argument("--model", default=None, help="ONNX model (default: the shipped model)")
    p.add_argument(
        "--average-cubes",
        action="store_true",
        help="estimate each cube once from its background-removed average (the paper's ramps)",
    )
    p.add_argument(
        "--resample",
        action="store_true",
        help=(
            "rebin frames of another band or pixel scale to the model's sampling and "
            "convert the focus to their band (as the daemon's model.resample)"
        ),
    )
    p.add_argument("--out", required=True, help="CSV file to write")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    import onnxruntime as ort
    from tqdm import tqdm

    from service.clitools import UserError
    from service.fitsfiles import FitsLayoutError
    from service.model_meta import ModelMetadataError, default_model_path, read_metadata
    from service.offline import OnnxEstimator, estimate_files, expand_paths, score_rows, write_csv
    from service.sampling import SamplingError

    out = Path(args.out)
    if not out.parent.is_dir():
        raise UserError(f"--out: directory {out.parent} does not exist")
    model_path = Path(args.model) if args.model else default_model_path()
    if not model_path.is_file():
        raise UserError(f"--model: {model_path} does not exist")
    try:
        session = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
        meta = read_metadata(session, model_path.name)
    except ModelMetadataError as exc:
        raise UserError(f"--model: {exc}") from None
    except Exception as exc:  # onnxruntime raises its own exception types
        raise UserError(f"--model: cannot load {model_path} ({type(exc).__name__})") from None
    try:
        files = expand_paths(Path(p) for p in args.paths)
    except (FileNotFoundError, FitsLayoutError) as exc:
        raise UserError(f"PATH: {exc}") from None
    if not files:
        raise UserError("PATH: no FITS files found")
    estimator = OnnxEstimator(session, meta)
    with tqdm(total=len(files), unit="file", desc="estimate", file=sys.stderr) as bar:
        try:
            rows = estimate_files(
                files,
                estimator,
                average_cubes=args.average_cubes,
                resample=args.resample,
                progress=bar.update,
            )
        except (FitsLayoutError, SamplingError) as exc:
            raise UserError(f"PATH: {exc}") from None
    if not rows:
        raise UserError("PATH: no object frames found")
    write_csv(rows, out)
    print(
        f"model {meta.name} ({meta.band}, {meta.pixscale_arcsec} arcsec/px, "
        f"valid {meta.valid_range_nm[0]:.0f}..{meta.valid_range_nm[1]:.0f} nm)"
    )
    print(f"wrote {len(rows)} estimates to {out}")
    scores = score_rows(rows)
    if scores is not None:
        print(f"{'':>14} {'R^2':>7} {'RMSE nm':>9} {'R^2 (mean rm)':>14} {'RMSE nm (mean rm)':>18}")
        for name, s in (("estimate", scores[0]), ("raw estimate", scores[1])):
            print(
                f"{name:>14} {s.r2:7.3f} {s.rmse_nm:9.1f} {s.r2_mean_removed:14.3f} "
                f"{s.rmse_mean_removed_nm:18.1f}"
            )
        print(f"({scores[0].n} estimates with known focus)")
    return 0
