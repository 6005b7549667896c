"""``model-export evaluate``: score an exported model on a data set or a ramp."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from model_export.data import Dataset
    from model_export.evaluate import Evaluation
    from service.model_meta import ModelMetadata


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``evaluate`` subcommand."""
    p = subparsers.add_parser(
        "evaluate",
        help="score an ONNX model (R2, RMSE, bias, slope; JSON + plots)",
        description=(
            "Estimate every exposure of a data set (or each step of a ramp) with the "
            "exported model and write report.json and the paper's plots."
        ),
    )
    p.add_argument("--model", type=Path, required=True, help="exported .onnx model")
    p.add_argument("--data", type=Path, required=True, help="data set or ramp directory")
    p.add_argument("--ramp", action="store_true", help="a ramp: score per step (implies averaging)")
    p.add_argument(
        "--average-cubes", action="store_true",
        help="estimate each focus step once from its background-removed average",
    )  # fmt: skip
    p.add_argument(
        "--resample", action="store_true",
        help=(
            "rebin frames of another band or pixel scale to the model's sampling and "
            "convert its focus to the data's band (docs/model-card.md, 'Another band or "
            "pixel scale')"
        ),
    )  # fmt: skip
    p.add_argument(
        "--exposures", type=int, metavar="N",
        help=(
            "score only the directory's first N exposures (file order; those "
            "'sim-bench bound --exposures N' observes)"
        ),
    )  # fmt: skip
    p.add_argument("--label", help="name used in the plots' file names (default: data dir name)")
    p.add_argument("--out", type=Path, required=True, help="report directory")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Evaluate and print the scores."""
    from model_export.data import DataError
    from model_export.evaluate import evaluate, write_report
    from service.clitools import UserError
    from service.fitsfiles import FitsLayoutError
    from service.model_meta import ModelMetadataError

    _check_args(args)
    average = bool(args.ramp or args.average_cubes)
    _warn_if_data_set(args.data, average=average)
    try:
        ev, meta, ds = evaluate(
            args.model,
            args.data,
            average_cubes=average,
            resample=bool(args.resample),
            first=args.exposures,
        )
    except ModelMetadataError as exc:
        raise UserError(f"--model: {exc}") from None
    except (DataError, FitsLayoutError, ValueError) as exc:
        raise UserError(f"--data: {exc}") from None
    resampled = ds.focus_scale != 1.0 or bool(args.resample)
    verdict = _sampling_note(ds, meta, resampled=resampled)
    _warn_about_data(args, ds, ev)
    label = args.label or args.data.resolve().name
    extra = _report_extra(args, resampled=resampled, verdict=verdict)
    path = write_report(args.out, ev, meta, ds, label=label, extra=extra)
    _print_scores(label, ev)
    print(f"report: {path}")
    return 0


def _check_args(args: argparse.Namespace) -> None:
    """Refuse a missing model or data directory, a bad label or exposure count, a bad --out."""
    from model_export.commands.checks import check_file_name, check_out_dir
    from service.clitools import UserError

    if not args.model.is_file():
        raise UserError(f"--model: {args.model} is not a file")
    if not args.data.is_dir():
        raise UserError(f"--data: {args.data} is not a directory")
    # the plots' names hold the label: a path in it would write elsewhere
    if args.label is not None:
        check_file_name("--label", args.label)
    if args.exposures is not None and args.exposures < 1:
        raise UserError(f"--exposures must be at least 1, got {args.exposures}")
    check_out_dir(args.out)


def _warn_if_data_set(data: Path, *, average: bool) -> None:
    """Warn where a data set, not a ramp, is to be scored per focus step."""
    from service.manifests import DATASET_MANIFEST, our_manifest

    if average and our_manifest(data, DATASET_MANIFEST) is not None:
        print(
            f"model-export: warning: --data {data} is a data set ({DATASET_MANIFEST}), not a "
            "ramp: its exposures have focus values of their own, so each is its own step, "
            "and a monotonic range over them means nothing",
            file=sys.stderr,
        )


def _sampling_note(ds: Dataset, meta: ModelMetadata, *, resampled: bool) -> str | None:
    """Say how the data were resampled, or warn of frames the daemon would reject (its verdict)."""
    from service.offline import daemon_verdict

    if resampled:
        print(
            f"resampled: data {ds.band} {ds.pixscale_arcsec:.4g} arcsec/px to the model's "
            f"{meta.band} {meta.pixscale_arcsec:.4g} arcsec/px, focus x {ds.focus_scale:.4f}"
        )
        return None
    # scored as they are (the paper's way with another camera), but said plainly
    verdict = daemon_verdict(
        meta, band=ds.band, pixscale_arcsec=ds.pixscale_arcsec, shape=None, resample=False
    )
    if verdict is not None:
        print(
            f"model-export: warning: data {ds.band} {ds.pixscale_arcsec:.4g} arcsec/px, "
            f"model {meta.band} {meta.pixscale_arcsec:.4g} arcsec/px: the daemon would "
            f"reject these frames ({verdict}) unless model.resample; --resample scores "
            "them as it would use them",
            file=sys.stderr,
        )
    return verdict


def _warn_about_data(args: argparse.Namespace, ds: Dataset, ev: Evaluation) -> None:
    """Warn of mismatched backgrounds, and of fewer exposures than --exposures asked for."""
    if ds.background_mismatch is not None:
        print(
            f"model-export: warning: the backgrounds of {args.data} have "
            f"{ds.background_mismatch}; they are subtracted all the same",
            file=sys.stderr,
        )
    held = ev.scores.n + ev.n_excluded  # what was read, before the training batches went
    if args.exposures is not None and args.exposures > held:
        print(
            f"model-export: warning: --exposures {args.exposures}, but {args.data} holds "
            f"{held}: all of them were scored",
            file=sys.stderr,
        )


def _report_extra(
    args: argparse.Namespace, *, resampled: bool, verdict: str | None
) -> dict[str, Any]:
    """The report's fields beyond the scores: what was scored, with which file, and how."""
    from service.model_meta import model_id, sha256_file

    return {
        "data": str(args.data),
        # which file was scored: two retrained models often share a name
        "model_path": str(args.model.resolve()),
        "model_id": model_id(sha256_file(args.model)),
        # a score of frames the daemon would reject says so in the report too, so
        # that a compare against it is seen to be of another camera
        "resampled": resampled,
        "daemon_verdict": verdict,
    }


def _print_scores(label: str, ev: Evaluation) -> None:
    """Print the focus scores, the astigmatism scores, the spread cuts and the monotonic range."""
    from model_export.metrics import GROSS_ERROR_NM

    s = ev.scores
    print(
        f"{label}: n={s.n}"
        + (f" (excluded {ev.n_excluded} training/validation exposures)" if ev.n_excluded else "")
        + (
            f" ({ev.n_recorded_test} in the model's recorded test split, the others in "
            "batches it never saw)"
            if 0 < ev.n_recorded_test < s.n
            else ""
        )
        + "  "
        f"R2 {s.r2:.4f}  RMSE {s.rmse_nm:.1f} nm  bias {s.bias_nm:.1f} nm  slope {s.slope:.3f}  "
        f"| mean-removed R2 {s.r2_mean_removed:.4f} RMSE {s.rmse_mean_removed_nm:.1f} nm "
        f"| median |error| {s.median_abs_error_nm:.1f} nm, "
        f"{100 * s.gross_error_fraction:.2f} % off by > {GROSS_ERROR_NM:g} nm"
    )
    if ev.astig_scores is not None:
        a = ev.astig_scores
        print(
            f"astigmatism output: R2 {a.r2:.4f}  RMSE {a.rmse_nm:.1f} nm  bias {a.bias_nm:.1f} nm  "
            f"slope {a.slope:.3f}"
        )
    for cut in ev.spread_cuts:
        k = cut.kept_scores
        kept = (
            "none"
            if k is None
            else f"RMSE {k.rmse_nm:.1f} nm, {100 * k.gross_error_fraction:.2f} % off by > "
            f"{GROSS_ERROR_NM:g} nm"
        )
        print(f"  spread < {cut.max_spread_nm:g} nm: {100 * cut.kept_fraction:.1f} % kept, {kept}")
    if ev.monotonic_range_nm is not None:
        lo, hi = ev.monotonic_range_nm
        print(f"monotonic over {lo:.0f} .. {hi:.0f} nm ({ev.monotonic_rule})")
