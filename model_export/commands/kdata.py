"""``k-data``: simulate the K-band (50 mas) training set derived from S4."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``k-data`` subcommand (of ``python -m model_export.simdata``)."""
    p = subparsers.add_parser(
        "k-data",
        help="simulate S4 with TRICK in K at 50 mas (for a model scored on T1/T2)",
        description=(
            "Write a data set like sim-bench generate, for the K-band scenario 'K4'. A killed "
            "run restarted with the same arguments resumes; different arguments are refused "
            "unless --overwrite."
        ),
    )
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument(
        "--exposures", type=int, default=13_500, help="exposures to write (default 13500)"
    )
    p.add_argument("--magnitude", type=float, default=11.7, help="K magnitude (default 11.7)")
    p.add_argument("--seed", type=int, default=0, help="seed of the data set (default 0)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--overwrite", action="store_true", help="replace a different data set")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Generate the data set (resumable; SIGTERM stops it as Ctrl-C does)."""
    from pathlib import Path

    from pydantic import ValidationError

    from model_export.simdata import k_band_scenario
    from service.clitools import UserError, validation_message
    from sim_bench.arguments import resolve_camera
    from sim_bench.dataset import DatasetPlan, generate_dataset
    from sim_bench.execution import execution_config
    from sim_bench.interrupts import sigterm_as_interrupt
    from sim_bench.planning import DatasetError

    if args.exposures < 1:
        raise UserError(f"--exposures must be >= 1, got {args.exposures}")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    try:
        # sim-bench generate's rule for --magnitude (finite, >= 0, the camera's range)
        resolve_camera(k_band_scenario().camera, magnitude=args.magnitude, sampling=None)
        config = k_band_scenario(magnitude=args.magnitude, n_exposures=args.exposures)
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    except ValidationError as exc:
        flags = {"n_exposures": "--exposures", "camera": "--magnitude"}
        raise UserError(validation_message(exc, flags, "--exposures")) from None
    plan = DatasetPlan(
        scenario=config,
        seed=args.seed,
        n_exposures=args.exposures,
        exposures_per_batch=config.exposures_per_batch,
    )
    try:
        execution = execution_config(workers=args.workers, scheduler=None)
        with sigterm_as_interrupt():
            manifest = generate_dataset(
                plan,
                Path(args.out),
                execution=execution,
                overwrite=args.overwrite,
                progress=not args.quiet,
            )
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    print(manifest)
    return 0
