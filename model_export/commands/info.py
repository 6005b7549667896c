"""``model-export info``: what an exported model is, from its metadata, without loading torch."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``info`` subcommand."""
    p = subparsers.add_parser(
        "info",
        help="show an exported model's metadata: camera, window, valid range, metrics, data",
        description=(
            "Load an ONNX model with the daemon's checks and print what its focusloop "
            "metadata records: the camera and window it takes, its valid range and how it "
            "was found, its test metrics, the data and ramp it was trained and measured on "
            "(with the bench they were simulated for), and its provenance. --json prints "
            "the metadata itself."
        ),
    )
    p.add_argument("model", type=Path, metavar="MODEL", help="ONNX model file")
    p.add_argument("--json", action="store_true", help="print the whole metadata as JSON")
    p.set_defaults(func=run)


def _text(value: Any) -> str:
    """A metadata value in words: numbers as ``%g``, anything else as it is."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return f"{value:g}"
    if isinstance(value, list | tuple) and len(value) == 2:
        return f"{_text(value[0])}..{_text(value[1])}"
    return str(value)


def _bench_text(bench: object) -> str:
    """A bench of :func:`model_export.data_manifest.manifest_bench` in a few words.

    The recipe is free-form (another tool's export is loaded all the same),
    so whatever it holds is said, never trusted to be of one type.
    """
    if not isinstance(bench, dict) or not bench:
        return "bench not recorded"
    parts = [f"{k} {_text(bench[k])}" for k in ("name", "band", "magnitude") if k in bench]
    if bench.get("sampling_nyquist") is not None:
        parts.append(f"sampling {_text(bench['sampling_nyquist'])} Nyquist")
    elif bench.get("pixscale_arcsec") is not None:
        parts.append(f"{_text(bench['pixscale_arcsec'])} arcsec/px")
    drawn = bench.get("diversity_range_nm")
    if drawn is not None:
        parts.append(f"diversity {_text(drawn)} nm")
    elif bench.get("diversity_nm") is not None:
        parts.append(f"diversity {_text(bench['diversity_nm'])} nm")
    if bench.get("seed") is not None:
        parts.append(f"seed {_text(bench['seed'])}")
    return ", ".join(parts)


def run(args: argparse.Namespace) -> int:
    """Print the model's metadata (one line per topic), or all of it as JSON."""
    import json

    from service.clitools import UserError
    from service.estimator import ModelLoadError, load_model
    from service.guard import narrow_range_warning

    try:
        model = load_model(
            args.model, sha256_pin=None, intra_op_threads=1, inter_op_threads=1, key="MODEL"
        )
    except ModelLoadError as exc:
        raise UserError(str(exc)) from None
    meta = model.meta
    if args.json:
        print(json.dumps({"id": model.id, **meta.model_dump(mode="json")}, indent=2))
        return 0
    recipe = meta.recipe
    lo, hi = meta.valid_range_nm
    source = recipe.get("valid_range_source", "not recorded")
    lines = [
        f"model       {args.model}: {meta.name}, id {model.id}",
        f"camera      band {meta.band}, {meta.pixscale_arcsec:.4g} arcsec/px, window "
        f"{meta.input_shape[0]} x {meta.input_shape[1]} px, outputs {', '.join(meta.outputs)} "
        f"({meta.units})",
        f"valid range {lo:g} .. {hi:g} nm ({source})",
        f"scenario    {meta.scenario}" + (" (untrained)" if recipe.get("untrained") else ""),
    ]
    if meta.metrics:
        shown = ", ".join(f"{k} {v:.4g}" for k, v in sorted(meta.metrics.items()))
        lines.append(f"metrics     {shown}")
    data = recipe.get("data")
    for entry in data if isinstance(data, list) else []:
        if isinstance(entry, dict):
            lines.append(
                f"data        {entry.get('scenario', '?')}: {entry.get('source', '?')} "
                f"({_bench_text(entry.get('bench'))})"
            )
    ramp = recipe.get("valid_range_ramp")
    if isinstance(ramp, dict):
        lines.append(f"ramp        {ramp.get('path')} ({_bench_text(ramp.get('bench'))})")
    lines.append(f"provenance  git {meta.git_revision}, created {meta.created_utc or 'unknown'}")
    print("\n".join(lines))
    narrow = narrow_range_warning(meta.valid_range_nm)
    if narrow is not None:
        import sys

        print(f"model-export: warning: {narrow}", file=sys.stderr)
    return 0
