"""``model-export export``: write the ONNX model with its metadata, and check it."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    from model_export.resnet import FocusResNet
    from service.model_meta import ModelMetadata


def _untrained_default(dest: str) -> Any:
    """The default of ``--window`` (the undersampled window) or ``--width`` (the network's).

    Defined where they belong; looked up only when the help is printed or
    the flag is left out (the network's configuration imports torch).
    """
    if dest == "window":
        from model_export.data import WINDOW_UNDERSAMPLED_PX

        return WINDOW_UNDERSAMPLED_PX
    from model_export.resnet import ResNetConfig

    return ResNetConfig.model_fields[dest].default


# --untrained flags that default to None and stand for _untrained_default
UNTRAINED_DEFAULTS: frozenset[str] = frozenset({"window", "width"})


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``export`` subcommand."""
    from service.clitools import lazy_defaults_formatter

    p = subparsers.add_parser(
        "export",
        help="export a checkpoint to ONNX with focusloop metadata",
        description=(
            "Export to ONNX (dynamic batch), embed the metadata, check onnxruntime "
            "against torch, and measure the valid (monotonic) range on a ramp."
        ),
        formatter_class=lazy_defaults_formatter(_untrained_default, UNTRAINED_DEFAULTS),
    )
    p.add_argument("--checkpoint", type=Path, help="best.pt of a training run")
    p.add_argument("--out", type=Path, required=True, help="output .onnx file")
    p.add_argument(
        "--data",
        type=Path,
        help="the training data set itself (all its test batches): test-split metrics + check",
    )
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
    p.add_argument(
        "--window", type=int, help="with --untrained: window side, px (default %(default)s)"
    )
    p.add_argument(
        "--width", type=int, help="with --untrained: first-stage width (default %(default)s)"
    )
    p.add_argument("--seed", type=int, default=0, help="with --untrained: init seed")
    p.add_argument("--time", action="store_true", help="measure onnxruntime latency afterwards")
    p.set_defaults(func=run)


# ModelMetadata field -> the flag of --untrained that sets it.
UNTRAINED_FLAGS: dict[str, str] = {
    "band": "--band",
    "pixscale_arcsec": "--pixscale",
    "input_shape": "--window",
    "scenario": "--scenario",
    "valid_range_nm": "--valid-range",
}


# windows for the export check, and torch's output on them
_Check = tuple["npt.NDArray[np.float32]", "npt.NDArray[np.float64]"]


def _check_args(args: argparse.Namespace) -> None:
    """Everything about the flags that can be checked before loading anything."""
    from model_export.commands.checks import (
        check_finite,
        check_out_file,
        check_seed,
        check_valid_range,
        check_window,
    )
    from service.clitools import UserError

    if args.out.suffix != ".onnx":
        raise UserError(f"--out {args.out} must end in .onnx")
    check_out_file(args.out, create_parents=True)
    check_valid_range("--valid-range", args.valid_range)
    if args.untrained:
        if args.valid_range is None:
            raise UserError("--untrained needs --valid-range LO HI")
        for dest in sorted(UNTRAINED_DEFAULTS):  # not given: the default it stands for
            if getattr(args, dest) is None:
                setattr(args, dest, _untrained_default(dest))
        check_finite("--pixscale", args.pixscale)
        check_window("--window", args.window)
        check_seed("--seed", args.seed)
        return
    if args.checkpoint is None:
        raise UserError("--checkpoint is required (or --untrained)")
    for flag, d in (("--data", args.data), ("--ramp", args.ramp)):
        if d is not None and not d.is_dir():
            raise UserError(f"{flag} {d} is not a directory")
    if args.ramp is None and args.valid_range is None:
        raise UserError("give --ramp DIR (preferred) or --valid-range LO HI")


def _untrained(args: argparse.Namespace, rev: str) -> tuple[FocusResNet, ModelMetadata]:
    """A freshly initialised network and its placeholder metadata."""
    import torch
    from pydantic import ValidationError

    from model_export.resnet import ResNetConfig, resnet18_focus
    from service.clitools import UserError, validation_message
    from service.model_meta import ModelMetadata

    try:
        cfg = ResNetConfig(width=args.width)
    except ValidationError as exc:
        raise UserError(validation_message(exc, {"width": "--width"}, "--width")) from None
    try:
        meta = ModelMetadata(
            name=f"focus-{args.scenario}-untrained-placeholder",
            band=args.band,
            pixscale_arcsec=args.pixscale,
            input_shape=(args.window, args.window),
            scenario=args.scenario,
            recipe={"untrained": True, "resnet": cfg.model_dump(mode="json"), "seed": args.seed},
            git_revision=rev,
            valid_range_nm=tuple(args.valid_range),
        )
    except ValidationError as exc:
        raise UserError(validation_message(exc, UNTRAINED_FLAGS, "--untrained")) from None
    # nn.init draws from torch's global generator: seeded on a fork of it
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(args.seed)
        model = resnet18_focus(cfg).eval()
    return model, meta


def _trained(
    args: argparse.Namespace, rev: str
) -> tuple[FocusResNet, ModelMetadata, _Check | None]:
    """The checkpoint's network, its metadata and (with ``--data``) the test split's check.

    The check is the test windows with torch's output on them, which scoring
    the split has computed already.
    """
    from model_export.commands.checks import read_checkpoint

    ckpt, model = read_checkpoint(args.checkpoint, "--checkpoint")
    metrics, check = _test_metrics(ckpt, args.data, model)
    valid, source, extra_recipe = _valid_range(args, ckpt, model)
    meta = _metadata(
        args, ckpt, rev, metrics=metrics, valid=valid, source=source, extra_recipe=extra_recipe
    )
    if args.data is None:
        # a model exported without its test metrics and the check on its test split
        # is a draft, and says so where the operator reads it
        print(
            "model-export export: warning: no --data, so the model holds no test metrics "
            "and onnxruntime is checked on 4 synthetic windows only (pass the training "
            "data set to check it on the whole test split)",
            file=sys.stderr,
        )
    return model, meta, check


def _test_metrics(
    ckpt: dict[str, Any], data: Path | None, model: FocusResNet
) -> tuple[dict[str, float], _Check | None]:
    """The test split's finite scores (``test_*``, nm) and its check; none without ``data``."""
    import math

    from model_export.data import DataError
    from model_export.metrics import score
    from model_export.train import predict
    from model_export.valid_range import test_split
    from service.clitools import UserError
    from service.fitsfiles import FitsLayoutError

    metrics: dict[str, float] = {}
    check: _Check | None = None
    if data is not None:
        try:
            test = test_split(ckpt, data)
        except (DataError, FitsLayoutError, ValueError) as exc:
            raise UserError(f"--data: {exc}") from None
        # the export check runs on the whole test split
        check = (test.windows, predict(model, test.windows))
        s = score(test.focus_nm, check[1][:, 0])
        # R^2 and slope are NaN for a constant truth: JSON metadata cannot hold
        # NaN (it would be read back as null, and the daemon refuse the model)
        metrics = {f"test_{k}": v for k, v in s.as_dict().items() if math.isfinite(v)}
        print(
            f"test split ({s.n} exposures): R2 {s.r2:.4f}  RMSE {s.rmse_nm:.1f} nm  "
            f"bias {s.bias_nm:.1f} nm  slope {s.slope:.3f}"
        )
    return metrics, check


def _valid_range(
    args: argparse.Namespace, ckpt: dict[str, Any], model: FocusResNet
) -> tuple[tuple[float, float], str, dict[str, Any]]:
    """The valid range (nm), where it came from, and the recipe fields that say so; printed."""
    from model_export.data import DataError
    from model_export.data_manifest import bench_differences, manifest_bench
    from model_export.metrics import NotMonotonicError
    from model_export.valid_range import ramp_valid_range
    from service.clitools import UserError
    from service.fitsfiles import FitsLayoutError

    window_px = int(ckpt["info"]["window_px"])
    open_ends = ""
    extra_recipe: dict[str, Any] = {}
    if args.ramp is not None:
        # which ramp: its star, camera and steps, as the data's bench is recorded
        ramp_bench = manifest_bench(args.ramp)
        extra_recipe["valid_range_ramp"] = {"path": str(args.ramp.resolve()), "bench": ramp_bench}
        differ = bench_differences(ckpt["info"]["data"][-1].get("bench"), ramp_bench)
        if differ:  # band and plate scale are refused below; these only shift the range
            print(
                f"model-export: warning: --ramp {args.ramp} has {', '.join(differ)}: the valid "
                "range is measured on frames unlike the model's (valid-ramp takes the data's "
                "--magnitude and --diversity-range-nm)",
                file=sys.stderr,
            )
        try:
            measured = ramp_valid_range(
                model,
                args.ramp,
                window_px=window_px,
                band=str(ckpt["info"]["band"]),
                pixscale_arcsec=float(ckpt["info"]["pixscale_arcsec"]),
            )
        except NotMonotonicError as exc:  # the ramp is fine: the model is what fails
            raise UserError(
                f"--checkpoint: on the ramp {args.ramp}, {exc}: the model has no valid range "
                "(train it longer, or check that the ramp's star and diversity are its data's)"
            ) from None
        except (DataError, FitsLayoutError, ValueError) as exc:
            raise UserError(f"--ramp: {exc}") from None
        valid, source = measured.interval_nm, f"ramp {args.ramp}"
        # an end at the ramp's own end is where the ramp stopped, not the response
        extra_recipe["valid_range_at_ramp_end"] = list(measured.at_ramp_end)
        ends = [f"{v:+.0f}" for v, e in zip(valid, measured.at_ramp_end, strict=True) if e]
        if ends:
            open_ends = f"; {' and '.join(ends)} nm the ramp's own end: it may extend beyond"
    else:
        valid, source = (float(args.valid_range[0]), float(args.valid_range[1])), "given"
    print(f"valid (monotonic) range: {valid[0]:.0f} .. {valid[1]:.0f} nm ({source}{open_ends})")
    return valid, source, extra_recipe


def _metadata(
    args: argparse.Namespace,
    ckpt: dict[str, Any],
    rev: str,
    *,
    metrics: dict[str, float],
    valid: tuple[float, float],
    source: str,
    extra_recipe: dict[str, Any],
) -> ModelMetadata:
    """The exported model's metadata, from the checkpoint, test metrics and valid range."""
    import datetime as dt

    from pydantic import ValidationError

    from model_export.metadata import metadata_from_checkpoint
    from service.clitools import UserError, validation_message

    name = args.name or f"focus-{'>'.join(ckpt['info']['curriculum'])}-resnet18"
    try:
        meta = metadata_from_checkpoint(
            ckpt,
            name=name,
            metrics=metrics,
            valid_range_nm=valid,
            git_revision=rev,
            created_utc=dt.datetime.now(dt.UTC),
            extra_recipe={"valid_range_source": source, **extra_recipe},
        )
    except ValidationError as exc:
        flags = {"name": "--name", "valid_range_nm": "--ramp" if args.ramp else "--valid-range"}
        raise UserError(validation_message(exc, flags, f"--checkpoint {args.checkpoint}")) from None
    return meta


def _synthetic_windows(window_px: int) -> npt.NDArray[np.float32]:
    """Synthetic PSFs at several focus values, with noise: the check without data."""
    import numpy as np

    from model_export.synthetic import psf

    rng = np.random.default_rng(0)
    pad = max((window_px - 32) // 2, 0)
    imgs = [np.pad(psf(f, frame_px=min(window_px, 32)), pad) for f in (-900, -300, 0, 400)]
    stack = np.stack([5e3 * im + rng.normal(0, 2, im.shape) for im in imgs])
    return stack[:, None, :window_px, :window_px].astype(np.float32)


def _write_checked(
    model: FocusResNet,
    meta: ModelMetadata,
    out: Path,
    windows: npt.NDArray[np.float32],
    reference: npt.NDArray[np.float64] | None,
) -> float:
    """Export to a temporary file, check it, then rename it to ``out``; returns the difference.

    ``reference``: torch's output on ``windows`` if already known (else computed).
    """
    from model_export.export import ExportCheckError, check_export, write_onnx
    from service.atomic import write_atomic
    from service.clitools import UserError

    rel: list[float] = []

    def write(tmp: Path) -> None:
        write_onnx(model, tmp, meta)
        rel.append(check_export(model, tmp, windows, reference=reference))

    missing = [p for p in (out.parent, *out.parent.parents) if not p.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)  # as generate, train and evaluate do
    try:
        write_atomic(out, write)
    except BaseException as exc:
        for p in missing:  # a failed export leaves no directory behind either
            with contextlib.suppress(OSError):
                p.rmdir()
        if isinstance(exc, ExportCheckError):
            raise UserError(str(exc)) from None
        raise
    return rel[0]


def run(args: argparse.Namespace) -> int:
    """Export; the output file appears only once the check has passed."""
    from model_export.export import git_revision
    from service.guard import narrow_range_warning
    from service.model_meta import model_id, sha256_file

    _check_args(args)
    rev = git_revision()
    check: _Check | None = None
    if args.untrained:
        model, meta = _untrained(args, rev)
    else:
        model, meta, check = _trained(args, rev)
    window_px = meta.window_px
    check_windows, reference = check or (_synthetic_windows(window_px), None)
    # --out may be a model in use (make model exports over the shipped one):
    # say which model it replaced, by the id the daemon and its metrics show
    replaced = model_id(sha256_file(args.out)) if args.out.is_file() else None
    rel = _write_checked(model, meta, args.out, check_windows, reference)
    size_mb = args.out.stat().st_size / 1e6
    new_id = model_id(sha256_file(args.out))
    print(
        f"wrote {args.out} ({size_mb:.2f} MB): {meta.name} (id {new_id}), input (batch, 1, "
        f"{window_px}, {window_px}); onnxruntime vs torch max relative difference {rel:.1e} "
        f"on {len(check_windows)} windows"
    )
    if replaced is not None:
        same = " (the same bytes)" if replaced == new_id else ""
        print(f"replaced the model {args.out} held before: id {replaced}{same}")
    narrow = narrow_range_warning(meta.valid_range_nm)
    if narrow is not None:  # the daemon would load it, and clip the drift it should report
        print(f"model-export: warning: {narrow}", file=sys.stderr)
    if args.time:
        _report_timing(args.out)
    return 0


def _report_timing(model_path: Path) -> None:
    """Print onnxruntime's latency, and warn when it is over the daemon's budget."""
    import sys

    from model_export.timing import over_budget, time_onnx

    timings = time_onnx(model_path)
    for t in timings:
        print(
            f"onnxruntime threads={t.threads} batch={t.batch}: median {t.median_s * 1e3:.3f} ms"
            f" (p99 {t.p99_s * 1e3:.3f} ms), {t.per_window_s * 1e3:.4f} ms/window"
        )
    verdict = over_budget(timings)
    if verdict is not None:
        print(f"model-export: warning: {verdict}", file=sys.stderr)
