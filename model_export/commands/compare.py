"""``model-export compare``: is a candidate model better than a baseline, beyond the noise?"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:
    from model_export.compare import PairedComparison, Predictions

# Bins of true focus for the figure, nm RMS: 100 nm wide, wide enough for a
# few hundred exposures each in a test set.
BIN_WIDTH_NM: Final = 100.0
MAX_RESAMPLES: Final = 1_000_000


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``compare`` subcommand."""
    p = subparsers.add_parser(
        "compare",
        help="paired bootstrap of two models' RMSE on the same exposures (JSON + plot)",
        description=(
            "Compare two evaluate reports of the same data set: each model's scores, "
            "and the paired bootstrap interval of the difference in RMSE "
            "(candidate - baseline; negative means the candidate is better)."
        ),
    )
    p.add_argument("baseline", type=Path, help="evaluate report directory (or predictions.npz)")
    p.add_argument("candidate", type=Path, help="evaluate report directory (or predictions.npz)")
    p.add_argument("--resamples", type=int, default=4000, help="bootstrap resamples (default 4000)")
    p.add_argument("--confidence", type=float, default=0.95, help="interval coverage (0.95)")
    p.add_argument("--seed", type=int, default=0, help="seed of the resampling (default 0)")
    p.add_argument("--out", type=Path, help="directory for compare.json and compare.png")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Compare, print a table, and write the report where asked."""
    import numpy as np

    from model_export.compare import paired_bootstrap

    _check_args(args)
    a, b = _paired_predictions(args.baseline, args.candidate)
    cmp = paired_bootstrap(
        a.true_nm,
        a.pred_nm,
        b.pred_nm,
        rng=np.random.default_rng(args.seed),
        n_resamples=args.resamples,
        confidence=args.confidence,
    )
    for role, p in (("baseline", a.source), ("candidate", b.source)):
        print(f"{role:9s} {_model_of(p)}")
    print(f"{cmp.baseline.n} estimates of the same exposures or ramp steps")
    _print_table(cmp)
    pct = 100 * cmp.confidence
    print(
        f"candidate - baseline RMSE: {cmp.rmse_difference_nm:+.1f} nm "
        f"({pct:g} % paired bootstrap {cmp.ci_low_nm:+.1f} .. {cmp.ci_high_nm:+.1f} nm; "
        f"candidate better in {100 * cmp.candidate_better_fraction:.1f} % of "
        f"{cmp.n_resamples} resamples)"
    )
    if cmp.ci_low_nm <= 0.0 <= cmp.ci_high_nm:
        print(f"the {pct:g} % interval contains 0: no difference shown on these exposures")
    if args.out is None:
        return 0
    path = _write_report(args, a, b, cmp)
    print(f"report: {path}")
    return 0


def _check_args(args: argparse.Namespace) -> None:
    """Refuse a resample count, confidence or seed out of range, and an unusable --out."""
    import math

    from model_export.commands.checks import check_out_dir, check_seed
    from service.clitools import UserError

    if not 100 <= args.resamples <= MAX_RESAMPLES:
        raise UserError(f"--resamples must be 100 .. {MAX_RESAMPLES:,}, got {args.resamples}")
    if not (math.isfinite(args.confidence) and 0.0 < args.confidence < 1.0):
        raise UserError(f"--confidence must be in (0, 1), got {args.confidence}")
    check_seed("--seed", args.seed)
    if args.out is not None:
        check_out_dir(args.out)


def _paired_predictions(baseline: Path, candidate: Path) -> tuple[Predictions, Predictions]:
    """Both reports' predictions, checked to be of the same exposures."""
    from model_export.compare import ComparisonError, check_paired, load_predictions
    from service.clitools import UserError

    try:
        a = load_predictions(baseline)
    except ComparisonError as exc:
        raise UserError(f"baseline: {exc}") from None
    try:
        b = load_predictions(candidate)
    except ComparisonError as exc:
        raise UserError(f"candidate: {exc}") from None
    try:
        check_paired(a, b)
    except ComparisonError as exc:
        raise UserError(str(exc)) from None
    return a, b


def _print_table(cmp: PairedComparison) -> None:
    """Print the two models' scores side by side (nm, %; n/a where undefined)."""
    import math

    from model_export.metrics import GROSS_ERROR_NM, SIGN_ERROR_BEYOND_NM

    print(f"{'':34s}{'baseline':>12s}{'candidate':>12s}")
    rows = (
        ("RMSE [nm]", cmp.baseline.rmse_nm, cmp.candidate.rmse_nm, "{:12.1f}"),
        ("mean-removed RMSE [nm]", cmp.baseline.rmse_mean_removed_nm,
         cmp.candidate.rmse_mean_removed_nm, "{:12.1f}"),
        ("median |error| [nm]", cmp.baseline.median_abs_error_nm,
         cmp.candidate.median_abs_error_nm, "{:12.1f}"),
        (f"off by > {GROSS_ERROR_NM:g} nm [%]", 100 * cmp.baseline.gross_error_fraction,
         100 * cmp.candidate.gross_error_fraction, "{:12.2f}"),
        (f"wrong sign beyond {SIGN_ERROR_BEYOND_NM:g} nm [%]", 100 * cmp.baseline_sign_errors,
         100 * cmp.candidate_sign_errors, "{:12.2f}"),
    )  # fmt: skip
    for label, va, vb, fmt in rows:
        cells = ["n/a".rjust(12) if math.isnan(v) else fmt.format(v) for v in (va, vb)]
        print(f"{label:34s}{cells[0]}{cells[1]}")


def _write_report(
    args: argparse.Namespace, a: Predictions, b: Predictions, cmp: PairedComparison
) -> Path:
    """Write ``compare.png`` (RMSE by true focus, nm) and ``compare.json`` under --out."""
    import math

    import numpy as np

    from model_export.compare import rmse_by_focus
    from model_export.plots import plot_comparison
    from model_export.report_json import write_json_report

    names = (_name(args.baseline), _name(args.candidate))
    pct = 100 * cmp.confidence
    args.out.mkdir(parents=True, exist_ok=True)
    lo = math.floor(a.true_nm.min() / BIN_WIDTH_NM) * BIN_WIDTH_NM
    hi = math.ceil(a.true_nm.max() / BIN_WIDTH_NM) * BIN_WIDTH_NM
    edges = np.arange(lo, max(hi, lo + BIN_WIDTH_NM) + 0.5 * BIN_WIDTH_NM, BIN_WIDTH_NM)
    curves = [rmse_by_focus(a.true_nm, p, edges) for p in (a.pred_nm, b.pred_nm)]
    title = (
        f"baseline {names[0]}: {cmp.baseline.rmse_nm:.1f} nm; candidate {names[1]}: "
        f"{cmp.candidate.rmse_nm:.1f} nm\ndifference {cmp.rmse_difference_nm:+.1f} nm "
        f"({pct:g} % {cmp.ci_low_nm:+.1f} .. {cmp.ci_high_nm:+.1f})"
    )
    labels = (f"baseline: {names[0]}", f"candidate: {names[1]}")
    plot_comparison(edges, curves, labels, args.out / "compare.png", title=title)
    report = {
        "baseline_source": str(a.source),
        "candidate_source": str(b.source),
        "seed": args.seed,
        **cmp.as_dict(),
        "rmse_by_focus": {
            "edges_nm": edges.tolist(),
            "baseline_nm": curves[0].tolist(),
            "candidate_nm": curves[1].tolist(),
        },
    }
    return write_json_report(args.out / "compare.json", report)


def _model_of(predictions: Path) -> str:
    """The model and data an evaluate report names, read from its ``report.json``."""
    import json

    from model_export.report_json import REPORT_FILE

    try:
        report = json.loads((predictions.parent / REPORT_FILE).read_text())
    except (OSError, ValueError):
        return f"{predictions} (no {REPORT_FILE} beside it)"
    if not isinstance(report, dict):
        return f"{predictions} (its {REPORT_FILE} is not an evaluate report)"
    model = report.get("model", "?")
    ident = report.get("model_id")
    return f"{model}{f' ({ident})' if ident else ''} on {report.get('data', '?')}"


def _name(path: Path) -> str:
    """A model's name in the figure: its report directory, or the archive's own name."""
    from model_export.report_json import PREDICTIONS_FILE

    p = path.resolve()
    if p.is_dir() or p.name == PREDICTIONS_FILE:
        return p.name if p.is_dir() else p.parent.name
    return p.stem
