"""``focusloop estimate``: offline focus estimates for FITS files, without the daemon."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from service.estimator import LoadedModel


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``estimate``."""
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
        help=(
            "estimate each focus step (consecutive frames of one FOCUSNM, across the files "
            "of a directory) once from its background-removed average (the paper's ramps)"
        ),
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

    from tqdm import tqdm

    from service.clitools import UserError
    from service.fitsfiles import FitsLayoutError
    from service.manifests import unfinished_manifest
    from service.model_meta import default_model_path
    from service.offline import (
        CameraMismatchError,
        OnnxEstimator,
        estimate_files,
        expand_paths,
        score_rows,
        write_csv,
    )
    from service.paths import output_file_problem
    from service.sampling import SamplingError

    out = Path(args.out)
    # before the estimates, which can take minutes: a bad --out must not cost them
    problem = output_file_problem(out)
    if problem is not None:
        raise UserError(f"--out: {problem}")
    model = _load_model(Path(args.model) if args.model else default_model_path())
    meta = model.meta
    try:
        files = expand_paths(Path(p) for p in args.paths)
    except (FileNotFoundError, FitsLayoutError) as exc:
        raise UserError(f"PATH: {exc}") from None
    if not files:
        raise UserError("PATH: no FITS files found")
    for path in args.paths:
        unfinished = unfinished_manifest(path) if Path(path).is_dir() else None
        if unfinished is not None:
            # every file present is whole, so estimating them is fine; scores are partial
            print(
                f"focusloop: warning: {path}: {unfinished.name} says the run that wrote it "
                "was interrupted (complete: false); estimating the files present",
                file=sys.stderr,
            )
    estimator = OnnxEstimator(model.session, meta)
    # no bar where stderr is a log file: its carriage-return updates would bury the warnings
    with tqdm(total=len(files), unit="file", desc="estimate", file=sys.stderr, disable=None) as bar:
        try:
            rows = estimate_files(
                files,
                estimator,
                average_cubes=args.average_cubes,
                resample=args.resample,
                progress=bar.update,
                warn=lambda msg: bar.write(f"focusloop: warning: {msg}", file=sys.stderr),
            )
        except (FitsLayoutError, SamplingError, CameraMismatchError) as exc:
            raise UserError(f"PATH: {exc}") from None
    if not rows:
        raise UserError("PATH: no object frames found")
    try:
        write_csv(rows, out)
    except OSError as exc:  # e.g. the disk filled up or the directory went away meanwhile
        raise UserError(f"--out: cannot write {out} ({exc.strerror or exc})") from None
    print(
        f"model {meta.name} ({meta.band}, {meta.pixscale_arcsec:.4g} arcsec/px, "
        f"valid {meta.valid_range_nm[0]:.0f}..{meta.valid_range_nm[1]:.0f} nm)"
    )
    empty = sum(r.estimate_nm is None for r in rows)  # non-finite model outputs
    rejected = f", {empty} of them empty (non-finite model output)" if empty else ""
    print(f"wrote {len(rows)} rows to {out}{rejected}")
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


def _load_model(path: Path) -> LoadedModel:
    """Load ``--model`` with the daemon's checks (metadata, input and output names, a test run)."""
    from service.clitools import UserError
    from service.estimator import Estimator, ModelLoadError, load_model

    try:
        # 0 threads: onnxruntime's default pools, all cores for a batch job
        model = load_model(
            path, sha256_pin=None, intra_op_threads=0, inter_op_threads=0, key="--model"
        )
        Estimator(model.session, model.meta).warm_up(1, 1, key="--model")
    except ModelLoadError as exc:
        raise UserError(str(exc)) from None
    return model
